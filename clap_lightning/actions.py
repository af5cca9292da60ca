"""Per-dimension action statistics and the VLA-0 1000-bin discretization (integers 0..num_bins)."""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class ActionStats:
    """Per-dimension min/max of the training actions, the only thing needed to (de)normalize.

    They travel inside every checkpoint and export, so a policy can act without the dataset.
    """

    min: tuple[float, ...]
    max: tuple[float, ...]

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.min, dtype=np.float64), np.asarray(self.max, dtype=np.float64)
        if lo.shape != hi.shape or lo.ndim != 1:
            raise ValueError(
                f"action stats min/max must be equal-length vectors, got {lo.shape} and {hi.shape}"
            )
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError(f"action stats must be finite, got min={self.min} max={self.max}")
        if (hi < lo).any():
            raise ValueError(f"action stats have max < min in dims {np.flatnonzero(hi < lo).tolist()}")

    @property
    def dim(self) -> int:
        return len(self.min)

    @classmethod
    def from_actions(cls, actions: np.ndarray) -> ActionStats:
        actions = np.asarray(actions, dtype=np.float64).reshape(-1, np.shape(actions)[-1])
        return cls(tuple(actions.min(0).tolist()), tuple(actions.max(0).tolist()))

    def to_dict(self) -> dict:
        return {"min": list(self.min), "max": list(self.max)}

    @classmethod
    def from_dict(cls, data: dict) -> ActionStats:
        try:
            return cls(tuple(float(v) for v in data["min"]), tuple(float(v) for v in data["max"]))
        except (KeyError, TypeError) as error:
            raise ValueError(f"action stats need 'min' and 'max' lists, got {data!r}") from error

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> ActionStats:
        return cls.from_dict(json.loads(Path(path).read_text()))


class ActionOutOfRangeError(ValueError):
    """An action lies outside the statistics' range (the discretization would clip it silently)."""


@dataclass(frozen=True)
class Discretizer:
    """Maps actions to integer bins and back, exactly as VLA-0: ``round((a - min) / (max - min) * K)``.

    Args:
        stats: per-dimension min/max.
        num_bins: K; bins are the integers 0..K (K+1 values).
        tolerance: fraction of a dimension's range an action may exceed the stats by before it is an error
            (float noise in stored statistics); values inside the tolerance are clipped.
    """

    stats: ActionStats
    num_bins: int = 1000
    tolerance: float = 1e-6

    def _range(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.asarray(self.stats.min, dtype=np.float64)
        span = np.asarray(self.stats.max, dtype=np.float64) - lo
        return lo, span

    @functools.cached_property
    def _grid(self) -> tuple[np.ndarray, ...]:
        """The per-dimension constants of ``encode`` (computed once: it runs twice per training sample)."""
        lo, span = self._range()
        slack = np.maximum(span, 1e-12) * self.tolerance
        return lo, span, lo - slack, lo + span + slack, np.where(span > 0, span, 1.0), span > 0

    def encode(self, actions: np.ndarray, where: str = "actions", clip: bool = False) -> np.ndarray:
        """Continuous actions (..., D) → integer bins (..., D) in 0..num_bins.

        Raises ActionOutOfRangeError naming ``where`` (file and episode) for values outside the stats, unless
        ``clip`` (inputs at inference, e.g. a robot state just outside the training range: clipped to it).
        """
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape[-1] != self.stats.dim:
            raise ValueError(
                f"{where}: actions have {actions.shape[-1]} dims, the statistics {self.stats.dim}"
            )
        if not np.isfinite(actions).all():
            raise ValueError(f"{where}: actions contain NaN or inf")
        lo, span, low, high, safe_span, varies = self._grid
        below, above = actions < low, actions > high
        if not clip and (below.any() or above.any()):
            bad = np.argwhere(below | above)[0]
            dim = int(bad[-1])
            raise ActionOutOfRangeError(
                f"{where}: action {float(actions[tuple(bad)]):.6g} in dim {dim} is outside the statistics' range "
                f"[{lo[dim]:.6g}, {lo[dim] + span[dim]:.6g}]; recompute the statistics over this data"
            )
        bins = np.round((actions - lo) / safe_span * self.num_bins)
        bins = np.where(varies, bins, 0)
        return np.clip(bins, 0, self.num_bins).astype(np.int64)

    def decode(self, bins: np.ndarray) -> np.ndarray:
        """Integer bins (..., D) → continuous actions (..., D): ``bin / K * (max - min) + min``."""
        bins = np.clip(np.asarray(bins, dtype=np.float64), 0, self.num_bins)
        lo, span = self._range()
        return (bins / self.num_bins * span + lo).astype(np.float32)
