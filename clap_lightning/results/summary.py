"""Success rates of closed-loop episodes, per task, per suite, in the LIBERO-PRO table and overall, with 95 %
Wilson intervals: the one aggregation the results file of ``evaluate`` and the rollout callback report."""

from __future__ import annotations

import math
from collections import defaultdict

from clap_lightning.sim.suites import TABLE_COLUMNS, Suite


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate (95 % for ``z=1.96``); ``(0, 1)`` when ``n == 0``."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    return (max(0.0, centre - half), min(1.0, centre + half))


def _rate(successes: int, n: int) -> dict:
    low, high = wilson_interval(successes, n)
    return {
        "episodes": n,
        "successes": successes,
        "success_rate": successes / n if n else None,
        "ci95": [round(low, 4), round(high, 4)],
    }


def summarize(episodes: list[dict], validity: dict | None = None) -> dict:
    """Per-task, per-suite, LIBERO-PRO table and overall success of per-episode records (``EpisodeResult.record()``:
    ``suite``, ``task_id``, ``success``, ``error``, ``instruction``).

    Args:
        episodes: the records.
        validity: generated suites' per-task checks (``validity.prepare_suites``: ``{suite: {task_id: record}}``,
            task ids as ints or strings); each task of such a suite then carries its ``validity`` record, and its
            table cell the scripted expert's successes over the tasks run.

    Returns:
        ``{"tasks": [...], "suites": {suite: ...}, "pro_table": {base: {column: cell}}, "overall": ...}``; every
        rate has its episode and success counts and its 95 % interval. The table has one row per base suite and
        a column per suite run of it (``original``, the dimensions ``object``, ``swap``, ``lan``, ``task``,
        ``env``, a combination such as ``env+swap``, an installed suite's ``with_mug``); a cell is the suite's
        rate with its ``suite`` name and, for a generated suite, ``expert``: the expert's successes and
        episodes on the tasks run (None where it was not measured).
    """
    validity = {
        suite: {int(task_id): record for task_id, record in tasks.items()}
        for suite, tasks in (validity or {}).items()
    }
    per_task: dict[tuple[str, int], list[dict]] = defaultdict(list)
    for record in episodes:
        per_task[(record["suite"], record["task_id"])].append(record)
    tasks = []
    for (suite, task_id), records in sorted(per_task.items()):
        successes = sum(bool(r["success"]) for r in records)
        errors = sum(r.get("error") is not None for r in records)
        task = {
            "suite": suite,
            "task_id": task_id,
            "instruction": records[0].get("instruction", ""),
            "errors": errors,
        } | _rate(successes, len(records))
        if task_id in validity.get(suite, {}):
            task["validity"] = validity[suite][task_id]
        tasks.append(task)
    suites = {}
    for suite in sorted({t["suite"] for t in tasks}):
        in_suite = [t for t in tasks if t["suite"] == suite]
        suites[suite] = {"tasks": len(in_suite), "errors": sum(t["errors"] for t in in_suite)} | _rate(
            sum(t["successes"] for t in in_suite), sum(t["episodes"] for t in in_suite)
        )
    table: dict[str, dict[str, dict]] = {}
    for suite, summary in suites.items():
        entry = Suite.of(suite)
        cell = {"suite": suite, **{k: summary[k] for k in ("episodes", "successes", "success_rate", "ci95")}}
        if entry.generated:
            checks = [t["validity"].get("expert") for t in tasks if t["suite"] == suite and "validity" in t]
            measured = [c for c in checks if c is not None]
            cell["expert"] = (
                {
                    "successes": sum(c["successes"] for c in measured),
                    "episodes": sum(c["episodes"] for c in measured),
                }
                if measured
                else None
            )
        table.setdefault(entry.base, {})[entry.column] = cell
    overall = _rate(sum(s["successes"] for s in suites.values()), sum(s["episodes"] for s in suites.values()))
    return {"tasks": tasks, "suites": suites, "pro_table": table, "overall": overall}


def table_columns(pro_table: dict) -> list[str]:
    """The LIBERO-PRO table's columns present in ``pro_table``: the paper's order (``suites.TABLE_COLUMNS``),
    then combinations and installed suites' columns in name order."""
    present = {column for row in pro_table.values() for column in row}
    return [c for c in TABLE_COLUMNS if c in present] + sorted(present - set(TABLE_COLUMNS))
