"""The LIBERO / LIBERO-PRO suite table: what the evaluation protocol knows of each suite, in one place.

Each `Suite` says which base suite it derives from, how LIBERO-PRO perturbs it, how many tasks and init states
it has, its policy step limit and where the text the standard scripts prompt with comes from. A new suite (a
LIBERO-PRO dimension, a generated suite) is one more entry of `SUITES`.
"""

from __future__ import annotations

from dataclasses import dataclass

TASK_NAME = "task_name"
"""Instruction source: LIBERO's ``task.language``, derived from the task's (BDDL file) name."""
BDDL_TEXT = "bddl_text"
"""Instruction source: the BDDL file's ``(:language ...)`` text."""


@dataclass(frozen=True)
class Suite:
    """One suite of the table.

    Args:
        name: the suite's benchmark name (``libero_goal``, ``libero_goal_swap``, ...).
        base: the LIBERO suite it derives from (itself for a base suite).
        perturbation: the LIBERO-PRO perturbation (``lan``, ``object``, ``swap``, ``task``); None for a base suite.
        num_tasks: tasks in the suite.
        step_limit: the policy step limit of the published evaluation scripts (wait steps not included).
        instruction_source: what the standard scripts prompt with (the ``task_language`` convention):
            ``task_name`` (``task.language``) or ``bddl_text``, where the perturbed instruction is the BDDL
            text and ``task.language`` still names the unperturbed task.
        init_states: fixed init states per task (episode ``i`` starts from init state ``i``).
    """

    name: str
    base: str
    perturbation: str | None
    num_tasks: int
    step_limit: int
    instruction_source: str = TASK_NAME
    init_states: int = 50

    @classmethod
    def of(cls, name: str) -> Suite:
        """The table's entry of ``name``, or a ``ValueError`` naming the supported suites."""
        try:
            return SUITES[name]
        except KeyError:
            raise ValueError(f"{name!r} is not a supported suite; supported: {', '.join(SUITES)}") from None


_BASES = {  # name: (tasks, step limit of the published scripts)
    "libero_spatial": (10, 220),
    "libero_object": (10, 280),
    "libero_goal": (10, 300),
    "libero_10": (10, 520),
    "libero_90": (90, 400),
}
PRO_PERTURBATIONS: dict[str, str] = {
    "lan": BDDL_TEXT,
    "object": TASK_NAME,
    "swap": TASK_NAME,
    "task": BDDL_TEXT,
}
"""LIBERO-PRO's variants of the four 10-task suites (``<suite>_<perturbation>``) → their instruction source."""


def _table() -> dict[str, Suite]:
    suites = {name: Suite(name, name, None, tasks, limit) for name, (tasks, limit) in _BASES.items()}
    for base, (tasks, limit) in _BASES.items():
        if tasks != 10:  # libero_90 has no LIBERO-PRO variants
            continue
        for perturbation, source in PRO_PERTURBATIONS.items():
            name = f"{base}_{perturbation}"
            suites[name] = Suite(name, base, perturbation, tasks, limit, source)
    return suites


SUITES: dict[str, Suite] = _table()
"""Every suite the protocol evaluates: the five LIBERO suites, then the LIBERO-PRO variants."""
BASE_SUITES: tuple[str, ...] = tuple(name for name, s in SUITES.items() if s.perturbation is None)
DEFAULT_SUITES: list[str] = ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
"""The four 10-task suites the published LIBERO numbers are reported on."""


def suite_names() -> list[str]:
    """The names of the table's suites (the installed package may define more variants; see ``env``)."""
    return list(SUITES)


def check_task_ids(suite_name: str, task_ids, num_tasks: int) -> None:
    """Refuse task ids outside ``0 .. num_tasks - 1`` of ``suite_name`` (the table's count, or the installed
    benchmark's for a suite the table does not know)."""
    for task_id in task_ids:
        if not 0 <= task_id < num_tasks:
            raise ValueError(
                f"task id {task_id} is out of range for suite {suite_name!r} (tasks 0..{num_tasks - 1})"
            )


def check_init_states(suite_name: str, task_id: int | None, init_states, count: int) -> None:
    """Refuse init-state indices outside ``0 .. count - 1`` of one task (``task_id``) or of every task of the
    suite (``task_id`` None: the table's count)."""
    bad = [i for i in init_states if not 0 <= i < count]
    if bad:
        where = f"suite {suite_name!r}" if task_id is None else f"{suite_name!r} task {task_id}"
        raise ValueError(f"init states {bad} are out of range for {where} (init states 0..{count - 1})")
