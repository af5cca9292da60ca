"""Which text a LIBERO task is prompted with: the instruction conventions shared by the data, the env and `evaluate`.

LIBERO carries two texts per task: ``task.language``, which the benchmark derives from the task's (BDDL file)
name and which the standard evaluation scripts and the LeRobot / RLDS copies use, and the BDDL file's
``(:language ...)`` text, which the env reports and LIBERO's own HDF5 files store in ``problem_info``.
"""

from __future__ import annotations

import re
from pathlib import Path

from clap_lightning.sim.suites import BDDL_TEXT, Suite

TASK_LANGUAGE = "task_language"
"""LIBERO's ``task.language`` (from the task name); the BDDL text where LIBERO-PRO perturbs the instruction."""
BDDL = "bddl"
"""The BDDL file's ``(:language ...)`` text everywhere (``env.language_instruction``, HDF5 ``problem_info``)."""
INSTRUCTION_CONVENTIONS = (TASK_LANGUAGE, BDDL)

_SCENE = re.compile(r"^(?:[A-Z]+_)*[A-Z]*SCENE\d*_")


def check_convention(convention: str, option: str) -> str:
    """Return ``convention`` if known, else raise naming the option and the known conventions."""
    if convention not in INSTRUCTION_CONVENTIONS:
        raise ValueError(
            f"{option}={convention!r} is not an instruction convention; choose one of "
            f"{', '.join(INSTRUCTION_CONVENTIONS)}"
        )
    return convention


def task_language(task_name: str) -> str:
    """LIBERO's ``task.language`` of a task name (or BDDL / demo file name): the words after the scene prefix.

    ``KITCHEN_SCENE3_turn_on_the_stove`` → "turn on the stove" (``MAIN_TABLE_SCENE1_…``, ``STUDY_TABLESCENE_…`` too);
    ``pick_up_the_black_bowl_on_the_plate.bddl`` → "pick up the black bowl on the plate".
    """
    name = Path(str(task_name)).name
    for suffix in (".hdf5", ".bddl"):
        name = name[: -len(suffix)] if name.endswith(suffix) else name
    name = name[: -len("_demo")] if name.endswith("_demo") else name
    return _SCENE.sub("", name).replace("_", " ").strip()


def uses_bddl_text(suite: str | None, convention: str) -> bool:
    """Whether a task of ``suite`` is prompted with its BDDL text under ``convention`` (under ``task_language``:
    where the suite table says the standard scripts do; a suite it does not know counts as a base suite)."""
    check_convention(convention, "instruction")
    if convention == BDDL:
        return True
    if suite is None:
        return False
    try:
        known = Suite.of(suite)
    except ValueError:  # a suite the table does not know counts as a base suite
        return False
    return known.instruction_source == BDDL_TEXT


def task_instruction(
    suite: str | None, task_name: str, bddl_text: str, convention: str = TASK_LANGUAGE
) -> str:
    """The instruction of one task under ``convention`` (whitespace normalized).

    Args:
        suite: the task's suite (``libero_goal``, ``libero_goal_lan``, ...); None when unknown (a base suite).
        task_name: the task's name or BDDL file name (LIBERO derives ``task.language`` from it).
        bddl_text: the BDDL file's ``(:language ...)`` text.
        convention: ``task_language`` or ``bddl``.
    """
    text = bddl_text if uses_bddl_text(suite, convention) else task_language(task_name)
    return " ".join(str(text).split())
