"""VLA-0: the assistant writes the chunk as bare space-separated integers (thinking disabled)."""

from __future__ import annotations

import numpy as np

from clap_lightning.plugins import records_init_args
from clap_lightning.representations.base import ACTION_DIM, HORIZON, NUM_BINS, UNMASKED_PROB, Representation
from clap_lightning.representations.segments import Segment
from clap_lightning.template import ActionUnits


@records_init_args
class Vla0Representation(Representation):
    """Bare integers, as VLA-0: ``408 980 166 ... 1000`` then end of turn.

    Args:
        horizon: action steps per chunk (h).
        action_dim: dimensions per action step.
        num_bins: largest bin index K (integers 0..K).
        mask_p_max: action masking: the largest fraction of input integers replaced by ``?`` (0 disables).
        unmasked_prob: action masking: probability that a sample is left unmasked.
        fixed_width: zero-pad every integer to the digits of ``num_bins`` (see ``ClapRepresentation``).
        system_message: write the system message before the user turn (see ``ClapRepresentation``).
    """

    enable_thinking = False

    def __init__(
        self,
        horizon: int = HORIZON,
        action_dim: int = ACTION_DIM,
        num_bins: int = NUM_BINS,
        mask_p_max: float = 0.0,
        unmasked_prob: float = UNMASKED_PROB,
        fixed_width: bool = False,
        system_message: bool = True,
    ) -> None:
        _check(horizon, action_dim, num_bins, mask_p_max, unmasked_prob)
        self.horizon, self.action_dim, self.num_bins = horizon, action_dim, num_bins
        self.mask_p_max, self.unmasked_prob = mask_p_max, unmasked_prob
        self.fixed_width = fixed_width
        self.system_message = system_message

    def system_prompt(self) -> str:
        return (
            f"Analyze the input image and predict robot actions for the next {self.horizon} timesteps. "
            f"Each action has {self.action_dim} dimensions. Output a single sequence of {self.num_integers} "
            f"{self.integers_prompt()}, representing the {self.horizon} timesteps sequentially. "
            "Provide only space separated numbers. Nothing else."
        )

    def reasoning(self, chunk: np.ndarray, units: ActionUnits) -> None:
        return None

    def segments(self) -> list[Segment]:
        return [self.integers()]


def _check(horizon: int, action_dim: int, num_bins: int, mask_p_max: float, unmasked_prob: float) -> None:
    if horizon < 1 or action_dim < 1 or num_bins < 1:
        raise ValueError(
            f"horizon, action_dim and num_bins must be positive, got {horizon}, {action_dim}, {num_bins}"
        )
    if not 0.0 <= mask_p_max <= 1.0:
        raise ValueError(f"mask_p_max must be in [0, 1], got {mask_p_max}")
    if not 0.0 <= unmasked_prob <= 1.0:
        raise ValueError(f"unmasked_prob must be in [0, 1], got {unmasked_prob}")
