"""Closed-loop evaluation of one policy on a selection of LIBERO / LIBERO-PRO episodes: the one driver
(`run_selection`) of ``evaluate``, the rollout callback and the benchmarks (the resumable results file ``evaluate``
writes with it is ``results.evaluation.run_evaluation``)."""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from clap_lightning.policy.interface import ChunkPolicy, check_chunk_policy
from clap_lightning.progress import EpisodeProgress
from clap_lightning.sim.protocol import EpisodeSelection, Key, RolloutProtocol, settle_protocol, shard
from clap_lightning.sim.rollout import EnvFactory, EpisodeResult, StepPolicyFactory, libero_env
from clap_lightning.sim.shards import Shards

if TYPE_CHECKING:
    from clap_lightning.sim.workers import EpisodeWorkers
    from clap_lightning.spec import PolicySpec


@dataclass(frozen=True)
class EvaluatedPolicy:
    """The policy `run_selection` runs, and how the results file names it.

    Args:
        record: the results file's ``policy`` entry (``kind``, ``checkpoint``, its ``digest``, ...); a file is
            resumed only by the same policy (a checkpoint: the same digest, wherever it lies).
        declared: what the policy declares before it is loaded, to settle the protocol with
            (``settle_protocol``): a checkpoint's ``PolicySpec``, the `ChunkPolicy` itself when it is loaded
            already (the rollout callback's); None when it declares nothing.
        load: ``(local_rank) -> ChunkPolicy``, called only in a process that has episodes to run (the model).
        step_policy_factory: picklable ``() -> StepPolicy``, run inside the simulator workers (the scripted
            expert, a blind replay).
    """

    record: dict
    declared: ChunkPolicy | PolicySpec | None = None
    load: Callable[[int], ChunkPolicy] | None = None
    step_policy_factory: StepPolicyFactory | None = None

    def __post_init__(self) -> None:
        if (self.load is None) == (self.step_policy_factory is None):
            raise ValueError(
                "EvaluatedPolicy needs a chunk policy loader or a step policy factory, not both or none"
            )


def checkpoint_policy(checkpoint: str, device: str | None = None) -> EvaluatedPolicy:
    """A trained checkpoint, loaded with ``Policy.from_checkpoint`` on ``device`` (None: the process's own CUDA
    device when there is one); its spec (read without the weights) settles the protocol."""
    from clap_lightning.spec import read_spec

    load = functools.partial(_load_checkpoint, checkpoint, device)
    return EvaluatedPolicy(model_record(checkpoint), declared=read_spec(checkpoint), load=load)


def model_record(checkpoint: str) -> dict:
    """The results file's ``policy`` entry of a checkpoint: its path (informative) and its digest
    (``spec.checkpoint_digest``), which a resumed file and ``export --results`` check."""
    from clap_lightning.spec import checkpoint_digest

    if not Path(checkpoint).exists():
        raise FileNotFoundError(f"checkpoint {checkpoint!r} does not exist")
    return {
        "kind": "model",
        "checkpoint": str(Path(checkpoint).resolve()),
        "digest": checkpoint_digest(checkpoint),
    }


def _load_checkpoint(checkpoint: str, device: str | None, local_rank: int) -> ChunkPolicy:
    from clap_lightning.policy import Policy

    return Policy.from_checkpoint(checkpoint, device=Policy.default_device(device, local_rank))


@dataclass
class SelectionRun:
    """What `run_selection` ran.

    Args:
        protocol: the protocol the episodes ran under (settled with the policy).
        results: this process's episodes, in completion order.
        records: every rank's records of the episodes run now (``EpisodeResult.record()``), rank by rank.
    """

    protocol: RolloutProtocol
    results: list[EpisodeResult]
    records: list[dict]


def run_selection(
    policy: EvaluatedPolicy,
    selection: EpisodeSelection,
    protocol: RolloutProtocol,
    workers: EpisodeWorkers,
    shards: Shards | None = None,
    env_factory: EnvFactory = libero_env,
    record_video: bool = False,
    max_videos: int | None = None,
    done: Mapping[Key, dict] | None = None,
    title: str = "LIBERO eval",
    progress: bool = True,
    on_result: Callable[[EpisodeResult], None] | None = None,
) -> SelectionRun:
    """Run a selection's episodes: the one driver of ``evaluate`` (``results.evaluation.run_evaluation``), the
    rollout callback and the benchmarks. This process takes its shard (rank ``r`` of ``W``: episodes ``r, r + W,
    ...``), less those ``done``; the policy is loaded (only where there are episodes to run) and the protocol settled with it
    (``settle_protocol``); ``workers`` run them behind one progress bar (rank 0's); then every rank's records are
    gathered (``Shards.gather``).

    Args:
        policy: what runs (`EvaluatedPolicy`).
        selection: the episodes.
        protocol: the configured protocol.
        workers: where the episodes run (`EpisodeWorkers`).
        shards: this process's rank among those that share the selection; None: alone.
        env_factory: ``(suite, task_id, protocol) -> env``.
        record_video: render every step and return each episode's frames with its result.
        max_videos: with ``record_video``, only rank 0's first episodes of this many distinct tasks (a logger's
            sample); None: every episode on every rank.
        done: records of episodes already run (a resumed results file): skipped, counted in the bar.
        title: the progress bar's.
        progress: show the progress bar (on rank 0).
        on_result: called with each result as it comes (before the bar advances).
    """
    shards = shards if shards is not None else Shards()
    done = done if done is not None else {}
    protocol = settle_protocol(protocol, policy.declared)
    here = shard(selection.keys(), shards.rank, shards.size)
    todo = [key for key in here if key not in done]
    results: list[EpisodeResult] = []
    if todo:
        chunk_policy = None
        if policy.load is not None:
            chunk_policy = check_chunk_policy(policy.load(shards.local_rank), "the evaluated policy's loader")
            # the loaded policy must agree with the protocol it was settled to
            settle_protocol(protocol, chunk_policy)
        video_keys = None  # every episode
        if record_video and max_videos is not None:
            video_keys = _video_keys(todo, max_videos) if shards.rank == 0 else set()
        resumed = sum(bool(done[key]["success"]) for key in here if key in done)
        shown = progress and shards.rank == 0
        with EpisodeProgress(len(here), title, len(here) - len(todo), resumed, enabled=shown) as bar:

            def on_each(result: EpisodeResult) -> None:
                if on_result is not None:
                    on_result(result)
                bar.update(result.success)

            results = workers.run(
                todo,
                protocol,
                policy=chunk_policy,
                step_policy_factory=policy.step_policy_factory,
                env_factory=env_factory,
                record_video=record_video and video_keys != set(),
                video_keys=video_keys,
                on_result=on_each,
            )
    return SelectionRun(protocol, results, shards.gather([result.record() for result in results]))


def _video_keys(keys: list[Key], tasks: int) -> set[Key]:
    """The first episode of each of the first ``tasks`` distinct tasks in ``keys``."""
    chosen: dict[tuple[str, int], Key] = {}
    for key in keys:
        if len(chosen) < tasks and key[:2] not in chosen:
            chosen[key[:2]] = key
    return set(chosen.values())
