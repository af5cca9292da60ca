"""Actions: the format a chunk is written in, per-dimension statistics and the VLA-0 discretization (integers
0..num_bins)."""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# The action format's defaults (the paper's: 8-step chunks of 7-D actions on 1000 bins; with masking on, 40 % of
# samples stay unmasked), written once: `ActionFormat` and every representation's constructor read them here.
HORIZON, ACTION_DIM, NUM_BINS, UNMASKED_PROB = 8, 7, 1000, 0.4


@dataclass(frozen=True)
class ActionFormat:
    """What an action chunk is as integers: its length, its dimensions, its bins, how the training inputs mask it and
    how wide each integer is written. A representation owns one (``Representation.action_format``); the data cuts
    its chunks to ``horizon``, the discretizer bins on ``num_bins`` and the protocol executes ``horizon`` steps per
    query unless told otherwise. The words around the integers (prompt, description, grammar) are the
    representation's text style, not part of the format.

    Args:
        horizon: action steps per chunk (h).
        action_dim: dimensions per action step.
        num_bins: largest bin index K (integers 0..K).
        mask_p_max: action masking: the largest fraction of input integers replaced by ``?`` (0 disables).
        unmasked_prob: action masking: probability that a sample is left unmasked.
        fixed_width: zero-pad every integer to the digits of ``num_bins`` (``0017 0437 1000``).
    """

    horizon: int = HORIZON
    action_dim: int = ACTION_DIM
    num_bins: int = NUM_BINS
    mask_p_max: float = 0.0
    unmasked_prob: float = UNMASKED_PROB
    fixed_width: bool = False

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.action_dim < 1 or self.num_bins < 1:
            raise ValueError(
                "horizon, action_dim and num_bins must be positive, got "
                f"{self.horizon}, {self.action_dim}, {self.num_bins}"
            )
        if not 0.0 <= self.mask_p_max <= 1.0:
            raise ValueError(f"mask_p_max must be in [0, 1], got {self.mask_p_max}")
        if not 0.0 <= self.unmasked_prob <= 1.0:
            raise ValueError(f"unmasked_prob must be in [0, 1], got {self.unmasked_prob}")

    @property
    def num_integers(self) -> int:
        """Integers per chunk (horizon × action dim)."""
        return self.horizon * self.action_dim

    @property
    def width(self) -> int | None:
        """Digits of every integer with ``fixed_width`` (those of ``num_bins``); None: as many as its value needs."""
        return len(str(self.num_bins)) if self.fixed_width else None

    def discretizer(self, stats: ActionStats) -> Discretizer:
        """The discretizer of actions with these statistics onto this format's bins."""
        return Discretizer(stats, self.num_bins)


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
    num_bins: int = NUM_BINS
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
