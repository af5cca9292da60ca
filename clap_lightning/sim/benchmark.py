"""LIBERO's benchmark registry (``libero.libero.benchmark``), imported quietly: the one place the suite table, the
env and the generated suites read the installed package's suites and tasks from."""

from __future__ import annotations


def benchmark_module():
    """``libero.libero.benchmark``, imported without robosuite's macro-file warnings."""
    from clap_lightning.console import quiet_robosuite

    quiet_robosuite()
    from libero.libero import benchmark

    return benchmark


def registered_suites() -> dict:
    """Every suite name the installed package registers → its benchmark class."""
    return benchmark_module().get_benchmark_dict()


def benchmark_suite(name: str):
    """The installed package's benchmark object of ``name`` (unchecked: a ``KeyError`` for an unknown name),
    built without its task-order console line."""
    from clap_lightning.console import without_libero_task_order_line

    with without_libero_task_order_line():
        return registered_suites()[name]()
