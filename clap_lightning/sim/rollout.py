"""The one closed-loop episode loop shared by `evaluate`, the training callback, the workers and the tests.

The loop is a generator: it yields a `Query` whenever the policy must act and receives the action chunk,
so the same code runs a policy in-process, inside a worker process (the scripted expert), or with the
queries of many workers batched into one ``policy.act_with_details`` call in the parent.
"""

from __future__ import annotations

import logging
import time
import traceback
from collections.abc import Callable, Generator
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from clap_lightning.observation import Observation
from clap_lightning.policy.interface import ChunkPolicy, StepPolicy, check_chunk_policy
from clap_lightning.sim.expert import GRIPPER_CLOSE, GRIPPER_OPEN, ScriptedExpert
from clap_lightning.sim.protocol import RolloutProtocol

log = logging.getLogger(__name__)

CAMERA_KEYS = ("agentview_image", "robot0_eye_in_hand_image")
GRIPPER = 6
"""Index of the gripper command (−1 opens, +1 closes) in a 7-D LIBERO action."""


def snap_gripper(actions: np.ndarray) -> np.ndarray:
    """``actions`` (…×7) with the gripper command snapped to close (+1) where positive, else open (−1): the
    ensembled actions (``RolloutProtocol.snap_gripper``) and the demos' mean replay (``replay``)."""
    snapped = np.array(actions, dtype=np.float64)
    snapped[..., GRIPPER] = np.where(snapped[..., GRIPPER] > 0, GRIPPER_CLOSE, GRIPPER_OPEN)
    return snapped


class EnvLike(Protocol):
    """The part of `clap_lightning.sim.env.LiberoEnv` the loop uses (the fake env implements it too)."""

    suite: str
    task_id: int
    instruction: str
    num_init_states: int

    def reset(self, episode: int, render: bool = True) -> dict: ...

    def step(self, action, render: bool = True) -> tuple[dict, float, bool, dict]: ...

    def render_observation(self) -> dict: ...

    def to_observation(self, raw_obs: dict) -> Observation: ...

    def close(self) -> None: ...


@dataclass
class Query:
    """One policy query of a running episode."""

    observation: Observation | None
    """Upright camera frames, instruction and state; ``None`` when the policy needs no images."""
    raw_obs: dict
    """The env's raw observation (object poses etc., for privileged policies)."""
    step: int
    """Env steps taken so far in the episode (wait steps included)."""
    succeeded: bool = False
    """The task succeeded at an earlier step (the loop goes on only with ``after_success``)."""


@dataclass
class EpisodeResult:
    """What one episode produced; `record` is what goes into the results file."""

    suite: str
    task_id: int
    episode: int
    success: bool
    steps: int
    """Env steps executed, wait steps included."""
    queries: int = 0
    instruction: str = ""
    error: str | None = None
    seconds: float = 0.0
    attempts: int = 1
    video: np.ndarray | None = field(default=None, repr=False)
    """T×H×2W×3 uint8 frames, upright agentview beside the wrist camera, when a video was requested."""
    notes: list[dict] | None = field(default=None, repr=False)
    """With a video: per query its step, the executed chunk and what the policy said (text, status, latency)."""
    video_path: str | None = None
    """Where ``evaluate`` wrote the video (it is in the results file; the frames are not)."""
    demo: dict | None = field(default=None, repr=False)
    """What ``record`` keeps of a successful episode (its per-step arrays); not in the results file."""

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.suite, self.task_id, self.episode)

    def record(self) -> dict:
        out = asdict(self)
        for key in ("video", "notes", "demo"):
            out.pop(key)
        out["seconds"] = round(self.seconds, 3)
        return out


EpisodeLoop = Generator[Query, np.ndarray | tuple[np.ndarray, dict], EpisodeResult]
"""Yields queries; is sent a chunk, or ``(chunk, note)`` where the note says what the policy wrote."""


def act_on_batch(policy: ChunkPolicy, observations: list, streams: list) -> tuple[np.ndarray, list[dict]]:
    """``policy.act_with_details`` on a batch, and per row a note: its text and parse status when the policy
    writes text, and the batch's latency. ``streams`` (one id per episode) let a policy that drafts from a
    stream's previous chunk draft from each episode's own (the actions are the same either way)."""
    import torch

    start = time.perf_counter()
    with torch.no_grad():
        chunks, parsed, texts = policy.act_with_details(observations, streams=streams)
    latency = time.perf_counter() - start
    notes = [{} for _ in observations]
    if texts is not None:
        notes = [{"text": t, "status": p.status} for t, p in zip(texts, parsed, strict=True)]
    chunks = np.asarray(chunks)
    if chunks.ndim != 3 or chunks.shape[0] != len(observations) or chunks.shape[2] != 7:
        raise ValueError(
            f"policy.act_with_details returned chunks of shape {chunks.shape} for {len(observations)} "
            "observations; expected (B, horizon, 7)"
        )
    for note in notes:
        note.update(latency_s=latency, batch_size=len(observations))
    return chunks, notes


class TemporalEnsemble:
    """The chunks that cover the current step and their weighted mean (newest weight 1, older ``older_weight``).

    ``add(chunk)`` at every step, then ``action()``; a chunk predicted at step s covers s .. s + len - 1.
    """

    def __init__(self, older_weight: float) -> None:
        self.older_weight, self.chunks = older_weight, []

    def add(self, chunk: np.ndarray) -> None:
        self.chunks = [(chunk, age + 1) for chunk, age in self.chunks if age + 1 < len(chunk)]
        self.chunks.append((chunk, 0))

    def action(self) -> np.ndarray:
        weights = [self.older_weight] * (len(self.chunks) - 1) + [1.0]
        rows = [chunk[age] for chunk, age in self.chunks]
        return np.average(np.stack(rows), axis=0, weights=weights)


def _has_frames(raw_obs: dict) -> bool:
    return all(raw_obs.get(k) is not None for k in CAMERA_KEYS)


def _as_chunk(chunk: Any) -> np.ndarray:
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.ndim == 1:
        chunk = chunk[None]
    if chunk.ndim != 2 or chunk.shape[0] < 1 or chunk.shape[1] != 7:
        raise ValueError(f"policy returned an action chunk of shape {chunk.shape}; expected (horizon, 7)")
    if not np.isfinite(chunk).all():
        raise ValueError(f"policy returned non-finite actions: {chunk.tolist()}")
    return chunk


def episode_loop(
    env: EnvLike,
    episode: int,
    protocol: RolloutProtocol,
    needs_images: bool = True,
    record_video: bool = False,
    on_step: Callable[[int], None] | None = None,
    after_success: int = 0,
    on_reset: Callable[[dict], None] | None = None,
) -> EpisodeLoop:
    """Run episode ``episode`` of ``env``'s task under ``protocol``; yields queries, returns the result.

    ``env.reset(episode)`` starts from init state ``episode``; ``num_wait_steps`` wait actions follow, then
    the policy is queried every ``protocol.steps_per_query`` steps (or earlier if its chunk is shorter; with
    ``protocol.ensemble`` every step, acting on the ensemble of the chunks that cover it, its gripper command
    snapped to ±1 with ``protocol.snap_gripper``) until the env reports success (``done``) or
    ``step_limit + num_wait_steps`` env steps ran; with ``after_success`` the episode goes on that many steps after the success (queries then say ``succeeded``: ``record`` keeps the
    expert's release and retreat). Camera frames are rendered only for the steps whose observation the policy
    will see, unless a video is recorded. ``on_reset`` is called with the reset observation, before the wait
    steps; ``on_step`` with the env steps taken after each step. Any exception ends the episode as a failure
    with its message in ``error``.
    """
    start = time.perf_counter()
    wait = protocol.num_wait_steps
    total = protocol.step_limit(env.suite) + wait
    wait_action = np.asarray(protocol.wait_action, dtype=np.float64)
    result = EpisodeResult(env.suite, env.task_id, episode, success=False, steps=0)
    frames: list[np.ndarray] = []
    t = 0
    try:
        raw = env.reset(episode, render=record_video or (needs_images and wait == 0))
        result.instruction = env.instruction
        if on_reset is not None:
            on_reset(raw)
        if record_video:
            frames.append(_video_frame(env, raw))
            result.notes = []
        queue: list[np.ndarray] = []
        ensemble = TemporalEnsemble(protocol.ensemble) if protocol.ensemble is not None else None
        extra = None  # once the task has succeeded: the steps still to run (after_success)
        while t < total if extra is None else extra > 0:
            if t < wait:
                action = wait_action
            else:
                if not queue:
                    # a safety net: the previous step normally rendered the frames this query needs
                    if needs_images and not _has_frames(raw):
                        raw = {**raw, **env.render_observation()}
                    observation = env.to_observation(raw) if needs_images else None
                    answer = yield Query(observation, raw, t, succeeded=extra is not None)
                    queue, note = _queued_actions(answer, ensemble, protocol)
                    result.queries += 1
                    if record_video:
                        result.notes.append({"step": t, "chunk": np.asarray(queue).tolist(), **(note or {})})
                action = queue.pop(0)
            going_on = t + 1 < total if extra is None else extra > 1
            next_is_query = t + 1 >= wait and not queue and going_on
            raw, _, done, _ = env.step(action, render=record_video or (needs_images and next_is_query))
            t += 1
            if record_video:
                frames.append(_video_frame(env, raw))
            if on_step is not None:
                on_step(t)
            if extra is not None:
                extra -= 1
            elif done:
                result.success = True
                if after_success == 0:
                    break
                extra = after_success
    except GeneratorExit:
        raise
    except Exception as error:  # an episode's exception is a failure, never the end of the evaluation
        result.error = f"{type(error).__name__}: {error}"
        log.warning(
            "episode failed: suite=%s task=%d episode=%d step=%d\n%s",
            env.suite,
            env.task_id,
            episode,
            t,
            traceback.format_exc(),
        )
    result.steps = t
    result.seconds = time.perf_counter() - start
    if record_video and frames:
        result.video = np.stack(frames)
    return result


def _queued_actions(
    answer: Any, ensemble: TemporalEnsemble | None, protocol: RolloutProtocol
) -> tuple[list[np.ndarray], dict | None]:
    """The actions one answer of the policy queues, and the note it came with (an answer may be a
    ``(chunk, note)`` pair): its chunk checked, with ``protocol.ensemble`` the ensemble's action (its gripper
    snapped with ``protocol.snap_gripper``), at most ``protocol.steps_per_query`` of them."""
    note = None
    if isinstance(answer, tuple):
        answer, note = answer
    chunk = _as_chunk(answer)
    if ensemble is not None:
        ensemble.add(chunk)
        chunk = ensemble.action()[None]
        if protocol.snap_gripper:
            chunk = snap_gripper(chunk)
    return list(chunk[: protocol.steps_per_query]), note


def _video_frame(env: EnvLike, raw: dict) -> np.ndarray:
    observation = env.to_observation(raw)
    return np.concatenate([observation.agentview, observation.wrist], axis=1)


def drive(loop: EpisodeLoop, act: Callable[[Query], np.ndarray]) -> EpisodeResult:
    """Run an episode loop to the end with ``act`` answering every query (exceptions go into the loop)."""
    try:
        query = next(loop)
        while True:
            try:
                chunk = act(query)
            except Exception as error:
                query = loop.throw(error)
            else:
                query = loop.send(chunk)
    except StopIteration as stop:
        return stop.value


def chunk_policy_actor(policy: ChunkPolicy) -> Callable[[Query], tuple[np.ndarray, dict]]:
    """Answer single queries with a chunk policy (batch of one), with the note of what it wrote."""

    def act(query: Query) -> tuple[np.ndarray, dict]:
        chunks, notes = act_on_batch(policy, [query.observation], [0])
        return chunks[0], notes[0]

    return act


def run_episode(
    env: EnvLike,
    episode: int,
    protocol: RolloutProtocol,
    policy: ChunkPolicy | None = None,
    step_policy: StepPolicy | None = None,
    record_video: bool = False,
) -> EpisodeResult:
    """Run one episode in this process with either a chunk policy or a privileged step policy."""
    if (policy is None) == (step_policy is None):
        raise ValueError("run_episode needs exactly one of policy (a ChunkPolicy) or step_policy")
    if policy is not None:
        actor = chunk_policy_actor(check_chunk_policy(policy, "run_episode"))
        return drive(episode_loop(env, episode, protocol, True, record_video), actor)
    loop = episode_loop(env, episode, protocol, needs_images=False, record_video=record_video)
    return drive(loop, step_actor(env, step_policy))


def step_actor(env: EnvLike, step_policy: StepPolicy) -> Callable[[Query], np.ndarray]:
    """Answer queries with a privileged step policy, resetting it at the first query of each episode."""
    state = {"reset": True}

    def act(query: Query) -> np.ndarray:
        if state["reset"]:
            step_policy.reset(env, query.raw_obs)
            state["reset"] = False
        return np.asarray(step_policy.act(query.raw_obs))[None]

    return act


# Returns an EnvLike; typed Any because jsonargparse refuses a function's import path (``env_factory:
# my_package.make_env`` in a config) whose declared return is a Protocol.
EnvFactory = Callable[[str, int, RolloutProtocol], Any]
StepPolicyFactory = Callable[[], StepPolicy]


class EpisodeRunner(Protocol):
    """Runs one whole episode beside its env, asking nothing of the parent (in a worker, or in this process):
    ``key`` is ``(suite, task_id, index)``, the env is ``key[:2]``'s. A step policy's runner reads the index as
    the episode (`StepPolicyRunner`); ``record``'s as a position in its init-state list."""

    def __call__(
        self,
        env: EnvLike,
        key: tuple[str, int, int],
        protocol: RolloutProtocol,
        record_video: bool = False,
        on_step: Callable[[int], None] | None = None,
    ) -> EpisodeResult: ...


@dataclass(frozen=True)
class StepPolicyRunner:
    """Episode ``key[2]`` with a fresh step policy from ``factory`` (picklable when the factory is)."""

    factory: StepPolicyFactory

    def __call__(self, env, key, protocol, record_video=False, on_step=None) -> EpisodeResult:
        loop = episode_loop(env, key[2], protocol, False, record_video, on_step)
        return drive(loop, step_actor(env, self.factory()))


def libero_env(suite: str, task_id: int, protocol: RolloutProtocol) -> EnvLike:
    """Build the real LIBERO env for ``(suite, task_id)`` under ``protocol`` (imports the simulator)."""
    from clap_lightning.sim.env import LiberoEnv

    return LiberoEnv(suite, task_id, protocol)


def scripted_expert() -> StepPolicy:
    """Picklable factory of the scripted pick-and-place expert as a step policy (runs inside the workers)."""
    return ScriptedExpert()
