"""CLAP's causal-order control: the same integers first, the same language description after them."""

from __future__ import annotations

import numpy as np

from clap_lightning.actions import ACTION_DIM, HORIZON, NUM_BINS, UNMASKED_PROB, ActionFormat
from clap_lightning.plugins import records_init_args
from clap_lightning.representations.base import Representation
from clap_lightning.representations.clap import (
    check_clap_options,
    described_bins,
    description_span,
    template_limits,
)
from clap_lightning.representations.segments import Literal, Segment
from clap_lightning.representations.template_text import DescribedBins
from clap_lightning.template import ActionUnits, describe_chunk


@records_init_args
class ClapSuffixRepresentation(Representation):
    """The integers, a newline, then the CLAP template's description of the chunk, then end of turn.

    The ablation the paper's claim implies: the same targets as ``ClapRepresentation`` in the other order, so
    the description cannot condition the actions (it is written after them) and only shapes what the model
    learns. Thinking is disabled in the chat template, as for VLA-0.

    Args:
        horizon: action steps per chunk (h).
        action_dim: dimensions per action step (7: the template describes xyz, rpy, gripper).
        num_bins: largest bin index K (integers 0..K).
        mask_p_max: action masking: the largest fraction of input integers replaced by ``?`` (0 disables).
        unmasked_prob: action masking: probability that a sample is left unmasked.
        max_description_tokens: generation with ``description_grammar`` false: end of turn is forced after
            this many description tokens.
        template_order: phrase order of the description (see ``ClapRepresentation``).
        template_units: ``physical`` or ``raw`` (see ``ClapRepresentation``).
        fixed_width: zero-pad every integer to the digits of ``num_bins`` (see ``ClapRepresentation``).
        description_grammar: generation: the description can only be one of the template's sentences (see
            ``ClapRepresentation.think_grammar``); false leaves it free text.
        system_message: write the system message before the user turn (see ``ClapRepresentation``).

    The first five and ``fixed_width`` make its ``action_format``; the rest is text style.
    """

    enable_thinking = False

    def __init__(
        self,
        horizon: int = HORIZON,
        action_dim: int = ACTION_DIM,
        num_bins: int = NUM_BINS,
        mask_p_max: float = 0.0,
        unmasked_prob: float = UNMASKED_PROB,
        max_description_tokens: int = 96,
        template_order: str = "xyz",
        template_units: str = "physical",
        fixed_width: bool = False,
        description_grammar: bool = True,
        system_message: bool = True,
    ) -> None:
        self.action_format = ActionFormat(
            horizon, action_dim, num_bins, mask_p_max, unmasked_prob, fixed_width
        )
        check_clap_options(self.action_format, template_order, template_units)
        if max_description_tokens < 1:
            raise ValueError(f"max_description_tokens must be positive, got {max_description_tokens}")
        self.max_description_tokens = max_description_tokens
        self.template_order, self.template_units = template_order, template_units
        self.description_grammar = description_grammar
        self.system_message = system_message

    def system_prompt(self) -> str:
        return (
            f"Analyze the input image and predict robot actions for the next {self.horizon} timesteps. "
            f"Each action has {self.action_dim} dimensions. First output exactly {self.num_integers} "
            f"{self.integers_prompt()}, space-separated, for the discretized actions in timestep order. Then, on "
            "a new line, describe the motion in natural language. Nothing else."
        )

    def reasoning(self, chunk: np.ndarray, units: ActionUnits) -> str:
        return describe_chunk(chunk, units, self.template_order, self.template_units)

    def segments(
        self, limits: tuple[int, ...] | None = None, bins: DescribedBins | None = None
    ) -> list[Segment]:
        return [
            self.integers(),
            Literal("\n"),
            description_span(
                self.description_grammar,
                self.max_description_tokens,
                self.template_order,
                limits=limits,
                bins=bins,
            ),
        ]

    def generation_segments(self, stats, units: ActionUnits) -> list[Segment]:
        # bins: the description is drafted from the integers written before it
        return self.segments(template_limits(self, stats, units), described_bins(self, stats, units))
