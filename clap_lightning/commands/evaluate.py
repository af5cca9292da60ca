"""``python -m clap_lightning evaluate``: a checkpoint, the scripted expert or a blind replay of demos, closed-loop
on LIBERO / LIBERO-PRO, into a resumable JSON results file (``clap_lightning.results.evaluation``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from clap_lightning.sim.protocol import EpisodeSelection, RolloutProtocol
from clap_lightning.sim.rollout import EnvFactory

POLICIES = ("model", "expert", "replay")
ANNOUNCED_RUN = (
    200  # a selection of more episodes than this says its size before it starts (hours of simulation)
)


def evaluate(
    checkpoint: str | None = None,
    policy: str = "model",
    output: str = "eval_results.json",
    selection: EpisodeSelection | None = None,
    num_workers: int = 1,
    protocol: RolloutProtocol | None = None,
    record_video: bool = False,
    overwrite: bool = False,
    device: str | None = None,
    progress: bool = True,
    demos: list[str] | None = None,
    compare: list[str] | None = None,
    env_factory: EnvFactory | None = None,
    policy_factory: Callable | None = None,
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
        selection: the episodes (``EpisodeSelection``: suites, task ids, episodes per task or init states),
            given as ``--selection.suites '[libero_goal]' --selection.episodes_per_task 10`` etc. (the flat
            ``--suites``, ``--task_ids``, ``--episodes_per_task``, ``--init_states`` are the same options); None:
            ``EpisodeSelection()``, every task and init state (0 .. 49) of the four standard suites.
        num_workers: parallel simulator processes (≈ 2 GB RAM each); 0 runs in this process.
        protocol: how episodes are run and judged (``RolloutProtocol``: seed, wait steps, step limits, chunk
            execution or temporal ensembling, camera size, hard reset, instruction convention), given as
            ``--protocol.camera_size 128`` etc. (``--protocol.help RolloutProtocol`` lists them); None is the
            standard protocol. Every field goes into the results file's fingerprint.
        record_video: render every step (slow) and write one captioned mp4 per episode (upright agentview and
            wrist camera; each query's think text or integers, the executed action and the latency) to
            ``<output stem>_videos/<suite>_task<id>_ep<episode>.mp4``; its path goes into the episode's record.
        overwrite: discard an existing ``output`` instead of resuming it.
        device: ``cpu``, ``cuda`` ...; None: CUDA when available (each rank its own), else the CPU.
        progress: show a progress bar.
        demos: ``policy="replay"``: LIBERO-format HDF5 demo files or folders; each task replays the mean of
            the demos with its instruction.
        compare: ``[A.json, B.json]``: evaluate nothing and compare two results files instead (the ``compare``
            command's alias: ``compare --a A.json --b B.json``).
        env_factory: advanced / tests: ``(suite, task_id, protocol) -> env`` instead of the LIBERO env.
        policy_factory: advanced / tests: ``() -> ChunkPolicy`` (``policy="model"``) or a picklable
            ``() -> StepPolicy`` (``policy="expert"`` / ``"replay"``) instead of the checkpoint / scripted expert /
            demos' replay.

    Returns:
        The results file content (with ``compare``: the comparison).
    """
    from clap_lightning.results.evaluation import run_evaluation
    from clap_lightning.sim.evaluate import EvaluatedPolicy, checkpoint_policy, model_record

    if compare is not None:
        from clap_lightning.commands.compare import compare as compare_files

        if len(compare) != 2:
            raise ValueError(
                f"compare takes two results files [A.json, B.json], got {len(compare)}: {compare}"
            )
        return compare_files(*compare, quiet=not progress)
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if demos is not None and policy != "replay":
        raise ValueError(f"--demos is read by --policy replay only; got --policy {policy}")
    # the selection was checked against the suite table when it was made, before a checkpoint or a demo is read
    selection = selection if selection is not None else EpisodeSelection()
    keys = selection.keys()
    record = {"kind": policy, "checkpoint": str(Path(checkpoint).resolve()) if checkpoint else None}
    if policy == "model" and policy_factory is None:
        if checkpoint is None:
            raise ValueError("policy='model' needs --checkpoint (or use --policy expert)")
        evaluated = checkpoint_policy(checkpoint, device)
    elif policy == "model":
        record = model_record(checkpoint) if checkpoint else record
        evaluated = EvaluatedPolicy(record, load=lambda local_rank: policy_factory())
    else:
        if policy == "replay" and demos:
            record["demos"] = [str(Path(d).resolve()) for d in demos]
        evaluated = EvaluatedPolicy(
            record, step_policy_factory=policy_factory or _step_policies(policy, demos)
        )
    if len(keys) > ANNOUNCED_RUN:
        print(
            f"evaluate: {len(keys)} episodes ({len(selection.suites)} suites, "
            f"{len(selection.selected_init_states())} init states per task) into "
            f"{output}; --suites, --task_ids and --episodes_per_task narrow it, a rerun resumes it"
        )
    return run_evaluation(
        evaluated, selection, output, protocol, num_workers, record_video, overwrite, progress, env_factory
    )


def _step_policies(policy: str, demos: list[str] | None):
    """The picklable step-policy factory of ``--policy expert`` / ``replay``."""
    if policy == "expert":
        from clap_lightning.sim.rollout import scripted_expert

        return scripted_expert
    if not demos:
        raise ValueError("policy='replay' needs --demos (HDF5 demo files or folders)")
    from clap_lightning.data import LiberoHdf5Source
    from clap_lightning.sim.replay import ReplayFactory, mean_action_sequences

    return ReplayFactory(mean_action_sequences(LiberoHdf5Source(list(demos))))
