"""Command-line entry point: Lightning's trainer subcommands plus a small table of plain-function commands."""

from __future__ import annotations

import importlib
import sys

# Plain-function commands, parsed by jsonargparse from their signatures (docstrings become --help).
# Imported lazily so that `fit` never pays for the simulator or the server.
COMMANDS: dict[str, str] = {
    "evaluate": "clap_lightning.commands.evaluate:evaluate",
    "compare": "clap_lightning.commands.compare:compare",
    "record": "clap_lightning.commands.record:record",
    "make-tiny-model": "clap_lightning.commands.make_tiny_model:make_tiny_model",
    "serve": "clap_lightning.commands.serve:serve",
    "bench": "clap_lightning.commands.bench:bench",
    "export": "clap_lightning.commands.export:export",
    "show-data": "clap_lightning.commands.show_data:show_data",
}
TRAINER_COMMANDS = ("fit", "validate", "test", "predict")


def _load(target: str):
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def main(argv: list[str] | None = None) -> None:
    """Run one command; a truncated or corrupt input file (``UnreadableFileError``) ends it with one line naming
    the file, not the reading library's traceback."""
    from clap_lightning.unreadable import UnreadableFileError

    try:
        _main(argv)
    except UnreadableFileError as error:
        command = next(iter(sys.argv[1:2] if argv is None else argv[:1]), "")
        raise SystemExit(f"clap_lightning {command}: error: {error}") from None


def _main(argv: list[str] | None) -> None:
    from_command_line = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in COMMANDS:
        from jsonargparse import auto_cli

        function = _load(COMMANDS[argv[0]])
        auto_cli(function, args=argv[1:], as_positional=False, prog=f"clap_lightning {argv[0]}")
        return
    if argv and not argv[0].startswith("-") and argv[0] not in TRAINER_COMMANDS:
        known = ", ".join([*TRAINER_COMMANDS, *COMMANDS])
        raise SystemExit(f"clap_lightning: unknown command {argv[0]!r}; known commands: {known}")
    from clap_lightning.lightning_cli import run_lightning_cli

    run_lightning_cli(None if from_command_line else argv)  # None: LightningCLI reads sys.argv itself
