"""Action-chunk samples: one step's tiled camera image, the instruction and the next ``horizon`` actions."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from clap_lightning.data.source import EpisodeSource
from clap_lightning.observation import ImagePreprocessing


def chunk_at(actions: np.ndarray, step: int, horizon: int) -> np.ndarray:
    """The ``horizon`` actions from ``step``, the episode end padded with its last action."""
    chunk = actions[step : step + horizon]
    if len(chunk) < horizon:
        chunk = np.concatenate([chunk, np.repeat(actions[-1:], horizon - len(chunk), axis=0)])
    return chunk


class ChunkDataset(Dataset):
    """Every ``stride``-th step of the selected episodes (from step 0) as a sample.

    Args:
        source: where the episodes come from.
        episodes: indices into ``source.episodes()``.
        horizon: actions per chunk.
        image: the shared image preprocessing.
        train: random crop and colour jitter (otherwise the centre crop).
        stride: steps between two samples of an episode (1: every step).
        state: add the step's robot state (``source.states``) as ``"state"``.
        state_noise: in training, Gaussian noise on the state with this std per unit of each dimension's
            range (``state_range``; 0.005 ≈ 5 of the prompt's 1000 bins).
        state_range: per-dimension max − min of the states (the statistics), needed when ``state_noise`` > 0.
    """

    def __init__(
        self,
        source: EpisodeSource,
        episodes: list[int],
        horizon: int,
        image: ImagePreprocessing,
        train: bool,
        stride: int = 1,
        state: bool = False,
        state_noise: float = 0.0,
        state_range: np.ndarray | None = None,
    ) -> None:
        self.source, self.horizon, self.image, self.train = source, horizon, image, train
        self.state = state
        self.state_noise = state_noise if train else 0.0
        self.state_range = None if state_range is None else torch.as_tensor(state_range, dtype=torch.float32)
        if self.state_noise > 0 and self.state_range is None:
            raise ValueError("ChunkDataset: state_noise needs state_range")
        infos = source.episodes()
        self.index = [(e, t) for e in episodes for t in range(0, infos[e].length, stride)]
        self.instructions = {e: infos[e].instruction for e in episodes}
        self.names = {e: infos[e].name for e in episodes}

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        episode, step = self.index[i]
        agentview, wrist = self.source.frames(episode, step)
        image = self.image(agentview, wrist, train=self.train)
        sample = {
            "image": image,
            "instruction": self.instructions[episode],
            "actions": torch.from_numpy(
                chunk_at(self.source.actions(episode), step, self.horizon).astype(np.float32)
            ),
            "name": f"{self.names[episode]}:{step}",
        }
        if self.state:
            state = torch.from_numpy(self.source.states(episode)[step].astype(np.float32))
            if self.state_noise > 0:
                state = state + torch.randn(state.shape) * self.state_noise * self.state_range
            sample["state"] = state
        return sample
