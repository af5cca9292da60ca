"""The ``evaluate`` command: closed-loop LIBERO / LIBERO-PRO evaluation into a resumable JSON results file.

``python -m clap_lightning evaluate --checkpoint CKPT --suites '[libero_spatial, libero_spatial_lan]'``
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from clap_lightning.progress import EpisodeProgress
from clap_lightning.sim.protocol import RolloutProtocol, episode_keys, shard
from clap_lightning.sim.rollout import EnvFactory, EpisodeResult, libero_env
from clap_lightning.sim.shards import Shards
from clap_lightning.sim.suites import DEFAULT_SUITES, Suite

RESULTS_VERSION = 1
POLICIES = ("model", "expert", "replay")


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
    """Per-task, per-suite and LIBERO-PRO table summaries of per-episode records."""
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
    # the LIBERO-PRO table: one row per base suite, columns original / lan / object / swap / task
    table: dict[str, dict[str, float | None]] = {}
    for suite, summary in suites.items():
        entry = Suite.of(suite)
        table.setdefault(entry.base, {})[entry.perturbation or "original"] = summary["success_rate"]
    overall = _rate(sum(s["successes"] for s in suites.values()), sum(s["episodes"] for s in suites.values()))
    return {"tasks": tasks, "suites": suites, "pro_table": table, "overall": overall}


def protocol_fingerprint(protocol: RolloutProtocol, suites: list[str], renderer: str | None) -> dict:
    """Everything that must match for two results to be comparable (and for a file to be resumed)."""
    from clap_lightning.sim.env import package_versions

    return {
        "protocol": protocol.to_dict(),
        "step_limits": {suite: protocol.step_limit(suite) for suite in suites},
        "versions": package_versions(),
        "renderer": renderer,
        "instruction": protocol.instruction,
        "frames": "upright: the env wrapper rotates LIBERO's raw frames by 180°, the policy never flips",
        "episode_placement": "episode i: init state i and the i-th reset of the seeded stream (sequential run)",
    }


def check_instruction_convention(policy, protocol: RolloutProtocol) -> None:
    """Refuse a policy whose training data followed another instruction convention than ``protocol``.

    A policy without ``metadata.instruction`` (a test double, a checkpoint from before it was recorded) passes
    with a warning when it has metadata at all.
    """
    import warnings

    metadata = getattr(policy, "metadata", None)
    if metadata is None:
        return
    trained = getattr(metadata, "instruction", None)
    if trained is None:
        warnings.warn(
            f"the checkpoint does not record the instruction convention it was trained with; evaluating with "
            f"--protocol.instruction {protocol.instruction}",
            stacklevel=2,
        )
    elif trained != protocol.instruction:
        raise ValueError(
            f"the checkpoint was trained on instructions following the {trained!r} convention but the evaluation "
            f"prompts with {protocol.instruction!r}; pass --protocol.instruction {trained} (or retrain)"
        )


class ResultsFile:
    """The JSON results file, rewritten atomically after every episode so an interrupted run can resume."""

    def __init__(self, path: str | Path, header: dict, overwrite: bool = False):
        self.path = Path(path)
        self.header = header
        self.episodes: dict[tuple[str, int, int], dict] = {}
        if self.path.exists() and not overwrite:
            self._load()

    def _load(self) -> None:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(
                f"cannot resume from {self.path}: {error}; pass --overwrite true to start over"
            ) from error
        stored_fp, current_fp = data.get("fingerprint", {}), self.header["fingerprint"]
        checks = {"policy": (data.get("policy"), self.header["policy"])}
        for name in ("protocol", "versions", "renderer", "instruction", "frames", "episode_placement"):
            checks[name] = (stored_fp.get(name), current_fp.get(name))
        # suites may be added on resume; the limits of the suites in both must agree
        shared = set(stored_fp.get("step_limits", {})) & set(current_fp["step_limits"])
        checks["step_limits"] = tuple(
            {s: fp.get("step_limits", {})[s] for s in shared} for fp in (stored_fp, current_fp)
        )
        for name, (stored, current) in checks.items():
            if stored != current:
                raise ValueError(
                    f"{self.path} was written with a different {name}: {stored!r} (file) vs {current!r} (now); "
                    "use another --output or pass --overwrite true"
                )
        for record in data.get("episodes", []):
            self.episodes[(record["suite"], record["task_id"], record["episode"])] = record

    def add(self, result: EpisodeResult) -> None:
        self.episodes[result.key] = result.record()
        self.write()

    def write(self, complete: bool = False) -> dict:
        episodes = [self.episodes[k] for k in sorted(self.episodes)]
        data = {
            "version": RESULTS_VERSION,
            **self.header,
            "updated": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "complete": complete,
            **summarize(episodes),
            "episodes": episodes,
        }
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        with os.fdopen(fd, "w") as handle:
            json.dump(data, handle, indent=1)
        os.replace(tmp, self.path)
        return data


def evaluate(
    checkpoint: str | None = None,
    policy: str = "model",
    output: str = "eval_results.json",
    suites: list[str] = DEFAULT_SUITES,
    task_ids: list[int] | None = None,
    episodes_per_task: int = 50,
    num_workers: int = 1,
    protocol: RolloutProtocol | None = None,
    record_video: bool = False,
    overwrite: bool = False,
    device: str | None = None,
    progress: bool = True,
    env_factory: EnvFactory | None = None,
    policy_factory: Callable | None = None,
    compare: list[str] | None = None,
    demos: list[str] | None = None,
) -> dict:
    """Evaluate a checkpoint (or the scripted expert, or a blind replay of demos) closed-loop on LIBERO / LIBERO-PRO.

    Episode ``i`` of every task starts from init state ``i`` and the fixture placement the standard sequential
    run gives it, whichever worker runs it and in whatever order. Results go to ``output`` after every episode;
    running again with the same ``output`` resumes (finished episodes are skipped).

    Args:
        checkpoint: trained checkpoint to load with ``Policy.from_checkpoint`` (needed for ``policy="model"``).
        policy: ``"model"`` (the checkpoint), ``"expert"`` (the scripted pick-and-place expert, privileged) or
            ``"replay"`` (a blind baseline: the mean action sequence of ``demos``, open-loop; see
            ``clap_lightning.sim.replay``).
        output: JSON results file (per-episode records, per-task success with 95 % Wilson intervals,
            per-suite summary, LIBERO-PRO table, protocol fingerprint); the per-task success chart goes beside
            it as ``<output stem>.png``.
        suites: suites to run, e.g. libero_spatial, libero_goal_swap (LIBERO-PRO: <suite>_lan/_object/_swap/_task).
        task_ids: task indices to run in every suite; None runs all.
        episodes_per_task: episodes per task (1..50; 50 is the comparable protocol).
        num_workers: parallel simulator processes (≈ 2 GB RAM each); 0 runs in this process.
        protocol: how episodes are run and judged (``RolloutProtocol``: seed, wait steps, step limits, chunk
            execution or temporal ensembling, camera size, hard reset, instruction convention), given as
            ``--protocol.camera_size 128`` etc. (``--protocol.help RolloutProtocol`` lists them); None is the
            standard protocol. Every field goes into the results file's fingerprint.
        record_video: render every step (slow) and write one captioned mp4 per episode (upright agentview and
            wrist camera; each query's think text or integers, the executed action and the latency) to
            ``<output stem>_videos/<suite>_task<id>_ep<episode>.mp4``; its path goes into the episode's record.
        overwrite: discard an existing ``output`` instead of resuming it.
        device: torch device for the model; None picks CUDA when available.
        progress: show a progress bar.
        env_factory: advanced / tests: ``(suite, task_id, protocol) -> env`` instead of the LIBERO env.
        policy_factory: advanced / tests: ``() -> ChunkPolicy`` (``policy="model"``) or a picklable
            ``() -> StepPolicy`` (``policy="expert"`` / ``"replay"``) instead of the checkpoint / scripted expert /
            demos' replay.
        compare: ``[A.json, B.json]``: evaluate nothing; pair the two results files' episodes by (suite, task,
            init state) and print per suite both success rates, the difference A − B with its 95 % interval
            and McNemar's exact p-value (``clap_lightning.sim.compare``); returns that comparison.
        demos: ``policy="replay"``: LIBERO-format HDF5 demo files or folders; each task replays the mean of
            the demos with its instruction.

    Returns:
        The results file content.
    """

    if compare is not None:
        from clap_lightning.sim.compare import compare_results, print_comparison

        if len(compare) != 2:
            raise ValueError(
                f"compare takes two results files [A.json, B.json], got {len(compare)}: {compare}"
            )
        comparison = compare_results(*compare)
        if progress:
            print_comparison(comparison)
        return comparison
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if policy == "model" and policy_factory is None:
        if checkpoint is None:
            raise ValueError("policy='model' needs --checkpoint (or use --policy expert)")
        if not Path(checkpoint).exists():
            raise FileNotFoundError(f"checkpoint {checkpoint!r} does not exist")
    if num_workers < 0:
        raise ValueError(f"num_workers must be >= 0, got {num_workers}")
    if demos is not None and policy != "replay":
        raise ValueError(f"--demos is read by --policy replay only; got --policy {policy}")
    if policy == "replay" and policy_factory is None:
        if not demos:
            raise ValueError("policy='replay' needs --demos (HDF5 demo files or folders)")
        from clap_lightning.data import LiberoHdf5Source
        from clap_lightning.sim.replay import ReplayFactory, mean_action_sequences

        policy_factory = ReplayFactory(mean_action_sequences(LiberoHdf5Source(list(demos))))
    protocol = protocol if protocol is not None else RolloutProtocol()
    if protocol.instruction is None:  # the checkpoint's convention (read from its spec, not its weights)
        trained = None
        if policy == "model" and policy_factory is None:
            from clap_lightning.spec import read_spec

            trained = read_spec(checkpoint).metadata.instruction
        protocol = protocol.for_policy(trained)
    keys = episode_keys(list(suites), task_ids, episodes_per_task)
    renderer = None
    if env_factory is None:
        from clap_lightning.sim.env import select_renderer

        renderer = select_renderer()  # workers inherit MUJOCO_GL
        env_factory = libero_env
    else:
        renderer = getattr(env_factory, "renderer", "custom")
    header = {
        "policy": {
            "kind": policy,
            "checkpoint": str(Path(checkpoint).resolve()) if checkpoint else None,
            **({"demos": [str(Path(d).resolve()) for d in demos]} if policy == "replay" and demos else {}),
        },
        "fingerprint": protocol_fingerprint(protocol, list(suites), renderer),
    }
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
        keys_here = shard(keys, shards.rank, shards.size)
    else:
        keys_here = keys
    todo = [key for key in keys_here if key not in results.episodes]
    if not shards.distributed:
        results.write(complete=not todo)
        if not todo:
            return _finish(results, keys, output, progress)
    if todo:
        job = _Job(
            protocol, policy, checkpoint, policy_factory, device, num_workers, env_factory, record_video, output,
            progress, shards,
        )  # fmt: skip
        _run(job, todo, keys_here, results, writer)
    if shards.distributed:
        shards.join()  # every shard is in its part file
        if shards.rank == 0:
            _read_parts(results, shards, output, header)
            _finish(results, keys, output, progress)
            for path in shards.part_paths(output):
                path.unlink()
        shards.join()  # the merged file is written
        shards.leave()
        return json.loads(Path(output).read_text())
    return _finish(results, keys, output, progress)


@dataclass(frozen=True)
class _Job:
    """What every process of one ``evaluate`` call runs with."""

    protocol: RolloutProtocol
    policy: str
    checkpoint: str | None
    policy_factory: Callable | None
    device: str | None
    num_workers: int
    env_factory: EnvFactory
    record_video: bool
    output: str
    progress: bool
    shards: Shards


def _run(job: _Job, todo: list, keys_here: list, results: ResultsFile, writer: ResultsFile) -> None:
    """Load the policy and run this process's episodes ``todo`` into ``writer``."""
    from clap_lightning.sim.workers import run_episodes

    chunk_policy = step_policy_factory = None
    if job.policy == "model":
        if job.policy_factory is not None:
            chunk_policy = job.policy_factory()
        else:
            from clap_lightning.policy import Policy

            device = job.device
            if device is None:
                import torch

                device = f"cuda:{job.shards.local_rank}" if torch.cuda.is_available() else None
            chunk_policy = Policy.from_checkpoint(job.checkpoint, device=device)
        check_instruction_convention(chunk_policy, job.protocol)
        horizon = getattr(chunk_policy, "horizon", None)
        if horizon is not None and horizon < job.protocol.steps_per_query:
            raise ValueError(
                f"the policy predicts {horizon} steps per query but the protocol executes "
                f"{job.protocol.steps_per_query}; lower --protocol.action_horizon / --protocol.replan_steps"
            )
    else:
        from clap_lightning.sim.rollout import scripted_expert

        step_policy_factory = job.policy_factory or scripted_expert

    done = [results.episodes[key] for key in keys_here if key in results.episodes]
    resumed = sum(bool(r["success"]) for r in done)
    title = (
        f"LIBERO eval (rank {job.shards.rank} of {job.shards.size})"
        if job.shards.distributed
        else "LIBERO eval"
    )
    shown = job.progress and job.shards.rank == 0
    with EpisodeProgress(len(keys_here), title, len(done), resumed, enabled=shown) as bar:

        def on_result(result: EpisodeResult) -> None:
            if result.video is not None:
                from clap_lightning.sim.video import write_episode_video

                name = f"{result.suite}_task{result.task_id}_ep{result.episode}.mp4"
                path = Path(job.output).with_name(Path(job.output).stem + "_videos") / name
                result.video_path = str(write_episode_video(result, str(path)))
                result.video = result.notes = None  # the frames are in the file now
            writer.add(result)
            bar.update(result.success)

        run_episodes(
            todo,
            job.protocol,
            policy=chunk_policy,
            step_policy_factory=step_policy_factory,
            num_workers=job.num_workers,
            env_factory=job.env_factory,
            record_video=job.record_video,
            on_result=on_result,
        )


def _read_parts(results: ResultsFile, shards: Shards, output: str, header: dict) -> None:
    """Add the episodes of every part file beside ``output`` (each checked against ``header``)."""
    for path in shards.part_paths(output):
        results.episodes.update(ResultsFile(path, header).episodes)


def _finish(results: ResultsFile, keys: list, output: str, progress: bool) -> dict:
    """Write the results file (complete when every selected episode is in it), its chart and the summary."""
    missing = [key for key in keys if key not in results.episodes]
    data = results.write(complete=not missing)
    if data["tasks"]:
        from clap_lightning.sim.chart import chart_path, success_chart

        success_chart(data, chart_path(output))
    if progress:
        from clap_lightning.sim.chart import chart_path

        _print_summary(data)
        print(f"results: {output}; chart: {chart_path(output)}")
    return data


def _print_summary(data: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="LIBERO / LIBERO-PRO success rate (%)")
    columns = ["original", "lan", "object", "swap", "task"]
    present = [c for c in columns if any(c in row for row in data["pro_table"].values())]
    table.add_column("suite")
    for column in present:
        table.add_column(column, justify="right")
    for suite, row in data["pro_table"].items():
        table.add_row(suite, *(f"{100 * row[c]:.1f}" if row.get(c) is not None else "-" for c in present))
    Console().print(table)
