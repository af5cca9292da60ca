"""A tiny stand-in for `LiberoEnv` (same interface, no simulator) so rollout bookkeeping tests run in seconds.

The "robot" is a point on a line starting at 0; ``action[0]`` moves it by 0.05 per step and the task
succeeds once it passes ``goal`` (depending on the episode). Faults (exception, hang, hard kill) can be
injected at a chosen ``(suite, task_id, episode, step)`` to exercise worker crash handling.
"""

from __future__ import annotations

import functools
import os
import signal
import time
from pathlib import Path

import numpy as np

from clap_lightning.observation import Observation
from clap_lightning.policy.interface import ChunkPolicy, StepPolicy
from clap_lightning.sim.protocol import RolloutProtocol, settle_protocol
from clap_lightning.sim.rollout import EnvLike
from clap_lightning.sim.suites import Suite


class FakeLiberoEnv:
    """Fake env with `LiberoEnv`'s interface; counts renders and steps for the tests.

    Args:
        suite: suite name (validated like the real one).
        task_id: task index.
        camera_size: frame side.
        faults: ``{(suite, task_id, episode): (step, kind)}`` with kind ``"raise"``, ``"hang"`` or ``"kill"``
            (SIGKILL of the own process, like a segfault).
        fault_once_dir: if set, each fault fires only once (a marker file there remembers it), so a retry
            of the same episode succeeds.
        step_delay: seconds slept per physics step (to emulate cost).
        render_delay: seconds slept per rendered frame.
        start_barrier: ``(folder, count)``: the constructor waits (up to 60 s) until ``count`` envs have
            been built with that folder, so parallel workers start their episodes together.
    """

    def __init__(
        self,
        suite: str,
        task_id: int,
        camera_size: int = 16,
        seed: int = 7,
        faults: dict | None = None,
        fault_once_dir: str | None = None,
        step_delay: float = 0.0,
        render_delay: float = 0.0,
        start_barrier: tuple[str, int] | None = None,
    ):
        known = Suite.of(suite)
        if start_barrier is not None:
            _wait_at_barrier(*start_barrier)
        self.suite, self.task_id, self.camera_size, self.seed = suite, task_id, camera_size, seed
        self.instruction = f"fake instruction for {suite} task {task_id}"
        self.num_init_states = known.init_states
        self.faults = faults or {}
        self.fault_once_dir = fault_once_dir
        self.step_delay, self.render_delay = step_delay, render_delay
        self.renders = 0
        self.steps = 0
        self.episode = -1
        self.position = 0.0
        self.closed = False

    def goal(self, episode: int) -> float:
        return 0.5 + 0.05 * (episode % 5)

    def reset(self, episode: int, render: bool = True) -> dict:
        if not 0 <= episode < self.num_init_states:
            raise IndexError(f"episode {episode} has no init state (0..{self.num_init_states - 1})")
        self.episode, self.position, self.steps = episode, 0.0, 0
        return self._obs(render)

    def step(self, action, render: bool = True) -> tuple[dict, float, bool, dict]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (7,):
            raise ValueError(f"action must have shape (7,), got {action.shape}")
        self._maybe_fault()
        self.steps += 1
        self.position += 0.05 * float(action[0])
        if self.step_delay:
            time.sleep(self.step_delay)
        done = self.position >= self.goal(self.episode) - 1e-9
        return self._obs(render), float(done), bool(done), {}

    def render_observation(self) -> dict:
        obs = self._obs(render=True)
        return {k: obs[k] for k in ("agentview_image", "robot0_eye_in_hand_image")}

    def to_observation(self, raw_obs: dict) -> Observation:
        return Observation(
            agentview=raw_obs["agentview_image"],
            wrist=raw_obs["robot0_eye_in_hand_image"],
            instruction=self.instruction,
            state=np.array([raw_obs["position"]] + [0.0] * 7),
        )

    def close(self) -> None:
        self.closed = True

    def _obs(self, render: bool) -> dict:
        obs = {"position": self.position, "goal": self.goal(self.episode), "step": self.steps}
        if render:
            self.renders += 1
            if self.render_delay:
                time.sleep(self.render_delay)
            value = int(self.position * 100) % 256
            frame = np.full((self.camera_size, self.camera_size, 3), value, dtype=np.uint8)
            obs["agentview_image"], obs["robot0_eye_in_hand_image"] = frame, frame.copy()
        return obs

    def _maybe_fault(self) -> None:
        fault = self.faults.get((self.suite, self.task_id, self.episode))
        if fault is None or self.steps != fault[0]:
            return
        if self.fault_once_dir is not None:
            marker = Path(self.fault_once_dir) / f"{self.suite}-{self.task_id}-{self.episode}"
            if marker.exists():
                return
            marker.touch()
        kind = fault[1]
        if kind == "raise":
            raise RuntimeError(f"injected fault at step {self.steps}")
        if kind == "hang":
            time.sleep(3600)
        if kind == "kill":
            os.kill(os.getpid(), signal.SIGKILL)


def _wait_at_barrier(folder: str, count: int, timeout_s: float = 60.0) -> None:
    (Path(folder) / f"{os.getpid()}-{time.monotonic_ns()}").touch()
    deadline = time.monotonic() + timeout_s
    while len(list(Path(folder).iterdir())) < count:
        if time.monotonic() > deadline:
            raise TimeoutError(f"start barrier in {folder}: {count} envs were not built within {timeout_s} s")
        time.sleep(0.01)


def make_fake_env(suite: str, task_id: int, protocol: RolloutProtocol, **kwargs) -> FakeLiberoEnv:
    """Env factory with the signature the rollout code expects; bind ``kwargs`` with `fake_env_factory`. An
    unsettled protocol renders as `LiberoEnv` renders it (``settle_protocol`` for a policy declaring nothing)."""
    protocol = settle_protocol(protocol)
    return FakeLiberoEnv(suite, task_id, camera_size=protocol.camera_size, seed=protocol.seed, **kwargs)


def fake_libero_env(suite: str, task_id: int, protocol: RolloutProtocol) -> EnvLike:
    """`make_fake_env` typed as the callback's ``env_factory``, so a config can name it:
    ``env_factory: tests.sim.fake_env.fake_libero_env``."""
    return make_fake_env(suite, task_id, protocol)


def fake_env_factory(**kwargs) -> functools.partial:
    """A picklable env factory (spawned workers receive it) building `FakeLiberoEnv` with ``kwargs``."""
    return functools.partial(make_fake_env, **kwargs)


class FakeChunkPolicy(ChunkPolicy):
    """A chunk policy for tests: always the same action, ``horizon`` steps; counts calls and batch sizes."""

    def __init__(self, action: list[float] | None = None, horizon: int = 8, fail: bool = False):
        self.action = np.asarray(action if action is not None else [1, 0, 0, 0, 0, 0, -1], dtype=np.float64)
        self.horizon = horizon
        self.fail = fail
        self.batch_sizes: list[int] = []

    def act(self, observations: list[Observation]) -> np.ndarray:
        self.batch_sizes.append(len(observations))
        if self.fail:
            raise RuntimeError("fake policy failure")
        for obs in observations:
            if obs is None or obs.agentview is None:
                raise ValueError("fake policy got no camera frames")
        return np.tile(self.action, (len(observations), self.horizon, 1))


class FakeExpert(StepPolicy):
    """A privileged step policy for tests: pushes towards the goal read from the raw observation."""

    def reset(self, env, raw_obs: dict) -> None:
        self.goal = raw_obs["goal"]

    def act(self, raw_obs: dict) -> np.ndarray:
        direction = 1.0 if raw_obs["position"] < self.goal else 0.0
        return np.array([direction, 0, 0, 0, 0, 0, -1], dtype=np.float64)
