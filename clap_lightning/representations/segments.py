"""The pieces an action format is made of: free text, literals, a list of integers, the end of turn.

A representation lists its segments (``Representation.segments``); everything else follows from them: the
training tokens (``render``), the generation grammar (``options`` / ``feed`` / ``can_end``: what may come next,
what is forced), the drafts of fast decoding (``draft``, and ``implied``: what a finished segment says about the
next ones) and the parsing of generated text (``take``).
Segments are stateless; the per-row state of a generation is a small object each segment creates (``start``).

Segments know texts; token ids come from ``bind(tokenizer, ids)`` (a copy with its ids filled in), called once
by the grammar and the completion.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from clap_lightning.representations.drafts import IntegerDrafter, RowHistory, lookup_draft, written

if TYPE_CHECKING:
    from clap_lightning.representations.tokens import TokenIds


@dataclass(frozen=True)
class Free:
    """Any token except ``banned`` may come next (a free text span)."""

    banned: tuple[int, ...] = ()


@dataclass
class Rendered:
    """One segment's part of a supervised completion."""

    input_ids: list[int]
    labels: list[int]
    text: str
    actions: bool = False  # the tokens count as action tokens (``Completion.action_mask``)


@dataclass
class RenderContext:
    """What the segments of one training sample are rendered from."""

    bins: np.ndarray
    reasoning: str | None
    mask_p_max: float
    unmasked_prob: float
    rng: np.random.Generator | None = None


class Segment(ABC):
    """One span of the assistant turn, after the generation prompt."""

    ids: TokenIds | None = None

    def bind(self, tokenizer, ids: TokenIds) -> Segment:
        """A copy whose token ids come from ``tokenizer``."""
        return dataclasses.replace(self, ids=ids)

    @abstractmethod
    def start(self):
        """A fresh per-row state."""

    @abstractmethod
    def options(self, state) -> list[int] | Free:
        """The tokens that continue this segment (``[]``: none, it must end)."""

    @abstractmethod
    def can_end(self, state) -> bool:
        """Whether the segment is complete, so that the next one may start."""

    @abstractmethod
    def feed(self, state, token: int) -> None:
        """Advance the state past one of ``options``'s tokens."""

    @abstractmethod
    def max_tokens(self) -> int:
        """The most tokens the segment can write."""

    def vocabulary(self) -> set[int]:
        """The ids ``options`` can list (free text: none)."""
        return set()

    def longest_forced(self) -> int:
        """The most tokens the segment can force in a row (each the only option after the one before)."""
        return 0

    def implied(self, state) -> list[float | None] | None:
        """What the segment's finished text says about the integers after it: per action dimension, the value
        its integers probably hold (None where it says nothing); None when it says nothing at all. Drafts of
        later segments start from it (``RowHistory.implied``)."""
        return None

    def stated_chunk(self, state) -> list[int] | None:
        """The integers of the whole chunk this segment has written (``Integers``, once complete), else None.
        Drafts of later segments describe it (``RowHistory.chunk``: a description after the integers)."""
        return None

    def draft(self, state, reference, row: RowHistory, budget: int) -> list[int]:
        """Tokens that probably continue the segment (checked by the grammar; may run into the next segments).

        ``reference`` is this segment's final state over the previous output of the same stream, or None.
        """
        return []

    @abstractmethod
    def render(self, tokenizer, context: RenderContext) -> Rendered:
        """The segment's training tokens for one sample."""

    @abstractmethod
    def take(self, text: str, pos: int, anchor: str | None) -> tuple[str | None, int]:
        """(span, position after it) of this segment in generated text, leniently; ``anchor`` is the text the
        next literal starts with (None: the end of the text follows)."""


@dataclass
class _Count:
    tokens: int = 0


@dataclass(frozen=True, kw_only=True)
class TextSpan(Segment):
    """A span of language: the sample's reasoning, written as ``format`` says (the representation's ``split``
    returns it as the reasoning).

    Args:
        format: how the sample's reasoning is written (``{}`` is the reasoning).
        strip: strings removed from a parsed span (e.g. an opening tag an engine echoes).
    """

    format: str = "{}"
    strip: tuple[str, ...] = ()
    ids: TokenIds | None = None

    def draft(self, state, reference, row: RowHistory, budget: int) -> list[int]:
        # The previous output first: consecutive queries of a stream mostly describe the same motion.
        if row.reference and not row.tokens:
            return row.reference[:budget]
        return lookup_draft([s for s in (row.reference, row.tokens, row.prompt) if s], row.tokens, budget)

    def render(self, tokenizer, context: RenderContext) -> Rendered:
        if context.reasoning is None:
            raise ValueError("a representation with a free-text segment must return reasoning text")
        text = self.format.format(context.reasoning)
        ids = tokenizer.encode(text, add_special_tokens=False)
        return Rendered(ids, list(ids), text)

    def take(self, text: str, pos: int, anchor: str | None) -> tuple[str | None, int]:
        if anchor is None:
            end = len(text)
        else:
            end = text.rfind(anchor, pos)
            if end < 0:  # the literal after the text is missing: the text is taken as absent
                return None, pos
        span = text[pos:end]
        for s in self.strip:
            span = span.replace(s, "")
        return span.strip(), end


@dataclass(frozen=True)
class FreeText(TextSpan):
    """Free text of at most ``max_length`` tokens (no end of turn inside); the next segment starts it off.

    Args:
        max_length: tokens after which the next segment is forced.
        format: how the sample's reasoning is written (``{}`` is the reasoning).
        strip: strings removed from a parsed span (e.g. an opening tag an engine echoes).
    """

    max_length: int

    def start(self):
        return _Count()

    def options(self, state) -> list[int] | Free:
        return Free((self.ids.eos,)) if state.tokens < self.max_length else []

    def can_end(self, state) -> bool:
        return True

    def feed(self, state, token: int) -> None:
        state.tokens += 1

    def max_tokens(self) -> int:
        return self.max_length


@dataclass
class _Fed:
    index: int = 0


@dataclass(frozen=True)
class Literal(Segment):
    """Fixed text, every token forced (``</think>`` and the blank line, a separator).

    Args:
        text: the literal text, tokenized as the tokenizer writes it.
    """

    text: str
    ids: TokenIds | None = None
    tokens: tuple[int, ...] = ()

    def bind(self, tokenizer, ids: TokenIds) -> Literal:
        tokens = tuple(tokenizer.encode(self.text, add_special_tokens=False))
        if not tokens:
            raise ValueError(f"the literal {self.text!r} tokenizes to nothing")
        return dataclasses.replace(self, ids=ids, tokens=tokens)

    def start(self):
        return _Fed()

    def options(self, state) -> list[int] | Free:
        return [self.tokens[state.index]] if state.index < len(self.tokens) else []

    def can_end(self, state) -> bool:
        return state.index == len(self.tokens)

    def feed(self, state, token: int) -> None:
        state.index += 1

    def max_tokens(self) -> int:
        return len(self.tokens)

    def longest_forced(self) -> int:
        return len(self.tokens)

    def vocabulary(self) -> set[int]:
        return set(self.tokens)

    def draft(self, state, reference, row: RowHistory, budget: int) -> list[int]:
        return list(self.tokens[state.index : state.index + budget])

    def render(self, tokenizer, context: RenderContext) -> Rendered:
        return Rendered(list(self.tokens), list(self.tokens), self.text)

    def take(self, text: str, pos: int, anchor: str | None) -> tuple[str | None, int]:
        mark = self.anchor
        at = text.find(mark, pos) if mark else -1
        return None, (at + len(mark) if at >= 0 else pos)

    @property
    def anchor(self) -> str:
        """The text that locates the literal in generated text (its non-blank part, else itself)."""
        return self.text.strip() or self.text


@dataclass
class _Integers:
    values: list[int] = field(default_factory=list)  # completed integers
    current: str = ""  # digits of the integer being written


@dataclass(frozen=True)
class Integers(Segment):
    """Exactly ``count`` integers 0..``max_value``, separated by single spaces: without leading zeros, or with
    ``fixed_width`` all zero-padded to the digits of ``max_value`` (``0017 0437 1000``).

    Args:
        count: integers to write (horizon × action dim).
        max_value: the largest integer K.
        period: integers per action step (drafts extrapolate along it).
        fixed_width: zero-pad every integer to ``len(str(max_value))`` digits.
    """

    count: int
    max_value: int
    period: int
    fixed_width: bool = False
    ids: TokenIds | None = None

    @property
    def width(self) -> int | None:
        """Digits of every integer (None: as many as its value needs)."""
        return len(str(self.max_value)) if self.fixed_width else None

    def format(self, value: int) -> str:
        """One integer as this segment writes it."""
        return written(value, self.width)

    def start(self):
        return _Integers()

    def options(self, state) -> list[int] | Free:
        options = []
        current = state.current
        width = self.width
        if width is not None:
            if len(current) < width:
                scale = 10 ** (width - len(current) - 1)
                for digit, token in enumerate(self.ids.digits):
                    if int(current + str(digit)) * scale <= self.max_value:
                        options.append(token)
            elif len(state.values) + 1 < self.count:
                options.append(self.ids.space)
            return options
        if current != "0":
            for digit, token in enumerate(self.ids.digits):
                if int(current + str(digit)) <= self.max_value:
                    options.append(token)
        if current and len(state.values) + 1 < self.count:
            options.append(self.ids.space)
        return options

    def can_end(self, state) -> bool:
        complete = len(state.current) == self.width if self.fixed_width else bool(state.current)
        return complete and len(state.values) + 1 == self.count

    def feed(self, state, token: int) -> None:
        if token == self.ids.space:
            state.values.append(int(state.current))
            state.current = ""
        else:
            state.current += str(self.ids.digits.index(token))

    def finish(self, state) -> None:
        """The integer being written is complete (the next segment started)."""
        if state.current:
            state.values.append(int(state.current))
            state.current = ""

    def max_tokens(self) -> int:
        return self.count * len(str(self.max_value)) + self.count - 1

    def vocabulary(self) -> set[int]:
        return {*self.ids.digits, self.ids.space}

    def stated_chunk(self, state) -> list[int] | None:
        values = state.values + ([int(state.current)] if state.current else [])
        complete = len(values) == self.count and (
            not self.fixed_width or len(state.current) in (0, self.width)
        )
        return values if complete else None

    def draft(self, state, reference, row: RowHistory, budget: int) -> list[int]:
        drafter = IntegerDrafter(self.ids, self.count, self.period, self.max_value, self.width)
        known = reference.values if reference is not None else None
        return drafter.draft(state.values, known, state.current, budget, row.implied)

    def render(self, tokenizer, context: RenderContext) -> Rendered:
        ids = self.ids
        integers = [int(b) for b in np.asarray(context.bins).reshape(-1)]
        if len(integers) != self.count:
            raise ValueError(f"{len(integers)} bins for a segment of {self.count} integers")
        masked: set[int] = set()
        rng = context.rng
        if context.mask_p_max > 0 and rng is not None and rng.random() >= context.unmasked_prob:
            n = int(round(rng.uniform(0.0, context.mask_p_max) * len(integers)))
            masked = set(rng.choice(len(integers), size=n, replace=False).tolist()) if n else set()
        inputs: list[int] = []
        labels: list[int] = []
        texts = [self.format(value) for value in integers]
        digit_ids, space, question = ids.digits, ids.space, ids.question
        for index, text in enumerate(texts):
            if index:
                inputs.append(space)
                labels.append(space)
            digits = [digit_ids[ord(c) - 48] for c in text]  # "0" is 48
            labels.extend(digits)
            inputs.extend([question] * len(digits) if index in masked else digits)
        return Rendered(inputs, labels, " ".join(texts), actions=True)

    def take(self, text: str, pos: int, anchor: str | None) -> tuple[str | None, int]:
        end = text.find(anchor, pos) if anchor else -1
        end = len(text) if end < 0 else end
        return text[pos:end], end


@dataclass
class _Ended:
    done: bool = False


@dataclass(frozen=True)
class EndOfTurn(Segment):
    """The end-of-turn token that closes every assistant turn (the grammar adds it after the last segment)."""

    ids: TokenIds | None = None

    def start(self):
        return _Ended()

    def options(self, state) -> list[int] | Free:
        return [] if state.done else [self.ids.eos]

    def can_end(self, state) -> bool:
        return state.done

    def feed(self, state, token: int) -> None:
        state.done = True

    def max_tokens(self) -> int:
        return 1

    def vocabulary(self) -> set[int]:
        return {self.ids.eos}

    def draft(self, state, reference, row: RowHistory, budget: int) -> list[int]:
        return [] if state.done else [self.ids.eos][:budget]

    def render(self, tokenizer, context: RenderContext) -> Rendered:
        return Rendered([self.ids.eos], [self.ids.eos], tokenizer.decode([self.ids.eos]))

    def take(self, text: str, pos: int, anchor: str | None) -> tuple[str | None, int]:
        return None, len(text)
