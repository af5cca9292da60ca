"""VLA-0: the assistant writes the chunk as bare space-separated integers (thinking disabled)."""

from __future__ import annotations

import numpy as np

from clap_lightning.actions import ACTION_DIM, HORIZON, NUM_BINS, UNMASKED_PROB, ActionFormat
from clap_lightning.plugins import records_init_args
from clap_lightning.representations.base import Representation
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

    The first six make its ``action_format``.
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
        self.action_format = ActionFormat(
            horizon, action_dim, num_bins, mask_p_max, unmasked_prob, fixed_width
        )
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
