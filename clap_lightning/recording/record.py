"""Record scripted-expert demonstrations in the LIBERO simulator as LIBERO-format HDF5 files (``record_demos``,
under the ``record`` command and ``SimulatorDemoSource``), on the simulator workers evaluation runs on."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from clap_lightning.policy.interface import StepPolicy
from clap_lightning.progress import EpisodeProgress
from clap_lightning.recording.config import DemoRecording
from clap_lightning.recording.demo_file import cached_config, task_attrs, write_demo_file
from clap_lightning.sim.env import LiberoEnv
from clap_lightning.sim.protocol import RolloutProtocol
from clap_lightning.sim.rollout import EpisodeResult


def record_demos(
    output: str, recording: DemoRecording | None = None, overwrite: bool = False, progress: bool = True
) -> list[str]:
    """Record ``recording``'s demos under ``output``, one file per suite and task:
    ``<output>/<suite>/<task_name>_demo.hdf5`` (``recording.suite``, then each of its ``layouts``). A file recorded
    with the same config (``DemoRecording.file_config``) is reused.

    Args:
        output: root folder of the dataset.
        recording: which demos and how (`DemoRecording`); None records its defaults.
        overwrite: record again even when a matching file exists.
        progress: show a progress bar over the episodes (expert passes and replays).

    Returns:
        The paths of the files, one per suite and task, suite by suite.

    Raises:
        ValueError: unknown suite, task id or init state (before any env is built).
        RuntimeError: an episode did not succeed (the expert, or a demo's binned replay), or crashed twice,
            naming its suite, task and init state: the files hold every demo asked for, or the recording fails.
    """
    recording = recording if recording is not None else DemoRecording()
    files = {}
    for (suite, task_id), task in recording.check().items():
        path = os.path.join(output, suite, f"{task.name}_demo.hdf5")
        files[(suite, task_id)] = _File(path, task.name, recording.file_config(suite, task_id, task.name))
    cached = {key: not overwrite and cached_config(f.path) == f.config for key, f in files.items()}
    if recording.replay_bins > 0 and not all(cached.values()):
        cached = dict.fromkeys(cached, False)  # the binning grid depends on all of them
    for (suite, task_id), is_cached in cached.items():
        if is_cached:
            print(f"[record] {suite} task {task_id}: reusing {files[(suite, task_id)].path}", flush=True)
    todo = [key for key, is_cached in cached.items() if not is_cached]
    positions = {key: list(range(len(recording.init_states))) for key in todo}
    total = sum(len(p) for p in positions.values())
    what = f"recording {' + '.join(recording.suites)}"
    with EpisodeProgress(total, what, enabled=progress and total > 0) as bar:
        demos = _record(recording, files, positions, bar, replays=None)
        if recording.replay_bins > 0 and demos:
            bar.extend(sum(len(d) for d in demos.values()))
            _record(recording, files, _positions_of(demos), bar, replays=_binned(recording, demos))
    return [f.path for f in files.values()]


@dataclass(frozen=True)
class _File:
    path: str
    task_name: str
    config: dict


def _positions_of(demos: dict[tuple[str, int], list[dict]]) -> dict[tuple[str, int], list[int]]:
    """``(suite, task id)`` → the positions (in the init-state list) of its demos."""
    return {key: [d["position"] for d in task_demos] for key, task_demos in demos.items()}


def _binned(
    recording: DemoRecording, demos: dict[tuple[str, int], list[dict]]
) -> dict[tuple[str, int, int], np.ndarray]:
    """``(suite, task_id, position)`` → the demo's actions on the ``replay_bins`` grid spanning every demo's
    actions (of every suite and task of the recording)."""
    from clap_lightning.actions import ActionStats, Discretizer

    every = [d["arrays"]["actions"] for task_demos in demos.values() for d in task_demos]
    grid = Discretizer(ActionStats.from_actions(np.concatenate(every)), recording.replay_bins)
    return {
        (*key, d["position"]): grid.decode(grid.encode(d["arrays"]["actions"])).astype(np.float64)
        for key, task_demos in demos.items()
        for d in task_demos
    }


def _record(recording, files, positions, bar, replays) -> dict[int, list[dict]]:
    """One pass over the episodes ``positions`` (task id → positions in the init-state list) on the simulator
    workers: the expert's (rendered and written at once, or unrendered and kept for the replays), or the
    ``replays``' (rendered and written). ``positions`` is keyed by ``(suite, task id)``. An episode is seeded whole (placement, init state, DART noise), so one
    that ran to its end without success would fail again the same way: it fails the recording at once. One that
    crashed (an exception, a worker that died or hung: ``result.error``) runs once more, after the pass, in a
    fresh env and (with workers) a new process; the pool itself retries nothing (``max_attempts=1``), so an
    episode runs at most twice. A task never has fewer demos than asked. Returns ``(suite, task id)`` → its demos,
    in the init-state list's order."""
    from clap_lightning.sim.workers import run_episodes

    render = replays is not None or recording.replay_bins == 0
    keys = [(*task, p) for task, task_positions in positions.items() for p in task_positions]
    outcomes: dict[tuple[str, int, int], EpisodeResult] = {}  # (suite, task id, position) → its latest try
    demos: dict[tuple[str, int], list[dict]] = {}

    def on_result(result: EpisodeResult) -> None:
        task = (result.suite, result.task_id)
        init_state = recording.init_states[result.episode]
        where = f"[record] {result.suite} task {result.task_id} episode {init_state}"
        if result.error is not None:
            print(f"{where}: error {result.error} (after {result.steps} steps)", flush=True)
        else:
            kind = "" if render else " (expert pass)"
            steps = result.queries  # one action per query: the recorded steps
            print(
                f"{where}{kind}: steps={steps} success={result.success} ({result.seconds:.0f} s)", flush=True
            )
        bar.update(result.success)
        outcomes[result.key] = result
        mine = [outcomes.get((*task, p)) for p in positions[task]]
        if task not in demos and all(r is not None and r.success for r in mine):
            demos[task] = _finish_task(recording, files[task], task, mine, render, replays)

    num_workers = 0 if recording.num_workers == 1 else recording.num_workers  # 1: this process
    runner = _EpisodeRecorder(recording, render, replays)
    for attempt in (1, 2):
        if attempt == 2:
            print(
                f"[record] {len(keys)} episode(s) crashed, each runs once more in a fresh env",
                flush=True,
            )
            bar.extend(len(keys))
        run_episodes(
            keys,
            recording.protocol(),
            runner=runner,
            num_workers=num_workers,
            env_factory=LiberoEnv,
            on_result=on_result,
            max_attempts=1,  # the retry is this loop's: one, after the pass, in a new pool
        )
        failed = [outcomes[key] for key in keys if not outcomes[key].success]
        keys = [r.key for r in failed if r.error is not None]
        if len(keys) < len(failed) or (attempt == 2 and keys):
            raise RuntimeError(_failures(recording, files, failed, replays, attempt))
        if not keys:
            return demos


def _failures(recording, files, failed: list[EpisodeResult], replays, attempt: int) -> str:
    """What failed (no success: the seeded episode would repeat it) or crashed twice, one line per episode: suite,
    task, init state and why."""
    if replays is None:
        what = f"the scripted expert (within {recording.max_steps} steps)"
        remedy = "raise --recording.max_steps or leave the init state out of --recording.init_states"
    else:
        what = f"the replay of its demo with the actions binned to {recording.replay_bins} bins"
        remedy = (
            "leave the init state out of --recording.init_states or record with --recording.replay_bins 0"
        )
    lines = [
        f"- {r.suite!r} task {r.task_id} ({files[(r.suite, r.task_id)].task_name}), init state "
        f"{recording.init_states[r.episode]}: "
        + (
            f"crashed {'twice' if attempt == 2 else 'once'}, {r.error}"
            if r.error
            else f"no success in {r.queries} steps"
        )
        for r in failed
    ]
    return (
        f"{len(failed)} episode(s) failed under {what}, so the recording would hold fewer demos than asked (an "
        f"episode is seeded: one without success repeats it, so it is not retried; a crash is, once); "
        f"{remedy}:\n" + "\n".join(lines)
    )


def _finish_task(
    recording, file: _File, task: tuple[str, int], outcomes, render: bool, replays
) -> list[dict]:
    """A task's demos (every episode succeeded) in the init-state list's order, written to its file when
    rendered."""
    demos = sorted((r.demo for r in outcomes), key=lambda demo: demo["position"])
    if render:
        write_demo_file(file.path, demos[0]["task"], demos, file.config)
        grid = "" if replays is None else f" (actions on the {recording.replay_bins}-bin grid)"
        print(f"[record] {task[0]} task {task[1]}: {len(demos)} demos{grid} -> {file.path}", flush=True)
    return demos


@dataclass(frozen=True)
class _EpisodeRecorder:
    """The `EpisodeRunner` of a recording: key ``(suite, task_id, position)`` is init state
    ``init_states[position]``, run by the scripted expert or, with ``replays``, by the replay of
    ``replays[key]``. Its DART noise comes from its own generator ``[seed, task_id, position]``,
    so a demo does not depend on which process records it or in which order. The result's ``episode`` is the
    position; a success carries its demo (arrays, reset index, the task's file attributes)."""

    recording: DemoRecording
    render: bool
    replays: dict[tuple[int, int], np.ndarray] | None = None

    def __call__(self, env, key, protocol, record_video=False, on_step=None) -> EpisodeResult:
        from clap_lightning.sim.replay import ReplayPolicy
        from clap_lightning.sim.rollout import scripted_expert

        _, task_id, position = key
        recording = self.recording
        if self.replays is None:
            policy, noise = scripted_expert(), recording.action_noise
        else:
            policy, noise = ReplayPolicy(self.replays[tuple(key)]), 0.0
        rng = np.random.default_rng([recording.seed, task_id, position])
        init_state = recording.init_states[position]
        result, arrays = record_episode(
            env, policy, init_state, protocol, noise, rng, recording.after_success, self.render, on_step
        )  # fmt: skip
        result.episode = position
        if result.success:
            result.demo = {
                "position": position,
                "init_state": init_state,
                "reset_index": env.num_resets,
                "arrays": arrays,
                "task": task_attrs(env),
            }
        return result


def record_episode(
    env: LiberoEnv,
    policy: StepPolicy,
    episode: int,
    protocol: RolloutProtocol,
    action_noise: float = 0.0,
    rng: np.random.Generator | None = None,
    after_success: int = 0,
    render: bool = True,
    on_step=None,
) -> tuple[EpisodeResult, dict | None]:
    """Run one protocol episode with ``policy`` (the scripted expert, a replay), keeping what a demo file stores
    of every step; return the result and, when it succeeded, its arrays.

    The episode is the shared loop's (``rollout.episode_loop``, as ``evaluate`` runs it): reset, set init state
    ``episode``, the protocol's unrecorded wait steps, then up to its step limit one action per query, stopping
    ``after_success`` steps after success (the expert goes on with its plan: release, retreat). Step ``t``
    stores the observation the action was chosen from; ``arrays["success_step"]`` is the step whose action
    reached success. Without ``render`` nothing is rendered and the arrays have no camera frames (the physics,
    and so the expert's actions, are the same). An exception (the policy, the env) ends the episode as a
    failure with its message in ``result.error``.
    """
    from clap_lightning.sim.rollout import drive, episode_loop

    recorder = _Recorder(env, policy, action_noise, rng, render)
    loop = episode_loop(
        env, episode, protocol, render, on_step=on_step, after_success=after_success, on_reset=recorder.reset
    )
    result = drive(loop, recorder.act)
    return result, recorder.arrays() if result.success else None


class _Recorder:
    """Answers an episode loop's queries with a step policy, one action each, and keeps what LIBERO's demo files
    store of every step: the observation the action was chosen from, the robot and simulator states, and the
    policy's action. With ``action_noise`` (DART) the env executes a perturbed translation and the file stores
    the expert's own action, so the demo visits states just off the nominal path, labelled with its correction."""

    def __init__(self, env, policy: StepPolicy, action_noise: float, rng, render: bool) -> None:
        self.env, self.policy, self.action_noise, self.rng = env, policy, action_noise, rng
        cameras = ("agentview_rgb", "eye_in_hand_rgb") if render else ()
        keys = ("actions", *cameras, "gripper_states", "joint_states", "ee_states", "states", "robot_states")
        self.steps: dict[str, list] = {key: [] for key in keys}
        self.render, self.success_step = render, None

    def reset(self, raw_obs: dict) -> None:
        """The expert reads its sub-tasks and the fixtures' geometry from the env just reset."""
        self.policy.reset(self.env, raw_obs)

    def act(self, query) -> np.ndarray:
        from clap_lightning.sim.env import quat_to_axis_angle

        obs = query.raw_obs
        if query.succeeded and self.success_step is None:
            self.success_step = len(self.steps["actions"]) - 1  # the previous action reached success
        action = self.policy.act(obs)
        executed = action
        if self.action_noise > 0:
            executed = action.copy()
            executed[:3] = np.clip(executed[:3] + self.rng.normal(0.0, self.action_noise, 3), -1.0, 1.0)
        steps = self.steps
        if self.render:
            steps["agentview_rgb"].append(obs["agentview_image"])
            steps["eye_in_hand_rgb"].append(obs["robot0_eye_in_hand_image"])
        steps["gripper_states"].append(obs["robot0_gripper_qpos"])
        steps["joint_states"].append(obs["robot0_joint_pos"])
        steps["ee_states"].append(
            np.hstack([obs["robot0_eef_pos"], quat_to_axis_angle(obs["robot0_eef_quat"])])
        )
        steps["robot_states"].append(
            np.hstack([obs["robot0_gripper_qpos"], obs["robot0_eef_pos"], obs["robot0_eef_quat"]])
        )
        steps["states"].append(self.env.env.get_sim_state())
        steps["actions"].append(action)
        return np.asarray(executed, dtype=np.float64)[None]

    def arrays(self) -> dict:
        """The steps of a successful episode as arrays, with its success step."""
        arrays = {key: np.stack(values) for key, values in self.steps.items()}
        arrays["actions"] = arrays["actions"].astype(np.float64)
        if self.success_step is None:  # the episode ended at its success (no after_success)
            self.success_step = len(self.steps["actions"]) - 1
        arrays["success_step"] = self.success_step
        return arrays
