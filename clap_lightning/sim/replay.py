"""Replaying a fixed action sequence open-loop (then holding its last action): the blind baseline of the
demonstrations' mean action sequence, and ``record``'s re-recording of binned demos.

The baseline sees nothing (no camera, no robot state): at env step ``t`` after the wait steps it executes the mean of the
demos' ``t``-th actions (each demo padded with its last action, the gripper command snapped to open / close).
Evaluated from unseen init states (``evaluate --policy replay --demos …``) it says how much of a policy's
success the task's init-state variation leaves to perception: where it scores high, a high success rate shows
the demos were fitted, not that the policy sees.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from clap_lightning.policy.interface import StepPolicy
from clap_lightning.sim.rollout import snap_gripper


class Demos(Protocol):
    """The part of an ``EpisodeSource`` (``clap_lightning.data``) the means read: each demo's instruction and
    actions."""

    def episodes(self) -> list: ...

    def actions(self, episode: int) -> np.ndarray: ...


def mean_action_sequences(source: Demos) -> dict[str, np.ndarray]:
    """Per instruction, the step-wise mean of the source's demos (T×7, T the longest demo).

    Raises:
        ValueError: the source holds no episode, or an episode's actions are not 7-D.
    """
    by_instruction: dict[str, list[np.ndarray]] = {}
    infos = source.episodes()
    if not infos:
        raise ValueError("replay: the demos hold no episode")
    for index, info in enumerate(infos):
        actions = np.asarray(source.actions(index), dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] != 7 or len(actions) == 0:
            raise ValueError(f"replay: {info.name} has actions of shape {actions.shape}; expected (T, 7)")
        by_instruction.setdefault(info.instruction, []).append(actions)
    means = {}
    for instruction, demos in by_instruction.items():
        length = max(len(a) for a in demos)
        padded = np.stack([np.concatenate([a, np.repeat(a[-1:], length - len(a), axis=0)]) for a in demos])
        means[instruction] = snap_gripper(padded.mean(axis=0))
    return means


class ReplayPolicy(StepPolicy):
    """Step policy (``policy.interface.StepPolicy``) executing a fixed action sequence open-loop, then holding its
    last action.

    Args:
        sequence: the actions (T×7) every episode replays; or
        by_instruction: instruction → actions: each episode replays the sequence of its env's instruction.
    """

    def __init__(
        self, sequence: np.ndarray | None = None, by_instruction: dict[str, np.ndarray] | None = None
    ) -> None:
        if (sequence is None) == (by_instruction is None):
            raise ValueError(
                "ReplayPolicy replays a sequence or one sequence per instruction, not both or none"
            )
        self.by_instruction = by_instruction
        self.sequence = None if sequence is None else np.asarray(sequence, dtype=np.float64)
        self.t = 0

    def reset(self, env: Any, raw_obs: dict) -> None:
        self.t = 0
        if self.by_instruction is None:
            return
        if env.instruction not in self.by_instruction:
            known = "; ".join(sorted(self.by_instruction))
            raise ValueError(
                f"replay: no demo has the instruction {env.instruction!r} of {env.suite} task {env.task_id}; "
                f"the demos' instructions: {known}"
            )
        self.sequence = self.by_instruction[env.instruction]

    def act(self, raw_obs: dict) -> np.ndarray:
        if self.sequence is None:
            raise RuntimeError("ReplayPolicy.act before reset")
        action = self.sequence[min(self.t, len(self.sequence) - 1)]
        self.t += 1
        return action.copy()


class ReplayFactory:
    """Picklable ``() -> ReplayPolicy`` of per-instruction sequences (built in each simulator worker)."""

    def __init__(self, sequences: dict[str, np.ndarray]) -> None:
        self.sequences = sequences

    def __call__(self) -> ReplayPolicy:
        return ReplayPolicy(by_instruction=self.sequences)
