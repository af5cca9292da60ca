"""The episode-source interface: what the training data must provide, whatever its file format."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from clap_lightning.template import ActionUnits


@dataclass(frozen=True)
class EpisodeInfo:
    """One demonstration: a name for error messages (file and episode), its length and its instruction."""

    name: str
    length: int
    instruction: str


class EpisodeSource(ABC):
    """A set of demonstration episodes with two cameras and 7-D actions in declared physical units.

    ``episodes()`` must be cheap after the first call and must validate the data (missing files or keys,
    wrong shapes) before any training starts; ``frames`` is called from DataLoader workers, so
    implementations open file handles lazily per process.
    """

    units: ActionUnits

    @abstractmethod
    def episodes(self) -> list[EpisodeInfo]:
        """All episodes, validated."""

    @abstractmethod
    def actions(self, episode: int) -> np.ndarray:
        """The episode's actions, T×D float32."""

    @abstractmethod
    def frames(self, episode: int, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(agentview, wrist) H×W×3 uint8 frames of one step, in the source's raw orientation."""

    def states(self, episode: int) -> np.ndarray:
        """The episode's proprioceptive robot states, T×S float32 (LIBERO: eef position, eef axis-angle and the
        two gripper finger positions, S = 8), for prompts that carry the state (``data.state: true``)."""
        raise NotImplementedError(
            f"{type(self).__name__} provides no robot state; set data.state to false or use a source that "
            "stores one (LiberoHdf5Source, SimulatorDemoSource, LeRobotSource)"
        )

    def camera_size(self) -> int | None:
        """The side of every episode's square camera frames, both cameras alike (what a rollout renders for a
        policy trained on them, stored in its checkpoint); None when they differ or are not square, and by default
        (a source that does not say)."""
        return None

    def check(self) -> None:
        """Validate the data cheaply enough to run before any model is built or downloaded (the CLI does):
        raise naming the missing file, folder or key. The default validates every episode."""
        self.episodes()

    def fingerprint(self) -> str:
        """A string that changes when the data changes (used to validate cached statistics)."""
        return ";".join(f"{e.name}:{e.length}" for e in self.episodes())
