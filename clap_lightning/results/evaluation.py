"""``evaluate``'s run: the driver's episodes (``sim.evaluate.run_selection``) into the resumable results file, then
its chart and the per-suite table."""

from __future__ import annotations

import json
from pathlib import Path

from clap_lightning.results.file import ResultsFile, protocol_fingerprint
from clap_lightning.sim.evaluate import EvaluatedPolicy, run_selection
from clap_lightning.sim.protocol import EpisodeSelection, Key, RolloutProtocol, settle_protocol
from clap_lightning.sim.rollout import EnvFactory, EpisodeResult, libero_env
from clap_lightning.sim.shards import Shards


def run_evaluation(
    policy: EvaluatedPolicy,
    selection: EpisodeSelection,
    output: str,
    protocol: RolloutProtocol | None = None,
    num_workers: int = 1,
    record_video: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    env_factory: EnvFactory | None = None,
) -> dict:
    """Run ``policy`` on the episodes of ``selection`` into the results file ``output`` (`run_selection`).

    Episode ``i`` of every task starts from init state ``i`` and the fixture placement the standard sequential
    run gives it, whichever worker runs it and in whatever order. The file is rewritten after every episode;
    running again with the same ``output`` resumes it (finished episodes are skipped). Under ``torchrun`` /
    ``srun`` every rank runs its shard into a part file; rank 0 merges the gathered records (``shards``). The
    per-task success chart goes beside the file (``<output stem>.png``), videos (``record_video``) into
    ``<output stem>_videos/``.

    Args:
        policy: what runs (`EvaluatedPolicy`).
        selection: the episodes.
        output: the JSON results file.
        protocol: how episodes are run and judged; None is the standard protocol. It is settled with what the
            policy declares (``settle_protocol``) and goes into the file's fingerprint.
        num_workers: parallel simulator processes; 0 runs in this process.
        record_video: render every step and write one captioned mp4 per episode.
        overwrite: discard an existing ``output`` instead of resuming it.
        progress: show a progress bar and print the summary.
        env_factory: ``(suite, task_id, protocol) -> env`` instead of the LIBERO env (tests).

    Returns:
        The results file content.
    """
    from clap_lightning.sim.workers import EpisodeWorkers

    workers = EpisodeWorkers(num_workers)  # checks num_workers before anything is built
    keys = selection.keys()
    protocol = settle_protocol(protocol if protocol is not None else RolloutProtocol(), policy.declared)
    env_factory, renderer = _environment(env_factory)
    generated = {}
    if env_factory is libero_env:  # generated LIBERO-PRO suites: built and checked once, before any worker
        from clap_lightning.sim.validity import prepare_suites

        generated = prepare_suites(keys, protocol, progress=progress)
    header = _results_header(policy, protocol, keys, renderer, generated)
    shards = Shards.from_environment()
    if shards.distributed:
        if overwrite and shards.rank == 0:
            for path in shards.part_paths(output):
                path.unlink()
        shards.join()  # the other ranks read the files only after rank 0 cleared them
    results = ResultsFile(output, header, overwrite=overwrite)
    writer = results
    if shards.distributed:  # this rank's shard goes to its own part file; rank 0 merges them at the end
        writer = ResultsFile(shards.part_path(output), header, overwrite=overwrite)
        _read_parts(results, shards, output, header)  # earlier runs' parts, whatever their rank count
    else:
        results.write(complete=all(key in results.episodes for key in keys))

    def on_result(result: EpisodeResult) -> None:
        if result.video is not None:
            _write_video(result, output)
        writer.add(result)

    title = f"LIBERO eval (rank {shards.rank} of {shards.size})" if shards.distributed else "LIBERO eval"
    ran = run_selection(
        policy, selection, protocol, workers, shards, env_factory, record_video,
        done=results.episodes, title=title, progress=progress, on_result=on_result,
    )  # fmt: skip
    if not shards.distributed:
        return _finish(results, keys, output, progress)
    if shards.rank == 0:
        results.episodes.update({(r["suite"], r["task_id"], r["episode"]): r for r in ran.records})
        _finish(results, keys, output, progress)
        for path in shards.part_paths(output):
            path.unlink()
    shards.join()  # the merged file is written
    shards.leave()
    return json.loads(Path(output).read_text())


def _environment(env_factory: EnvFactory | None) -> tuple[EnvFactory, str]:
    """The env factory to run (None: the LIBERO env) and the renderer the fingerprint names: the one selected
    for LIBERO (workers inherit its ``MUJOCO_GL``), else the factory's own ``renderer`` or ``"custom"``."""
    if env_factory is None:
        from clap_lightning.sim.env import select_renderer

        return libero_env, select_renderer()
    return env_factory, getattr(env_factory, "renderer", "custom")


def _results_header(
    policy: EvaluatedPolicy, protocol: RolloutProtocol, keys: list[Key], renderer: str, generated: dict
) -> dict:
    """The results file's header: the policy's record, the fingerprint of the protocol, renderer, selection and
    generated suites' specs, and the generated suites' validity checks."""
    specs = {suite: entry["spec"] for suite, entry in generated.items()}
    fingerprint = protocol_fingerprint(protocol, renderer, keys, specs)
    header = {"policy": policy.record, "fingerprint": fingerprint}
    if generated:
        # task ids as strings, as the JSON file holds them
        header["validity"] = {
            suite: {str(task_id): check for task_id, check in entry["tasks"].items()}
            for suite, entry in generated.items()
        }
    return header


def _write_video(result: EpisodeResult, output: str) -> None:
    """The episode's captioned mp4 beside the results file; its path goes into the record, the frames do not."""
    from clap_lightning.sim.video import write_episode_video

    name = f"{result.suite}_task{result.task_id}_ep{result.episode}.mp4"
    path = Path(output).with_name(Path(output).stem + "_videos") / name
    result.video_path = str(write_episode_video(result, str(path)))
    result.video = result.notes = None


def _read_parts(results: ResultsFile, shards: Shards, output: str, header: dict) -> None:
    """Add the episodes of every part file beside ``output`` (each checked against ``header``)."""
    for path in shards.part_paths(output):
        results.episodes.update(ResultsFile(path, header).episodes)


def _finish(results: ResultsFile, keys: list, output: str, progress: bool) -> dict:
    """Write the results file (complete when every selected episode is in it), its chart and the summary."""
    from clap_lightning.results.chart import chart_path, success_chart

    missing = [key for key in keys if key not in results.episodes]
    data = results.write(complete=not missing)
    if data["tasks"]:
        success_chart(data, chart_path(output))
    if progress:
        _print_summary(data)
        print(f"results: {output}; chart: {chart_path(output)}")
    return data


def _print_summary(data: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    from clap_lightning.results.summary import table_columns
    from clap_lightning.sim.validity import describe

    console = Console()
    if not console.is_terminal:  # a log file or pipe: no 80-column wrap of the table
        console = Console(width=160)
    table = Table(title="LIBERO / LIBERO-PRO success rate (%), 95 % Wilson interval; [expert: its successes]")
    columns = table_columns(data["pro_table"])
    table.add_column("suite")
    for column in columns:
        table.add_column(column, justify="right")
    for base, row in data["pro_table"].items():
        table.add_row(base, *(_cell(row.get(c)) for c in columns))
    console.print(table)
    for task in data["tasks"]:
        if "validity" in task:
            console.print(
                f"{task['suite']} task {task['task_id']}: policy {task['successes']}/{task['episodes']}; "
                + describe(task["validity"])
            )


def _cell(cell: dict | None) -> str:
    if cell is None or cell["success_rate"] is None:
        return "-"
    low, high = cell["ci95"]
    text = f"{100 * cell['success_rate']:.1f} [{100 * low:.0f}, {100 * high:.0f}]"
    expert = cell.get("expert")
    if expert is not None:
        text += f" [expert {expert['successes']}/{expert['episodes']}]"
    return text
