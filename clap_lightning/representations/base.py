"""The output-representation interface: how an action chunk becomes the assistant's text, and back."""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from clap_lightning.actions import ActionFormat
from clap_lightning.representations.segments import Integers, Literal, RenderContext, Segment, TextSpan
from clap_lightning.representations.tokens import TokenIds
from clap_lightning.template import ActionUnits

if TYPE_CHECKING:
    from clap_lightning.actions import ActionStats

IGNORE_INDEX = -100


@dataclass
class Completion:
    """The supervised assistant turn, token by token.

    ``input_ids`` is what the model reads (masked integers show ``?``), ``labels`` what it must predict
    (always the true tokens), ``action_mask`` marks the tokens of the numeric tail.
    """

    input_ids: list[int]
    labels: list[int]
    action_mask: list[bool]
    text: str


@dataclass
class ParsedChunk:
    """Generated text decoded to bins, with what had to be repaired (never raised: the robot must act)."""

    bins: np.ndarray
    status: str  # "ok", "repaired" or "failed" (mid-range fallback)
    problems: list[str] = field(default_factory=list)
    reasoning: str | None = None

    @property
    def failed(self) -> bool:
        return self.status == "failed"


class Representation(ABC):
    """An output representation: the system prompt and the action format, as a list of segments.

    Implementations are small: their ``action_format`` (``actions.ActionFormat``: chunk length, dimensions, bins,
    masking, integer width), a system prompt, the reasoning text for a chunk (if any) and the segments the
    assistant writes (``segments.py``). The training tokens, the generation grammar, the fast decoder's forced
    tokens and drafts, and the parsing of generated text all follow from the segments. ``horizon``,
    ``action_dim``, ``num_bins`` and the masking options read the format; the format is the one place they live.
    """

    action_format: ActionFormat
    enable_thinking: bool
    system_message: bool = True

    @property
    def horizon(self) -> int:
        return self.action_format.horizon

    @property
    def action_dim(self) -> int:
        return self.action_format.action_dim

    @property
    def num_bins(self) -> int:
        return self.action_format.num_bins

    @property
    def mask_p_max(self) -> float:
        return self.action_format.mask_p_max

    @property
    def unmasked_prob(self) -> float:
        return self.action_format.unmasked_prob

    @property
    def fixed_width(self) -> bool:
        return self.action_format.fixed_width

    @abstractmethod
    def system_prompt(self) -> str:
        """The system message."""

    @abstractmethod
    def reasoning(self, chunk: np.ndarray, units: ActionUnits) -> str | None:
        """The free text for a physical chunk (CLAP's description), or None when the format has none."""

    @abstractmethod
    def segments(self) -> list[Segment]:
        """What the assistant writes after the generation prompt, in order (the end of turn is added)."""

    def generation_segments(self, stats: ActionStats, units: ActionUnits) -> list[Segment]:
        """The segments generation walks, knowing the data's action range and units (default: ``segments``;
        CLAP bounds its description's numbers by what the data's chunks can sum to)."""
        return self.segments()

    def completion(
        self,
        tokenizer,
        ids: TokenIds,
        bins: np.ndarray,
        chunk: np.ndarray,
        units: ActionUnits,
        rng: np.random.Generator | None,
    ) -> Completion:
        """Token ids of the assistant turn after the generation prompt, up to and including end of turn."""
        from clap_lightning.representations.grammar import bind_segments

        reasoning = self.reasoning(chunk, units)
        context = RenderContext(bins, reasoning, self.mask_p_max, self.unmasked_prob, rng)
        bound = getattr(
            self, "_bound", None
        )  # binding tokenizes the literals: once per tokenizer, not per sample
        if bound is None or bound[0] is not tokenizer or bound[1] != ids:
            bound = self._bound = (tokenizer, ids, bind_segments(self.segments(), tokenizer, ids))
        inputs: list[int] = []
        labels: list[int] = []
        action_mask: list[bool] = []
        text = ""
        for segment in bound[2]:
            part = segment.render(tokenizer, context)
            inputs += part.input_ids
            labels += part.labels
            action_mask += [part.actions] * len(part.labels)
            text += part.text
        return Completion(inputs, labels, action_mask, text)

    def integers(self) -> Integers:
        """The numeric tail's segment: the chunk's ``num_integers`` bins, as ``fixed_width`` writes them."""
        return Integers(self.num_integers, self.num_bins, self.action_dim, self.fixed_width)

    def integers_prompt(self) -> str:
        """The system prompt's words for the integers' range (and width)."""
        width = self.integers().width
        if width is not None:
            return f"integers (0-{self.num_bins} each, zero-padded to {width} digits)"
        return f"integers (0-{self.num_bins} each)"

    @property
    def num_integers(self) -> int:
        return self.action_format.num_integers

    def spans(self, text: str) -> list[tuple[Segment, str | None]]:
        """Generated text cut into its segments' spans, leniently (a missing literal is skipped)."""
        segments = self.segments()
        if "</think>" in text and not any(isinstance(s, Literal) and "</think>" in s.text for s in segments):
            # a thinking block the format does not write (an engine's chat template added it): skipped
            text = text.rpartition("</think>")[2]
        out = []
        pos = 0
        for i, segment in enumerate(segments):
            following = next((s for s in segments[i + 1 :] if isinstance(s, Literal)), None)
            span, pos = segment.take(text, pos, following.anchor if following is not None else None)
            out.append((segment, span))
        return out

    def split(self, text: str) -> tuple[str | None, str]:
        """(reasoning, numeric span) of a generated text."""
        reasoning, numbers = None, ""
        for segment, span in self.spans(text):
            if isinstance(segment, TextSpan):
                reasoning = span
            elif isinstance(segment, Integers):
                numbers = span or ""
        return reasoning, numbers

    def parse(self, text: str) -> ParsedChunk:
        """Generated text → (horizon, action_dim) bins with VLA-0's layered fallbacks.

        Trim to a multiple of the action dimension, pad a short chunk with its last step, truncate a long
        one; with no usable step at all, the mid-range action (status "failed").
        """
        reasoning, numbers = self.split(text)
        problems: list[str] = []
        shape = (self.horizon, self.action_dim)
        try:
            tokens = numbers.split()
            values = [int(t) for t in tokens if re.fullmatch(r"\d+", t)]
            if len(values) != len(tokens):
                problems.append(f"{len(tokens) - len(values)} non-integer tokens dropped")
            if any(v > self.num_bins for v in values):
                problems.append(f"values above {self.num_bins} clipped")
                values = [min(v, self.num_bins) for v in values]
            steps = len(values) // self.action_dim
            if len(values) % self.action_dim:
                problems.append(f"{len(values)} integers is not a multiple of {self.action_dim}; trimmed")
            if steps == 0:
                raise ValueError("no complete action step in the output")
            array = np.asarray(values[: steps * self.action_dim], dtype=np.int64).reshape(
                steps, self.action_dim
            )
            if steps < self.horizon:
                problems.append(f"{steps} steps padded to {self.horizon} with the last step")
                array = np.concatenate([array, np.repeat(array[-1:], self.horizon - steps, axis=0)])
            elif steps > self.horizon:
                problems.append(f"{steps} steps truncated to {self.horizon}")
                array = array[: self.horizon]
            return ParsedChunk(array, "repaired" if problems else "ok", problems, reasoning)
        except Exception as error:  # noqa: BLE001 - the fallback must catch everything
            problems.append(f"unparseable output ({error}); mid-range action")
            return ParsedChunk(
                np.full(shape, self.num_bins // 2, dtype=np.int64), "failed", problems, reasoning
            )

    def messages(self, instruction: str) -> list[dict]:
        """The chat messages of a prompt: system text (unless ``system_message`` is false), then one image and the
        instruction."""
        user = {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": instruction}]}
        if not self.system_message:
            return [user]
        return [{"role": "system", "content": [{"type": "text", "text": self.system_prompt()}]}, user]
