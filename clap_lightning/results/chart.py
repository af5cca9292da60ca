"""The success chart ``evaluate`` writes beside its results file (``<output>.png``): every task's bar and, when a
LIBERO-PRO variant was run, the LIBERO-PRO table above them (base suites × dimensions and combinations)."""

from __future__ import annotations

from pathlib import Path


def chart_path(results_path: str | Path) -> Path:
    path = Path(results_path)
    return path.with_name(path.stem + ".png")


def success_chart(data: dict, path: str | Path) -> Path:
    """Horizontal bars of every task's success rate with its 95 % Wilson interval, grouped by suite (each suite's
    overall rate as a dashed line), from the content of a results file; written as PNG to ``path``."""
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    tasks = data["tasks"]
    suites = list(dict.fromkeys(t["suite"] for t in tasks))
    colours = plt.get_cmap("tab10")
    height = max(2.5, 0.32 * len(tasks) + 1.4)
    pro_table = data.get("pro_table") or {}
    with_table = any(column != "original" for row in pro_table.values() for column in row)
    if with_table:
        table_height = 0.55 * len(pro_table) + 1.3
        figure, (table_axis, axis) = plt.subplots(
            2, 1, figsize=(9, height + table_height), dpi=110,
            gridspec_kw={"height_ratios": [table_height, height]},
        )  # fmt: skip
        _pro_table(table_axis, pro_table)
    else:
        figure, axis = plt.subplots(figsize=(9, height), dpi=110)
    labels, positions, y = [], [], 0
    for index, suite in enumerate(suites):
        rows = [t for t in tasks if t["suite"] == suite]
        start = y
        for task in rows:
            rate = task["success_rate"] or 0.0
            low, high = task["ci95"]
            axis.barh(y, 100 * rate, color=colours(index % 10), alpha=0.85)
            axis.errorbar(
                100 * rate,
                y,
                xerr=[[100 * (rate - low)], [100 * (high - rate)]],
                fmt="none",
                ecolor="black",
                capsize=3,
                linewidth=1,
            )
            axis.text(101, y, f"{task['successes']}/{task['episodes']}", va="center", fontsize=8)
            labels.append(f"{suite} · task {task['task_id']}")
            positions.append(y)
            y += 1
        overall = data["suites"][suite]["success_rate"] or 0.0
        axis.plot([100 * overall] * 2, [start - 0.45, y - 0.55], linestyle="--", color="black", linewidth=1)
        y += 0.5  # a gap between suites
    axis.set_yticks(positions, labels, fontsize=8)
    axis.invert_yaxis()
    axis.set_xlim(0, 112)
    axis.set_xlabel("success rate (%); whiskers: 95 % Wilson interval; dashed: suite overall")
    overall = data["overall"]
    policy = data.get("policy", {})
    source = Path(policy.get("checkpoint") or policy.get("kind") or "policy").name
    axis.set_title(
        f"{source}: {overall['successes']}/{overall['episodes']} episodes succeed "
        f"({100 * (overall['success_rate'] or 0):.1f} %)",
        fontsize=10,
    )
    axis.grid(axis="x", alpha=0.3)
    figure.tight_layout()
    path = Path(path)
    figure.savefig(path)
    plt.close(figure)
    return path


def _pro_table(axis, pro_table: dict) -> None:
    """The LIBERO-PRO table as a heat map: a cell's colour is its success rate, its text the rate, the 95 %
    Wilson interval and (generated suites) the scripted expert's successes on the tasks run."""
    from clap_lightning.results.summary import table_columns

    columns = table_columns(pro_table)
    bases = list(pro_table)
    rates = [[(pro_table[b].get(c) or {}).get("success_rate") for c in columns] for b in bases]
    shown = [[float("nan") if r is None else 100 * r for r in row] for row in rates]
    axis.imshow(shown, cmap="RdYlGn", vmin=0, vmax=100, aspect="auto")
    for i, base in enumerate(bases):
        for j, column in enumerate(columns):
            cell = pro_table[base].get(column)
            if cell is None or cell["success_rate"] is None:
                continue
            low, high = cell["ci95"]
            text = f"{100 * cell['success_rate']:.0f} %\n[{100 * low:.0f}, {100 * high:.0f}]"
            if cell.get("expert") is not None:
                text += f"\nexpert {cell['expert']['successes']}/{cell['expert']['episodes']}"
            axis.text(j, i, text, ha="center", va="center", fontsize=7)
    axis.set_xticks(range(len(columns)), columns, fontsize=8)
    axis.set_yticks(range(len(bases)), bases, fontsize=8)
    axis.xaxis.tick_top()
    axis.set_title("LIBERO-PRO table: success (%), 95 % Wilson interval", fontsize=9)
