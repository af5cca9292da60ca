"""The scripted expert on every LIBERO-PRO dimension of the four base suites: is each variant solvable?

For each base suite, its original and each of the five dimensions (the precomputed ``_object``, ``_swap``,
``_lan`` and ``_task`` suites and the generated ``_env``, plus any ``--combinations``), runs the privileged
scripted pick-and-place expert through ``evaluate`` on the first ``--tasks`` tasks and ``--episodes`` init
states, and prints its success per base suite × dimension (physics only, no frames)::

    python benchmarks/pro_expert.py --tasks 2 --episodes 2 --output runs/pro_expert

The expert only does pick-and-place goals (``On`` / ``In``): a 0 on a task that opens a drawer or turns on a
stove says the expert cannot do it, not that the variant is broken. The generated suites' still-robot drift is
printed beside them (``clap_lightning.sim.validity``).
"""

from __future__ import annotations

import json
from pathlib import Path

BASES = ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
DIMENSIONS = ["original", "object", "swap", "lan", "task", "env"]


def pro_expert(
    bases: list[str] = BASES,  # noqa: B006 - shown by --help; never mutated
    tasks: int = 2,
    episodes: int = 2,
    combinations: list[str] = [],  # noqa: B006
    output: str = "runs/pro_expert",
    num_workers: int = 2,
) -> dict:
    """Run the scripted expert on every base suite × dimension; print and return its success.

    Args:
        bases: the base suites.
        tasks: tasks ``0 .. n - 1`` of every suite.
        episodes: init states ``0 .. n - 1`` of every task.
        combinations: generated combinations to add as columns, e.g. ``[env+swap]`` (``<base>+env+swap``).
        output: folder of the results file (resumable) and ``pro_expert.json``.
        num_workers: simulator processes.
    """
    from clap_lightning.commands.evaluate import evaluate
    from clap_lightning.results.summary import table_columns
    from clap_lightning.sim.protocol import EpisodeSelection, RolloutProtocol

    names = {"original": "{b}", "env": "{b}_env"} | {d: "{b}_" + d for d in ("object", "swap", "lan", "task")}
    names |= {c: "{b}+" + c for c in combinations}
    suites = [names[d].format(b=b) for b in bases for d in [*DIMENSIONS, *combinations]]
    out = Path(output)
    data = evaluate(
        policy="expert",
        output=str(out / "expert.json"),
        selection=EpisodeSelection(suites, list(range(tasks)), episodes_per_task=episodes),
        num_workers=num_workers,
        protocol=RolloutProtocol(camera_size=32),
        progress=True,
    )
    table = data["pro_table"]
    columns = table_columns(table)
    print(
        f"\nscripted expert, tasks 0..{tasks - 1} x init states 0..{episodes - 1} per suite (successes / episodes)"
    )
    print(f"{'':16}" + "".join(f"{c:>12}" for c in columns))
    for base, row in table.items():
        cells = [f"{row[c]['successes']}/{row[c]['episodes']}" if c in row else "-" for c in columns]
        print(f"{base:16}" + "".join(f"{c:>12}" for c in cells))
    for task in data["tasks"]:
        if "validity" in task:
            v = task["validity"]
            print(
                f"{task['suite']} task {task['task_id']}: still-robot drift {v['drift_mm']:.1f} mm "
                f"({v['drift_object']}){'  objects move by themselves' if v['objects_move'] else ''}"
                + (f"; unchanged by {v['unchanged_dimensions']}" if v["unchanged_dimensions"] else "")
            )
    (out / "pro_expert.json").write_text(json.dumps({"pro_table": table, "tasks": data["tasks"]}, indent=1))
    return table


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(pro_expert, as_positional=False)
