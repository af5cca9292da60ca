"""Success rates of closed-loop episodes, per task, per suite, in the LIBERO-PRO table and overall, with 95 %
Wilson intervals: the one aggregation the results file of ``evaluate`` and the rollout callback report."""

from __future__ import annotations

import math
from collections import defaultdict

from clap_lightning.sim.suites import Suite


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


def summarize(episodes: list[dict]) -> dict:
    """Per-task, per-suite, LIBERO-PRO table and overall success of per-episode records (``EpisodeResult.record()``:
    ``suite``, ``task_id``, ``success``, ``error``, ``instruction``).

    Returns:
        ``{"tasks": [...], "suites": {suite: ...}, "pro_table": {base: {column: rate}}, "overall": ...}``; every
        rate has its episode and success counts and its 95 % interval. The table has one row per base suite and
        the columns ``original``, ``lan``, ``object``, ``swap``, ``task`` that were run.
    """
    per_task: dict[tuple[str, int], list[dict]] = defaultdict(list)
    for record in episodes:
        per_task[(record["suite"], record["task_id"])].append(record)
    tasks = []
    for (suite, task_id), records in sorted(per_task.items()):
        successes = sum(bool(r["success"]) for r in records)
        errors = sum(r.get("error") is not None for r in records)
        tasks.append(
            {
                "suite": suite,
                "task_id": task_id,
                "instruction": records[0].get("instruction", ""),
                "errors": errors,
            }
            | _rate(successes, len(records))
        )
    suites = {}
    for suite in sorted({t["suite"] for t in tasks}):
        in_suite = [t for t in tasks if t["suite"] == suite]
        suites[suite] = {"tasks": len(in_suite), "errors": sum(t["errors"] for t in in_suite)} | _rate(
            sum(t["successes"] for t in in_suite), sum(t["episodes"] for t in in_suite)
        )
    table: dict[str, dict[str, float | None]] = {}
    for suite, summary in suites.items():
        entry = Suite.of(suite)
        table.setdefault(entry.base, {})[entry.perturbation or "original"] = summary["success_rate"]
    overall = _rate(sum(s["successes"] for s in suites.values()), sum(s["episodes"] for s in suites.values()))
    return {"tasks": tasks, "suites": suites, "pro_table": table, "overall": overall}
