"""Paired comparison of two ``evaluate`` results files (the ``compare`` command: ``compare --a A.json --b B.json``).

Episode ``i`` of a task starts from the same init state and fixture placement in every run of the protocol
with the same seed (and, for a generated suite, the same generated scenes), so two policies' episodes pair up by
``(suite, task_id, episode)`` where both files' ``START_KEYS`` agree. Only the discordant pairs (one succeeds,
the other fails) carry information about the difference: McNemar's exact test on them, and the paired
difference in success rate with the Agresti–Min interval.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from clap_lightning.sim.generated import same_generation

PROTOCOL_KEYS = ("protocol", "step_limits", "renderer", "instruction", "versions", "generated")
"""Fingerprint entries that must agree for two results files to be compared without a warning."""

START_KEYS = ("protocol.seed", "episode_placement", "generated")
"""Fingerprint entries that decide where episode ``i`` of a suite starts (the seed moves the fixtures of the
``i``-th reset; a generated suite's spec is its scenes): episodes pair up only where these agree."""


def _start(fingerprint: dict, suite: str) -> dict:
    """What decides where the episodes of ``suite`` start, read from a results file's fingerprint."""
    return {
        "protocol.seed": (fingerprint.get("protocol") or {}).get("seed"),
        "episode_placement": fingerprint.get("episode_placement"),
        "generated": (fingerprint.get("generated") or {}).get(suite),
    }


def mcnemar_exact(a_only: int, b_only: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts (binomial test of ``a_only`` against 1/2)."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    k = min(a_only, b_only)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired_difference_interval(a_only: int, b_only: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Agresti–Min interval (95 % for ``z=1.96``) of the paired difference ``rate(A) − rate(B)`` over ``n``
    pairs: the Wald interval after adding 1/2 to each of the four cells of the pair table."""
    if n == 0:
        return (-1.0, 1.0)
    m = n + 2
    p12, p21 = (a_only + 0.5) / m, (b_only + 0.5) / m
    diff = p12 - p21
    half = z * math.sqrt(max(p12 + p21 - diff * diff, 0.0) / m)
    return (max(-1.0, diff - half), min(1.0, diff + half))


def _load(path: str, role: str) -> dict:
    file = Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"compare: {role} results file {path!r} does not exist")
    try:
        data = json.loads(file.read_text())
    except ValueError as error:
        raise ValueError(f"compare: {role} results file {path!r} is not valid JSON ({error})") from error
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise ValueError(f"compare: {path!r} has no 'episodes' list; is it a results file of `evaluate`?")
    for i, record in enumerate(data["episodes"]):
        missing = [k for k in ("suite", "task_id", "episode", "success") if k not in record]
        if missing:
            raise ValueError(f"compare: {path!r} episode record {i} lacks {missing}")
    return data


def protocol_differences(a: dict, b: dict) -> list[str]:
    """Names of the fingerprint entries (and protocol fields) that differ between two results files."""
    fa, fb = a.get("fingerprint", {}), b.get("fingerprint", {})
    differences = []
    for key in PROTOCOL_KEYS:
        va, vb = fa.get(key), fb.get(key)
        if key == "protocol" and isinstance(va, dict) and isinstance(vb, dict):
            differences += [f"protocol.{k}" for k in sorted(set(va) | set(vb)) if va.get(k) != vb.get(k)]
        elif key == "generated" and isinstance(va, dict) and isinstance(vb, dict):
            shared = set(va) & set(vb)
            differences += [f"{key}.{k}" for k in sorted(shared) if not same_generation(va[k], vb[k])]
        elif key == "step_limits" and isinstance(va, dict) and isinstance(vb, dict):
            shared = set(va) & set(vb)
            differences += [f"{key}.{k}" for k in sorted(shared) if va[k] != vb[k]]
        elif va != vb:
            differences.append(key)
    return differences


def _row(pairs: list[tuple[bool, bool]]) -> dict:
    n = len(pairs)
    both = sum(a and b for a, b in pairs)
    a_only = sum(a and not b for a, b in pairs)
    b_only = sum(b and not a for a, b in pairs)
    low, high = paired_difference_interval(a_only, b_only, n)
    return {
        "pairs": n,
        "a_successes": both + a_only,
        "b_successes": both + b_only,
        "a_rate": (both + a_only) / n if n else None,
        "b_rate": (both + b_only) / n if n else None,
        "a_only": a_only,
        "b_only": b_only,
        "difference": (a_only - b_only) / n if n else None,
        "difference_ci95": [round(low, 4), round(high, 4)],
        "mcnemar_p": mcnemar_exact(a_only, b_only),
    }


def compare_results(a_path: str, b_path: str) -> dict:
    """Pair the episodes of two results files by ``(suite, task_id, episode)`` and compare them per suite; a
    suite whose episodes start differently in the two files (``START_KEYS``) pairs none of them.

    Returns ``{"a", "b", "protocol_differences", "unpaired", "different_starts": {suite: [keys]}, "suites":
    {suite: row}, "pro_table": {base: {column: row}}, "overall": row}``; a row has the pair count, both success rates, the discordant counts
    ``a_only`` / ``b_only``, the difference ``rate(A) − rate(B)`` with its 95 % interval and McNemar's exact
    p-value; the LIBERO-PRO table holds the suites' rows under their base suite and column.
    """
    from clap_lightning.sim.suites import Suite

    a, b = _load(a_path, "first"), _load(b_path, "second")
    episodes_a = {(r["suite"], r["task_id"], r["episode"]): bool(r["success"]) for r in a["episodes"]}
    episodes_b = {(r["suite"], r["task_id"], r["episode"]): bool(r["success"]) for r in b["episodes"]}
    starts = {}  # per suite of both files: the start keys that differ (its episodes are not the same episodes)
    for suite in sorted({k[0] for k in episodes_a} & {k[0] for k in episodes_b}):
        start_a, start_b = _start(a.get("fingerprint", {}), suite), _start(b.get("fingerprint", {}), suite)
        differ = [
            key
            for key in START_KEYS
            if (
                not same_generation(start_a[key], start_b[key])
                if key == "generated"
                else start_a[key] != start_b[key]
            )
        ]
        if differ:
            starts[suite] = [f"{key}.{suite}" if key == "generated" else key for key in differ]
    shared = sorted(k for k in set(episodes_a) & set(episodes_b) if k[0] not in starts)
    if not shared:
        why = "".join(f"; {suite} starts differently ({', '.join(keys)})" for suite, keys in starts.items())
        raise ValueError(
            f"compare: {a_path!r} and {b_path!r} share no episode (paired by suite, task_id and episode "
            f"where {', '.join(START_KEYS)} agree){why}"
        )
    suites = {}
    for suite in sorted({key[0] for key in shared}):
        suites[suite] = _row([(episodes_a[k], episodes_b[k]) for k in shared if k[0] == suite])
    pro_table: dict[str, dict[str, dict]] = {}
    for suite, row in suites.items():
        entry = Suite.of(suite)
        pro_table.setdefault(entry.base, {})[entry.column] = row
    return {
        "a": str(a_path),
        "b": str(b_path),
        "protocol_differences": protocol_differences(a, b),
        "unpaired": {"a": len(set(episodes_a) - set(shared)), "b": len(set(episodes_b) - set(shared))},
        "different_starts": starts,
        "suites": suites,
        "pro_table": pro_table,
        "overall": _row([(episodes_a[k], episodes_b[k]) for k in shared]),
    }


def print_comparison(comparison: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    if not console.is_terminal:  # a log file or pipe: no 80-column wrap of the table
        console = Console(width=120)
    if comparison["protocol_differences"]:
        console.print(
            "[bold yellow]warning[/]: the two runs' protocols differ in "
            + ", ".join(comparison["protocol_differences"])
            + "; the difference below is not the policies' alone"
        )
    unpaired = comparison["unpaired"]
    if unpaired["a"] or unpaired["b"]:
        console.print(f"episodes without a partner (left out): A {unpaired['a']}, B {unpaired['b']}")
    for suite, keys in comparison.get("different_starts", {}).items():
        console.print(f"{suite}: not paired, its episodes start differently ({', '.join(keys)})")
    table = Table(title=f"A = {comparison['a']}  vs  B = {comparison['b']} (paired episodes)")
    for column in ("suite", "pairs", "A %", "B %", "A only", "B only", "A − B %", "95 % CI", "McNemar p"):
        table.add_column(column, justify="left" if column == "suite" else "right", no_wrap=True)
    rows = [*comparison["suites"].items(), ("all", comparison["overall"])]
    for suite, row in rows:
        low, high = row["difference_ci95"]
        table.add_row(
            suite,
            str(row["pairs"]),
            f"{100 * row['a_rate']:.1f}",
            f"{100 * row['b_rate']:.1f}",
            str(row["a_only"]),
            str(row["b_only"]),
            f"{100 * row['difference']:+.1f}",
            f"[{100 * low:+.1f}, {100 * high:+.1f}]",
            f"{row['mcnemar_p']:.3g}",
        )
    console.print(table)
    pro_table = comparison.get("pro_table") or {}
    if any(column != "original" for row in pro_table.values() for column in row):
        from clap_lightning.results.summary import table_columns

        columns = table_columns(pro_table)
        pro = Table(title="LIBERO-PRO table: A − B (%) [95 % CI], paired")
        pro.add_column("suite", no_wrap=True)
        for column in columns:
            pro.add_column(column, justify="right", no_wrap=True)
        for base, row in pro_table.items():
            cells = []
            for column in columns:
                cell = row.get(column)
                if cell is None:
                    cells.append("-")
                    continue
                low, high = cell["difference_ci95"]
                cells.append(f"{100 * cell['difference']:+.1f} [{100 * low:+.0f}, {100 * high:+.0f}]")
            pro.add_row(base, *cells)
        console.print(pro)
