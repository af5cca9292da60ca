"""CLAP: ``<think>`` + the template's language-action description, then the same integers as VLA-0."""

from __future__ import annotations

import numpy as np

from clap_lightning.actions import ACTION_DIM, HORIZON, NUM_BINS, UNMASKED_PROB, ActionFormat
from clap_lightning.plugins import records_init_args
from clap_lightning.representations.base import Completion, Representation, TokenIds
from clap_lightning.representations.segments import FreeText, Literal, Segment
from clap_lightning.representations.template_text import DescribedBins, TemplateText
from clap_lightning.template import (
    PHRASE_ORDERS,
    ActionUnits,
    check_template_options,
    describe_chunk,
    largest_values,
)


@records_init_args
class ClapRepresentation(Representation):
    """Causal language-action prediction, rendered through the chat template with thinking enabled.

    The assistant turn is ``<think>\\n{description}\\n</think>\\n\\n{integers}`` + end of turn, the description
    made from the ground-truth chunk by the paper's fixed template. Masking (the paper's CLAP-masked variant)
    touches only the numeric tail, never the description.

    Args:
        horizon: action steps per chunk (h).
        action_dim: dimensions per action step.
        num_bins: largest bin index K (integers 0..K).
        mask_p_max: action masking: the largest fraction of input integers replaced by ``?`` (0 disables; the
            paper's masked variant uses 0.4).
        unmasked_prob: action masking: probability that a sample is left unmasked (the paper: 0.4).
        max_think_tokens: generation with ``think_grammar`` false: the description is cut (``</think>``
            forced) after this many tokens.
        template_order: phrase order of the description: ``xyz`` (the paper's appendix) or ``xzy`` (its Table 1
            output and LAP's code).
        template_units: ``physical`` (the data's declared units: true cm and degrees) or ``raw`` (the paper's
            formula on the raw action values; on LIBERO 20× larger centimetres and 2× larger degrees).
        fixed_width: zero-pad every integer to the digits of ``num_bins`` (``0017 0437 1000``): each integer
            then takes the same number of tokens, so a column sits at a fixed distance from its step's start (a
            small model trained from scratch keeps its columns; the paper writes no leading zeros).
        think_grammar: generation: the description can only be one of the template's sentences (its phrases
            in order, each at most once, a number and the right unit, then the gripper phrase); false leaves
            it free text of at most ``max_think_tokens`` tokens (integers and stray words included).
        system_message: write the system message (the format's instructions) before the user turn; false leaves it
            out, for a model trained from scratch, to which a constant prefix says nothing (what it costs:
            docs/learning.md, "Where a training step's time goes").

    The first five and ``fixed_width`` make its ``action_format``; the rest is text style.
    """

    enable_thinking = True

    def __init__(
        self,
        horizon: int = HORIZON,
        action_dim: int = ACTION_DIM,
        num_bins: int = NUM_BINS,
        mask_p_max: float = 0.0,
        unmasked_prob: float = UNMASKED_PROB,
        max_think_tokens: int = 96,
        template_order: str = "xyz",
        template_units: str = "physical",
        fixed_width: bool = False,
        think_grammar: bool = True,
        system_message: bool = True,
    ) -> None:
        self.action_format = ActionFormat(
            horizon, action_dim, num_bins, mask_p_max, unmasked_prob, fixed_width
        )
        check_clap_options(self.action_format, template_order, template_units)
        if max_think_tokens < 1:
            raise ValueError(f"max_think_tokens must be positive, got {max_think_tokens}")
        self.max_think_tokens = max_think_tokens
        self.template_order, self.template_units = template_order, template_units
        self.think_grammar = think_grammar
        self.system_message = system_message

    def system_prompt(self) -> str:
        # The paper's Table 1 text.
        return (
            f"Analyze the input image and predict robot actions for the next {self.horizon} timesteps. "
            f"Each action has {self.action_dim} dimensions. First describe the motion in natural language "
            f"inside <think>...</think>. Then output exactly {self.num_integers} {self.integers_prompt()}, "
            "space-separated, for the discretized actions in timestep order. Nothing else."
        )

    def reasoning(self, chunk: np.ndarray, units: ActionUnits) -> str:
        return describe_chunk(chunk, units, self.template_order, self.template_units)

    def segments(
        self, limits: tuple[int, ...] | None = None, bins: DescribedBins | None = None
    ) -> list[Segment]:
        # The generation prompt already ends in "<think>\n"; the chat template closes the span this way.
        return [
            description_span(
                self.think_grammar,
                self.max_think_tokens,
                self.template_order,
                "{}\n",
                ("<think>",),
                limits,
                bins,
            ),
            Literal("</think>\n\n"),
            self.integers(),
        ]

    def generation_segments(self, stats, units: ActionUnits) -> list[Segment]:
        return self.segments(template_limits(self, stats, units), described_bins(self, stats, units))

    def completion(self, tokenizer, ids: TokenIds, bins, chunk, units, rng) -> Completion:
        if ids.think_end is None:
            raise ValueError("the CLAP representation needs a tokenizer with a '</think>' token")
        return super().completion(tokenizer, ids, bins, chunk, units, rng)


def description_span(
    grammar: bool,
    max_tokens: int,
    template_order: str,
    format: str = "{}",
    strip: tuple[str, ...] = (),
    limits: tuple[int, ...] | None = None,
    bins: DescribedBins | None = None,
) -> Segment:
    """The segment of a CLAP description: the template's grammar (its numbers at most ``limits`` per
    dimension, when known; ``bins``: what its numbers say about the integers, for drafts), or free text of at
    most ``max_tokens``."""
    if grammar:
        return TemplateText(
            order=PHRASE_ORDERS[template_order], format=format, strip=strip, limits=limits, bins=bins
        )
    return FreeText(max_tokens, format=format, strip=strip)


def described_bins(representation, stats, units: ActionUnits) -> DescribedBins | None:
    """What a description's numbers say about the chunk's bins on the data's grid (None for actions that are
    not the template's 7 dimensions)."""
    if stats.dim != 7:
        return None
    action_format = representation.action_format
    discretizer = action_format.discretizer(stats)
    return DescribedBins(discretizer, action_format.horizon, units, representation.template_units)


def template_limits(representation, stats, units: ActionUnits) -> tuple[int, ...]:
    """The largest number the template can say per dimension for chunks within the data's action range."""
    return largest_values(stats.min, stats.max, representation.horizon, units, representation.template_units)


def check_clap_options(action_format: ActionFormat, template_order: str, template_units: str) -> None:
    """The options every representation writing the CLAP template shares, checked."""
    check_template_options(template_order, template_units)
    if action_format.action_dim != 7:
        raise ValueError(
            "the CLAP template describes 7-D actions (xyz, rpy, gripper), got "
            f"action_dim={action_format.action_dim}"
        )
