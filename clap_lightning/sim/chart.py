"""The per-task success chart ``evaluate`` writes beside its results file (``<output>.png``)."""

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
