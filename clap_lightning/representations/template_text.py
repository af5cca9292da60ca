"""The CLAP template's language as a grammar: a description span that can only say what the template says.

``describe_chunk`` writes ``move forward 3 cm, move down 2 cm, close gripper``: the phrases of the non-zero
dimensions in the template's order, each at most once, a positive integer and its unit (degrees in tens), then
the gripper phrase. Generated under ``TemplateText`` the description is always one of those sentences: no
integers inside the span, no phrase out of order or repeated, no missing gripper phrase, no unit after the
wrong dimension. It walks the tokens the way the tokenizer writes a description, piece by piece (the phrase,
the space, one token per digit, the unit, the comma); ``bind`` checks that on sample descriptions and refuses
a tokenizer that merges across those pieces. The state keeps what the description said (each dimension's
signed number, the gripper phrase), from which the fast decoder drafts the integers after it (``implied``, with
``DescribedBins``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from clap_lightning.actions import Discretizer
from clap_lightning.representations.segments import Free, TextSpan
from clap_lightning.template import (
    PHRASES,
    ActionUnits,
    describe_phrase,
    described_means,
    described_values,
    gripper_phrase,
    phrase,
)

GRIPPER = -1
"""The head that writes the gripper phrase (the description's last)."""


@dataclass(frozen=True)
class _Pieces:
    """The token ids of a description's pieces, as the tokenizer writes them."""

    heads: tuple[tuple[tuple[int, ...], int], ...]  # (tokens, dimension or GRIPPER) of a description's start
    later_heads: tuple[tuple[tuple[int, ...], int], ...]  # the same after a comma (a leading space)
    space: tuple[int, ...]
    units: dict[str, tuple[int, ...]]
    comma: tuple[int, ...]
    end: tuple[int, ...]  # the format's text after the description ("\n" in CLAP's think span)
    # +1 for a dimension's positive phrase and "open gripper", -1 for the negative one and "close gripper"
    signs: dict[tuple[int, ...], int] = field(default_factory=dict)


@dataclass
class _Description:
    phase: str = "head"  # head, space, number, unit, comma, end, done
    heads: tuple = ()  # the heads that may start here
    prefix: list[int] = field(default_factory=list)  # head tokens written so far
    dimension: int = GRIPPER
    rank: int = 0  # the first position of the template's order still free
    digits: str = ""
    at: int = 0  # tokens of the current forced piece written
    sign: int = 1  # the current phrase's sign
    said: dict[int, int] = field(default_factory=dict)  # each phrased dimension's signed number
    open: bool | None = None  # the gripper phrase's state, once written
    implied: list[float | None] | None = None  # ``TemplateText.implied`` once the description is done
    written: list[int] = field(default_factory=list)  # the span's tokens so far (drafts from a chunk)


@dataclass(frozen=True)
class DescribedBins:
    """Where a description puts the integers after it: the bins of the per-step mean action it states
    (``template.described_means``) on the data's grid. The fast decoder drafts a chunk's first step from them.

    Args:
        discretizer: the data's action statistics and bins (the representation's grid).
        horizon: actions per chunk (a said number is the sum over them).
        units: the data's action units.
        template_units: the representation's ``template_units``.
    """

    discretizer: Discretizer
    horizon: int
    units: ActionUnits = ActionUnits()
    template_units: str = "physical"

    def __call__(self, said: dict[int, int], is_open: bool | None) -> list[float | None]:
        means = described_means(said, is_open, self.horizon, self.units, self.template_units)
        bins = self.discretizer.encode(np.asarray([0.0 if m is None else m for m in means]), clip=True)
        return [None if m is None else float(b) for m, b in zip(means, bins, strict=True)]

    def values(self, bins: list[int]) -> tuple[list[int], bool]:
        """What the description of a chunk written as ``bins`` says (``template.described_values``)."""
        actions = self.discretizer.decode(np.asarray(bins).reshape(self.horizon, -1))
        return described_values(actions, self.units, self.template_units)


@dataclass(frozen=True)
class TemplateText(TextSpan):
    """The span of a CLAP description, constrained to the template's sentences.

    Args:
        order: the dimensions in the template's phrase order (``template.PHRASE_ORDERS``).
        max_digits: digits of the largest number a phrase may say (4: up to 9999 cm or degrees, ``raw`` units
            included).
        limits: the largest number each dimension's phrase may say (x … yaw; ``template.largest_values`` of
            the data's action range), a dimension that cannot reach its smallest number left out; None: only
            ``max_digits``.
        format: how the sample's reasoning is written: ``{}`` first, then the text that closes the span.
        strip: strings removed from a parsed span.
    """

    order: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    max_digits: int = 4
    limits: tuple[int, ...] | None = None
    bins: DescribedBins | None = None
    pieces: _Pieces | None = None

    def __post_init__(self) -> None:
        if sorted(self.order) != list(range(len(PHRASES))):
            raise ValueError(
                f"order must list the dimensions 0..{len(PHRASES) - 1} once each, got {self.order}"
            )
        if not self.format.startswith("{}") or "{}" in self.format[2:]:
            raise ValueError(f"a template span's format must start with its one '{{}}', got {self.format!r}")
        if self.max_digits < 1:
            raise ValueError(f"max_digits must be positive, got {self.max_digits}")
        if self.limits is not None and len(self.limits) != len(PHRASES):
            raise ValueError(f"limits need one number per dimension x … yaw, got {self.limits}")

    # -- binding ----------------------------------------------------------------------------------------
    def bind(self, tokenizer, ids) -> TemplateText:
        def encode(text: str) -> tuple[int, ...]:
            return tuple(tokenizer.encode(text, add_special_tokens=False))

        phrases = [(describe_phrase(d, sign), d, sign) for d in self.order for sign in (1, -1)]
        phrases += [(gripper_phrase(is_open), GRIPPER, 1 if is_open else -1) for is_open in (True, False)]
        pieces = _Pieces(
            heads=tuple((encode(text), d) for text, d, _ in phrases),
            later_heads=tuple((encode(" " + text), d) for text, d, _ in phrases),
            space=encode(" "),
            units={unit: encode(" " + unit) for _, _, unit in PHRASES},
            comma=encode(","),
            end=encode(self.format[2:]) if self.format[2:] else (),
            signs={encode(lead + text): sign for text, _, sign in phrases for lead in ("", " ")},
        )
        bound = dataclasses.replace(self, ids=ids, pieces=pieces)
        for heads in (pieces.heads, pieces.later_heads):
            for tokens, _ in heads:
                if not tokens or any(t[: len(tokens)] == tokens for t, _ in heads if t != tokens):
                    raise ValueError(
                        f"the tokenizer writes the template phrase {tokenizer.decode(list(tokens))!r} as a prefix "
                        "of another; the think span cannot be constrained (set think_grammar: false)"
                    )
        unlimited = dataclasses.replace(bound, limits=None)  # the samples' numbers may exceed the limits
        for text in _samples(self.order):
            if not unlimited.accepts(list(encode(text + self.format[2:]))):
                raise ValueError(
                    f"the tokenizer does not write the CLAP template piece by piece (e.g. {text!r}); the think "
                    "span cannot be constrained (set think_grammar: false)"
                )
        return bound

    def accepts(self, tokens: list[int]) -> bool:
        """Whether the grammar walks exactly these tokens from start to end (a description as encoded)."""
        state = self.start()
        for token in tokens:
            options = self.options(state)
            if isinstance(options, Free) or token not in options:
                return False
            self.feed(state, token)
        return self.can_end(state)

    # -- the machine ------------------------------------------------------------------------------------
    def start(self):
        return _Description(heads=self.pieces.heads)

    def options(self, state) -> list[int] | Free:
        if state.phase == "head":
            n = len(state.prefix)
            out: list[int] = []
            for tokens, dimension in state.heads:
                if dimension != GRIPPER and (
                    self.order.index(dimension) < state.rank or self.limit(dimension) < _smallest(dimension)
                ):
                    continue
                if len(tokens) > n and list(tokens[:n]) == state.prefix and tokens[n] not in out:
                    out.append(tokens[n])
            return out
        if state.phase == "number":
            tens = _smallest(state.dimension) == 10  # the template rounds degrees to tens
            room, limit = self.max_digits - len(state.digits), self.limit(state.dimension)
            out = []
            for d in range(1 if not state.digits else 0, 10):
                tail = "0" if tens and d else ""  # in degrees a non-zero digit still needs its trailing zero
                if room >= 1 + len(tail) and int(state.digits + str(d) + tail) <= limit:
                    out.append(self.ids.digits[d])
            if state.digits and (not tens or state.digits.endswith("0")):
                out.append(self._unit_of(state.dimension)[0])
            return out
        piece = self._piece(state)
        return [piece[state.at]] if piece is not None and state.at < len(piece) else []

    def can_end(self, state) -> bool:
        return state.phase == "done"

    def implied(self, state) -> list[float | None] | None:
        if self.bins is None or state.phase != "done":
            return None
        # asked at every draft of the integers after it; a function of the finished state, so caching it on a
        # state that probes share (grammar._copied) changes nothing they read
        if state.implied is None:
            state.implied = self.bins(state.said, state.open)
        return state.implied

    def draft(self, state, reference, row, budget: int) -> list[int]:
        # After the integers (the causal-order control) the description is the chunk's, nearly to the token.
        if self.bins is not None and row.chunk is not None:
            tokens = self._description_tokens(*self.bins.values(row.chunk))
            n = len(state.written)
            if tokens[:n] == state.written:
                return tokens[n : n + budget]
        return super().draft(state, reference, row, budget)

    def _description_tokens(self, values: list[int], is_open: bool) -> list[int]:
        """The tokens of the description saying ``values`` (x … yaw) and the gripper, piece by piece."""
        pieces = self.pieces
        out: list[int] = []
        for d in [*(d for d in self.order if values[d] != 0), GRIPPER]:
            sign = (1 if is_open else -1) if d == GRIPPER else (1 if values[d] > 0 else -1)
            heads = pieces.later_heads if out else pieces.heads
            out += next(t for t, e in heads if e == d and pieces.signs[t] == sign)
            if d == GRIPPER:
                break
            out += pieces.space
            out += [self.ids.digits[int(c)] for c in str(abs(values[d]))]
            out += self._unit_of(d)
            out += pieces.comma
        return out + list(pieces.end)

    def feed(self, state, token: int) -> None:
        state.written.append(token)
        pieces = self.pieces
        if state.phase == "head":
            state.prefix.append(token)
            done = [(tokens, d) for tokens, d in state.heads if list(tokens) == state.prefix]
            if done:
                tokens, state.dimension = done[0]
                state.sign, state.prefix = pieces.signs[tokens], []
                if state.dimension == GRIPPER:
                    state.open = state.sign > 0
                self._enter(state, "end" if state.dimension == GRIPPER else "space")
            return
        if state.phase == "number":
            if token in self.ids.digits:
                state.digits += str(self.ids.digits.index(token))
                return
            state.said = {**state.said, state.dimension: state.sign * int(state.digits)}
            state.at = 1
            state.phase = "unit"
            if state.at == len(self._unit_of(state.dimension)):
                self._enter(state, "comma")
            return
        state.at += 1
        if state.at == len(self._piece(state)):
            following = {"space": "number", "unit": "comma", "comma": "head", "end": "done"}[state.phase]
            if state.phase == "comma":
                state.rank = self.order.index(state.dimension) + 1
                state.heads, state.digits = pieces.later_heads, ""
            self._enter(state, following)

    def limit(self, dimension: int) -> int:
        """The largest number the dimension's phrase may say."""
        return self.limits[dimension] if self.limits is not None else 10**self.max_digits - 1

    def _enter(self, state, phase: str) -> None:
        state.phase, state.at = phase, 0
        if phase == "end" and not self.pieces.end:
            state.phase = "done"

    def _piece(self, state) -> tuple[int, ...] | None:
        pieces = self.pieces
        return {
            "space": pieces.space,
            "unit": self._unit_of(state.dimension),
            "comma": pieces.comma,
            "end": pieces.end,
        }.get(state.phase)

    def max_tokens(self) -> int:
        pieces = self.pieces
        heads = (*pieces.heads, *pieces.later_heads)
        longest = {d: max(len(t) for t, e in heads if e == d) for d in (*self.order, GRIPPER)}
        phrases = sum(
            longest[d]
            + len(pieces.space)
            + min(self.max_digits, len(str(self.limit(d))))
            + len(self._unit_of(d))
            + len(pieces.comma)
            for d in self.order
        )
        return phrases + longest[GRIPPER] + len(pieces.end)

    def _unit_of(self, dimension: int) -> tuple[int, ...]:
        return self.pieces.units[PHRASES[dimension][2]]

    def longest_forced(self) -> int:
        pieces = self.pieces
        heads = max(len(t) for t, _ in (*pieces.heads, *pieces.later_heads))
        units = max(len(u) for u in pieces.units.values())
        return max(heads + len(pieces.space), units + len(pieces.comma), heads + len(pieces.end))

    def vocabulary(self) -> set[int]:
        pieces = self.pieces
        out = {t for tokens, _ in (*pieces.heads, *pieces.later_heads) for t in tokens}
        out |= {*pieces.space, *pieces.comma, *pieces.end, *self.ids.digits}
        return out | {t for unit in pieces.units.values() for t in unit}


def _smallest(dimension: int) -> int:
    """The smallest number a dimension's phrase says (degrees are rounded to tens)."""
    return 10 if PHRASES[dimension][2] == "degrees" else 1


def _samples(order: tuple[int, ...]) -> list[str]:
    """Descriptions that use every phrase first and after a comma, numbers of 1–4 digits, both gripper phrases."""
    out = [gripper_phrase(True), gripper_phrase(False)]
    values = {"cm": (3, 12, 407, 1234), "degrees": (10, 90, 230, 1000)}
    for sign in (1, -1):
        for i, d in enumerate(order):
            for v in values[PHRASES[d][2]]:
                said = phrase(d, sign * v)
                later = [phrase(e, -sign * values[PHRASES[e][2]][0]) for e in order[:i]]
                out.append(", ".join([said, gripper_phrase(sign > 0)]))
                out.append(", ".join([*later, said, gripper_phrase(sign < 0)]))
    return out
