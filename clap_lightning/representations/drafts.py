"""Draft tokens for draft-and-verify decoding: what the next tokens probably are, cheaply, without the model.

Drafts only decide how many tokens one forward pass can confirm; the verifier keeps exactly the tokens that
constrained greedy decoding would have chosen, so a bad draft costs nothing but the verification slots.

Each segment drafts its own span (``Segment.draft``) with these helpers:
- integers (``Integers``): the next integers predicted from the chunk written so far (the same dimension one
  step earlier, constant or extrapolated linearly or quadratically: robot actions are smooth), from a reference chunk (the
  previous query of the same observation stream, at the step shift that fits best) or, for the first step, from
  what the text before the integers states (``Segment.implied``: CLAP's description gives each dimension's sum
  over the chunk, so its mean step); the integer being written is completed to the nearest value with its
  digits so far;
- text (``TextSpan``, e.g. the ``<think>`` span): prompt lookup, the continuation of the last n-gram found in
  the reference, the row's own output or the prompt.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from clap_lightning.representations.tokens import TokenIds


@dataclass
class RowHistory:
    """What one row has written so far, as the drafters need it."""

    tokens: list[int] = field(default_factory=list)
    prompt: list[int] = field(default_factory=list)  # prompt ids (prompt lookup)
    reference: list[int] | None = None  # the previous query's generated ids for this stream
    reference_states: list | None = None  # each grammar segment's final state over ``reference``
    implied: list[float | None] | None = None  # per action dimension, what the row's earlier segments state
    chunk: list[int] | None = None  # the integers of the whole chunk, once an earlier segment wrote them


def written(value: int, width: int | None = None) -> str:
    """An integer as the numeric tail writes it: zero-padded to ``width`` digits, or without leading zeros."""
    return str(value).zfill(width) if width is not None else str(value)


class IntegerDrafter:
    """Predicts the rest of the numeric tail and writes it as digit and space tokens.

    Args:
        ids: the digit, space and end-of-turn ids.
        num_integers: integers per chunk (horizon × action dim).
        action_dim: integers per action step (the period of the sequence).
        num_bins: largest integer K.
        width: digits of every integer, zero-padded (None: no leading zeros).
    """

    def __init__(
        self, ids: TokenIds, num_integers: int, action_dim: int, num_bins: int, width: int | None = None
    ) -> None:
        self.ids, self.num_integers, self.action_dim, self.num_bins = ids, num_integers, action_dim, num_bins
        self.width = width

    def predict(
        self,
        done: list[int],
        reference: list[int] | None,
        count: int,
        implied: list[float | None] | None = None,
    ) -> list[float] | None:
        """Predicted values of the next ``count`` integers (the current one first), or None without a basis.

        ``done`` are the integers written so far, ``reference`` the previous query's integers (or None),
        ``implied`` what the text before the integers states per action dimension (CLAP's description: each
        dimension's mean over the chunk), the first step's values where nothing else predicts them.
        """
        d = self.action_dim
        k = len(done)
        sources = []
        if k >= d:
            sources.append(("constant", None))
            if k >= 2 * d:
                sources.append(("linear", None))
            if k >= 3 * d:
                sources.append(("quadratic", None))
        ref = reference or []
        if ref:
            steps = self.num_integers // d
            sources += [("reference", s) for s in range(steps)]
        if implied is not None and len(implied) == d:
            sources.append(("implied", None))
        if not sources:
            return None
        # Before any integer is known: the previous query at the same step, else the text's statement.
        untried = {("reference", 0): 0.5, ("implied", None): 0.75}
        best, best_error = None, float("inf")
        for source in sources:
            known = [
                (self._value(source, done, j, ref, implied), done[j]) for j in range(max(0, k - 2 * d), k)
            ]
            errors = [abs(p - v) for p, v in known if p is not None]
            error = sum(errors) / len(errors) if errors else untried.get(source, 1.0)
            if error < best_error:
                best, best_error = source, error
        values = list(done)
        out = []
        for j in range(k, min(k + count, self.num_integers)):
            value = self._value(best, values, j, ref, implied)
            if value is None:
                break
            values.append(value)
            out.append(value)
        return out

    def _value(
        self, source: tuple, values: list, j: int, ref: list[int], implied: list[float | None] | None = None
    ) -> float | None:
        kind, shift = source
        d = self.action_dim
        if kind == "implied":
            if j < d:  # the first step: the stated mean; later steps hold the step before (smooth actions)
                return implied[j]
            kind = "constant"
        if kind == "reference":
            index = j + shift * d
            if index < len(ref):
                return ref[index]
            kind = "constant"  # past the reference's end: hold its last step
        if kind == "constant":
            return values[j - d] if j >= d else None
        if j < 2 * d:
            return values[j - d] if j >= d else None
        if kind == "quadratic" and j >= 3 * d:  # the step-to-step change changing at a constant rate
            return min(max(3 * values[j - d] - 3 * values[j - 2 * d] + values[j - 3 * d], 0), self.num_bins)
        return min(max(2 * values[j - d] - values[j - 2 * d], 0), self.num_bins)

    def draft(
        self,
        done: list[int],
        reference: list[int] | None,
        current: str,
        limit: int,
        implied: list[float | None] | None = None,
    ) -> list[int]:
        """Tokens completing the current integer (digits so far ``current``) and the ones after it, up to the
        last integer's last digit (what follows it is the next segment's); ``implied`` as in ``predict``."""
        if limit <= 0:
            return []
        predicted = self.predict(done, reference, count=limit // 2 + 2, implied=implied)
        if not predicted:
            return []
        tokens: list[int] = []
        k = len(done)
        for offset, value in enumerate(predicted):
            if offset == 0:
                text = self._complete(current, value)
                if text is None:
                    return []
                text = text[len(current) :]
            else:
                text = written(int(round(value)), self.width)
            tokens += [self.ids.digits[int(c)] for c in text]
            if k + offset + 1 == self.num_integers:
                break
            tokens.append(self.ids.space)
            if len(tokens) >= limit:
                break
        return tokens[:limit]

    def _complete(self, current: str, value: float) -> str | None:
        """The integer in 0..K nearest ``value`` whose written digits start with ``current``."""
        target = int(round(min(max(value, 0), self.num_bins)))
        if not current:
            return written(target, self.width)
        if self.width is not None:
            pad = self.width - len(current)
            lo, hi = int(current + "0" * pad), min(int(current + "9" * pad), self.num_bins)
            return None if lo > hi else written(min(max(target, lo), hi), self.width)
        if current == "0":
            return "0"
        best = None
        for length in range(len(current), len(str(self.num_bins)) + 1):
            pad = length - len(current)
            lo, hi = int(current + "0" * pad), min(int(current + "9" * pad), self.num_bins)
            if lo > hi:
                continue
            candidate = min(max(target, lo), hi)
            if best is None or abs(candidate - target) < abs(best - target):
                best = candidate
        return None if best is None else str(best)


def lookup_draft(sequences: list[list[int]], tail: list[int], limit: int, max_ngram: int = 3) -> list[int]:
    """Prompt lookup: the tokens after the latest earlier occurrence of the longest suffix n-gram of ``tail``.

    ``sequences`` are searched in order (the first one holding a match wins); ``tail`` itself is one of them
    when the row's own text should be searched (its final n-gram is then skipped).
    """
    if limit <= 0 or not tail:
        return []
    for n in range(min(max_ngram, len(tail)), 0, -1):
        gram = tail[-n:]
        for sequence in sequences:
            end = len(sequence) - (n if sequence is tail else 0)
            for start in range(end - n, -1, -1):
                if sequence[start : start + n] == gram:
                    follow = sequence[start + n : start + n + limit]
                    if follow:
                        return list(follow)
    return []
