"""A representation's segments as one token-level state machine, usable as a transformers logits processor.

The grammar walks the segments in order: a row may continue its current segment or, once that can end, start
the next (whose first tokens win where both would accept a token: ``</think>`` closes a free span). The end of
turn follows the last segment. Malformed output cannot be produced under it; the fast decoder asks it what is
forced and for drafts.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import torch

from clap_lightning.representations.drafts import RowHistory
from clap_lightning.representations.segments import EndOfTurn, Free, Segment
from clap_lightning.representations.tokens import TokenIds


def bind_segments(segments: list[Segment], tokenizer, ids: TokenIds) -> list[Segment]:
    """The segments with their token ids, the end of turn appended."""
    if not segments:
        raise ValueError("a representation needs at least one segment")
    return [s.bind(tokenizer, ids) for s in [*segments, EndOfTurn()]]


@dataclass
class _Row:
    index: int  # the current segment
    states: list  # one state per segment
    done: bool = False


def _copied(row: _Row) -> _Row:
    """A copy of a row to try tokens on: its current and later segments' states copied; the finished ones
    before them are shared (the machine never writes a segment's state again once it has left it)."""
    return _Row(row.index, row.states[: row.index] + copy.deepcopy(row.states[row.index :]), row.done)


def _union(a: list[int] | Free, b: list[int] | Free) -> list[int] | Free:
    if isinstance(a, Free) and isinstance(b, Free):
        return Free(tuple(t for t in a.banned if t in b.banned))
    if isinstance(a, Free) or isinstance(b, Free):
        free, tokens = (a, b) if isinstance(a, Free) else (b, a)
        return Free(tuple(t for t in free.banned if t not in tokens))
    return a + [t for t in b if t not in a]


class ActionGrammar:
    """Per-row grammar state for a batch of generations.

    Args:
        segments: bound segments ending with the end of turn (``bind_segments``).
        ids: the tokenizer's ids (end of turn).
    """

    def __init__(self, segments: list[Segment], ids: TokenIds) -> None:
        if not segments or not isinstance(segments[-1], EndOfTurn):
            raise ValueError("the grammar's segments must end with EndOfTurn (see bind_segments)")
        self.segments, self.ids = list(segments), ids
        self.rows: list[_Row] = []
        self._prompt_length: int | None = None
        fresh = [s.start() for s in self.segments]
        # what each segment accepts first and whether it may be empty (asked at every token)
        self._first = [s.options(f) for s, f in zip(self.segments, fresh, strict=True)]
        self._may_be_empty = [s.can_end(f) for s, f in zip(self.segments, fresh, strict=True)]

    # -- rows -------------------------------------------------------------------------------------------
    def _fresh(self) -> _Row:
        return _Row(0, [s.start() for s in self.segments])

    def start(self, batch_size: int) -> None:
        """Reset for a new batch of generations."""
        self.rows = [self._fresh() for _ in range(batch_size)]

    def probe(self, row: int | None = None) -> ActionGrammar:
        """A one-row grammar holding a copy of ``row``'s state (a fresh row for None), to try tokens on."""
        probe = copy.copy(self)
        probe._prompt_length = None
        probe.rows = [self._fresh() if row is None else _copied(self.rows[row])]
        return probe

    def walk(self, tokens: list[int]) -> list:
        """Each segment's state after a fresh row reads ``tokens`` (for drafts from a previous output)."""
        probe = self.probe()
        for token in tokens:
            if probe.rows[0].done:
                break
            probe.advance(0, token)
        return probe.rows[0].states

    # -- the machine ------------------------------------------------------------------------------------
    def allowed(self, row: int) -> list[int] | Free:
        """What may come next for a row: a list of token ids, or ``Free`` (any token but the banned ones)."""
        state = self.rows[row]
        if state.done:
            return [self.ids.eos]  # finished rows are padded
        i = state.index
        segment, segment_state = self.segments[i], state.states[i]
        allowed = segment.options(segment_state)
        if not segment.can_end(segment_state):
            return allowed
        for j in range(i + 1, len(self.segments)):
            allowed = _union(allowed, self._first[j])
            if not self._may_be_empty[j]:
                break
        return allowed

    def advance(self, row: int, token: int) -> None:
        """Move a row past one generated token (a token outside the grammar ends the row)."""
        state = self.rows[row]
        while not state.done:
            i = state.index
            segment, segment_state = self.segments[i], state.states[i]
            if segment.can_end(segment_state) and self._starts(i + 1, token):
                self._leave(state)
                continue
            options = segment.options(segment_state)
            if (token not in options.banned) if isinstance(options, Free) else (token in options):
                segment.feed(segment_state, token)
                break
            if segment.can_end(segment_state):
                self._leave(state)
                continue
            state.done = True
            return
        # a complete segment with nothing more to write hands over at once
        while not state.done:
            segment, segment_state = self.segments[state.index], state.states[state.index]
            if not (segment.can_end(segment_state) and segment.options(segment_state) == []):
                break
            self._leave(state)

    def _starts(self, i: int, token: int) -> bool:
        if i >= len(self.segments):
            return False
        options = self._first[i]
        return not isinstance(options, Free) and token in options

    def _leave(self, state: _Row) -> None:
        finish = getattr(self.segments[state.index], "finish", None)
        if finish is not None:
            finish(state.states[state.index])
        state.index += 1
        state.done = state.index == len(self.segments)

    # -- what the decoder asks --------------------------------------------------------------------------
    def max_tokens(self) -> int:
        """The most tokens a row can write, end of turn included."""
        return sum(s.max_tokens() for s in self.segments)

    def vocabulary(self) -> set[int]:
        """Every id the grammar can allow outside free text."""
        return set().union(*(s.vocabulary() for s in self.segments))

    def longest_literal(self) -> int:
        """The longest run of tokens the grammar can force in a row after a chosen token."""
        # a forced run may cross segments (a span's forced end, then a literal): their sum bounds it
        return sum(s.longest_forced() for s in self.segments) + 1

    def draft(self, row: int, history: RowHistory, budget: int) -> list[int]:
        """The row's likely next tokens (at most ``budget``), each segment drafting its own part, all valid."""
        probe = self.probe(row)
        state = probe.rows[0]
        out: list[int] = []
        while len(out) < budget and not state.done:
            i = state.index
            reference = history.reference_states[i] if history.reference_states else None
            # what the finished segments before this one state about it (the latest that says anything)
            earlier = list(zip(self.segments[:i][::-1], state.states[:i][::-1], strict=True))
            implied = next((v for s, st in earlier if (v := s.implied(st))), None)
            chunk = next((v for s, st in earlier if (v := s.stated_chunk(st))), None)
            seen = dataclasses.replace(history, tokens=history.tokens + out, implied=implied, chunk=chunk)
            proposal = self.segments[i].draft(state.states[i], reference, seen, budget - len(out))
            taken = 0
            for token in proposal[: budget - len(out)]:
                allowed = probe.allowed(0)
                ok = (token not in allowed.banned) if isinstance(allowed, Free) else (token in allowed)
                if not ok:
                    break
                out.append(token)
                taken += 1
                probe.advance(0, token)
                if token == self.ids.eos:
                    return out
            if taken < len(proposal) or taken == 0:
                break
        return out

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        """The logits-processor hook: advance on the last token, then mask what the grammar forbids."""
        if self._prompt_length is None or len(self.rows) != input_ids.shape[0]:
            self._prompt_length = input_ids.shape[1]
            self.start(input_ids.shape[0])
        else:
            last = input_ids[:, -1].tolist()
            for row, token in enumerate(last):
                self.advance(row, token)
        masked = torch.full_like(scores, float("-inf"))
        for row in range(scores.shape[0]):
            allowed = self.allowed(row)
            if isinstance(allowed, Free):
                masked[row] = scores[row]
                if allowed.banned:
                    masked[row, list(allowed.banned)] = float("-inf")
            else:
                index = torch.tensor(allowed, device=scores.device)
                masked[row, index] = scores[row, index]
        return masked
