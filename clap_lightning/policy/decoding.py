"""Constrained greedy decoding with fewer forward passes, token-identical to ``generate`` + ``ActionGrammar``.

Two ways to confirm several tokens per forward pass, both exact for greedy decoding under the grammar:

- forced tokens: where the grammar allows a single token (``</think>`` → the blank line, the space after an
  integer that cannot grow such as ``0``, ``1000`` or ``523``, end of turn after the last integer) no logits are
  needed; the token is appended and fed with the next forward;
- draft and verify: the segments' drafts (``representations/drafts.py``) are fed with the pending tokens in one
  forward pass over the KV cache; the longest draft prefix equal to the grammar-masked argmax is kept, plus the
  model's own next token after it, and the rest is rolled back.

Rolling back uses transformers' own machinery: ``Cache.activate_past_recording`` makes linear-attention
(gated-DeltaNet) layers keep their per-token recurrent states and full conv windows, and ``Cache.crop(-n)``
restores them (what assisted generation does). transformers crops a whole batch by the same count; rows of a
batch accept different counts, so here linear layers are restored per row from the same recorded history, and
attention layers keep rejected entries masked out (``attention_mask`` 0: holes never attended to).

Outside free text a position chooses among the grammar's closed vocabulary (digits, space, literals, end of
turn: 37 ids for CLAP, 12 for VLA-0), so a verification pass that reads no free-text position skips the LM head over the
whole vocabulary (248 k rows at Qwen3.5, 30 % of the 0.8B model's weights) and multiplies the final hidden states
by those ids' rows only (``closed_head``). Whether the model's last hidden state is what its LM head reads is
checked once per model on a prefill (the logits it computed anyway), else the full head is kept.

Identity holds in exact arithmetic; in floating point a multi-token forward may round differently from a
one-token one (different matmul shapes), which can flip a near-tie between two tokens. The tests check identity
on real inputs (``tests/policy/test_decoding.py``) and ``bench`` reports whether both paths wrote the same tokens.

``compile=True`` runs the verification forwards (not the prefill) through ``torch.compile`` (inductor,
``dynamic=True``), compiled once per model and shared by every decoder of it. transformers' past recording
unrolls one recurrent step per fed token in the gated-DeltaNet layers, so each chunk length is its own graph: the
chunk is padded (pad id, attention 0, rolled back like any rejected token) up to one of a few fixed widths
(``COMPILE_WIDTHS``, then the longest chunk), and the cache's tensors are made contiguous after each rollback, so
that only the KV length varies between calls (a dynamic dimension) and a batch size compiles at most
``len(COMPILE_WIDTHS) + 1`` graphs. The prefill (vision tower, prompt of varying length) stays eager. A
``StaticCache`` is not used: transformers 5 builds one for Qwen3.5 (static KV for the attention layers, fixed-size
conv and recurrent states for the DeltaNet layers), but a cache recording its past for rollback reports itself
not compileable (its conv states grow and are reassigned), and its crop moves one length for the whole batch.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch

from clap_lightning.policy.pass_costs import PassCosts, worth_drafting
from clap_lightning.representations.drafts import RowHistory
from clap_lightning.representations.grammar import ActionGrammar
from clap_lightning.representations.segments import Free

# Chunk widths a compiled decoder pads its verification chunks to (longer chunks: to the most a row feeds).
COMPILE_WIDTHS = (2, 4, 8)

_COMPILED_ATTRIBUTE = "_clap_compiled_forward"  # kept on the model: it lives and dies with it
# kept on the model: whether its last hidden state is what its LM head reads (checked once, on a prefill)
_HEAD_CHECK_ATTRIBUTE = "_clap_closed_head_checked"
_NO_POSITIONS = torch.empty(0, dtype=torch.long)  # ``logits_to_keep``: the LM head over no position


def compiled_forward(model: torch.nn.Module) -> Callable:
    """``torch.compile(model.forward, dynamic=True)``, built once per model (compilation itself happens lazily, on
    the first call of each new input signature)."""
    forward = model.__dict__.get(_COMPILED_ATTRIBUTE)
    if forward is None:
        if next(model.parameters()).device.type == "cpu":
            warnings.warn(
                "fast decoding with compile=True on CPU: inductor compiles one graph per chunk width and batch size "
                "on first use (a minute or more each on a small CPU) before calls get faster",
                stacklevel=3,
            )
        forward = torch.compile(model.forward, dynamic=True)
        model.__dict__[_COMPILED_ATTRIBUTE] = forward
    return forward


GREEDY = {
    "strategy": "greedy under the representation's action grammar (the most likely allowed token)",
    "sampling": False,
    "beams": 1,
    "penalties": None,
    "checkpoint_generation_config": (
        "not applied: no repetition penalty, suppressed or banned tokens, minimum length or sampling it ships"
    ),
}
"""How both decoding paths choose tokens, whatever the checkpoint's ``generation_config`` holds (the model card
and the server's ``/info`` state it)."""


def greedy_generate(
    backbone,
    inputs: dict,
    logits_processor,
    max_new_tokens: int,
    eos_token_id: int,
    pad_token_id: int,
    min_new_tokens: int | None = None,
) -> torch.Tensor:
    """``generate`` decoding as ``GREEDY`` says, the reference the fast decoder is token-identical to.

    transformers fills every field a call leaves unset from the model's own ``generation_config`` (Qwen2.5-VL's
    ships ``repetition_penalty: 1.05``), and some fields (suppressed, banned or forced tokens) have no neutral
    value to set, so the call runs with a bare ``GenerationConfig`` in the model's place, restored after it.

    Args:
        backbone: the backbone (``generate`` runs on its transformers model).
        inputs: the model inputs (prompt ids, attention mask, images).
        logits_processor: the grammar (a ``LogitsProcessorList``).
        max_new_tokens: cap on generated tokens per row.
        eos_token_id: the end-of-turn id.
        pad_token_id: the padding id of finished rows.
        min_new_tokens: a minimum length (benchmarks that compare equal lengths), None for none.
    """
    from transformers import GenerationConfig

    config = GenerationConfig(
        do_sample=False,
        num_beams=1,
        max_new_tokens=max_new_tokens,
        min_new_tokens=min_new_tokens,
        eos_token_id=eos_token_id,
        pad_token_id=pad_token_id,
    )
    model = backbone.model
    # a peft wrapper's generate runs on the model it wraps, which reads its own generation_config
    model = model.get_base_model() if hasattr(model, "get_base_model") else model
    shipped, model.generation_config = model.generation_config, GenerationConfig()
    try:
        return backbone.generate(**inputs, generation_config=config, logits_processor=logits_processor)
    finally:
        model.generation_config = shipped


@dataclass
class DecodeStats:
    """Counts of one decoding call (summed over the batch where it says tokens)."""

    forward_passes: int = 0  # model calls, the prefill included
    generated_tokens: int = 0  # tokens written by all rows, end of turn included
    forced_tokens: int = 0  # tokens appended by the grammar without their own logits
    drafted_tokens: int = 0  # draft tokens fed for verification
    accepted_tokens: int = 0  # draft tokens kept
    closed_head_passes: int = 0  # verification passes that computed the closed vocabulary's logits only
    seconds: float = 0.0


class ConstrainedDecoder:
    """Greedy decoding under an ``ActionGrammar`` that confirms several tokens per forward pass.

    Generic over representations: what is forced, what may be drafted and which tokens a position may choose
    between all come from the grammar (the representation's segments).

    Args:
        backbone: the backbone (its transformers model, its decoding cache and how that rolls back).
        grammar: the representation's grammar (reset per call).
        eos: the end-of-turn id.
        pad: the padding id.
        max_new_tokens: cap on generated tokens per row (as ``generate``'s).
        max_draft: most draft tokens fed per row and forward pass (0: forced tokens only). Each row's draft
            length adapts as assisted generation's does: longer after a fully accepted draft, back to just past the
            accepted count otherwise (on CPU every verified token costs a few percent of a forward pass).
        min_draft: shortest adapted draft length.
        forced: append grammar-forced tokens without a forward pass of their own.
        compile: run the verification forward passes through ``torch.compile`` (see the module docstring): the same
            tokens, a compile per new chunk width and batch size (tens of seconds each on CPU), then faster calls.
        cost_aware: feed only as much of each draft as pays for itself (``pass_costs.worth_drafting``): the
            seconds of a pass by fed width and the drafts' acceptance, both measured on this model's own passes
            and kept for its lifetime. Where a fed token costs nearly a pass (a CPU at real size) and drafts are
            mostly wrong, that is none: one pass per chosen token, as ``generate``, with the forced tokens fed
            along. False feeds every draft the adaptive length allows.
        closed_head: in passes that read no free-text position, compute the logits of the grammar's closed
            vocabulary only, from the model's last hidden state (module docstring); used where the model's output
            embedding is a plain linear layer whose input that state is (checked once per model).
    """

    def __init__(
        self,
        backbone,
        grammar: ActionGrammar,
        eos: int,
        pad: int,
        max_new_tokens: int,
        max_draft: int = 12,
        min_draft: int = 2,
        forced: bool = True,
        compile: bool = False,
        cost_aware: bool = True,
        closed_head: bool = True,
    ) -> None:
        self.backbone, self.model = backbone, backbone.model
        self.cost_aware, self.closed_head = cost_aware, closed_head
        self.grammar, self.eos, self.pad = grammar, eos, pad
        self.compile = compile
        self._forward = compiled_forward(self.model) if compile else self.model
        self.max_new_tokens, self.max_draft, self.forced = max_new_tokens, max_draft, forced
        self.min_draft = min(min_draft, max_draft)
        # Every id a position outside free text may choose between (digits, space, literals, end of turn), sorted
        # so that a tie breaks towards the lower id exactly as argmax over the full masked vocabulary does.
        self.closed_ids = sorted(grammar.vocabulary())
        self._column = {t: i for i, t in enumerate(self.closed_ids)}
        self._closed_index = torch.tensor(self.closed_ids, dtype=torch.long)
        # The most tokens one row feeds per pass: a chosen token, the run the grammar forces after it, drafts.
        self.feed_limit = max_draft + grammar.longest_literal() + 3
        self.stats = DecodeStats()

    # -- the loop ---------------------------------------------------------------------------------------
    @torch.no_grad()
    def decode(
        self, inputs: dict[str, torch.Tensor], references: list[list[int] | None] | None = None
    ) -> list[list[int]]:
        """Generated ids per row (up to and including end of turn) for left-padded prompt inputs.

        Args:
            inputs: processor outputs, left-padded (``input_ids``, ``attention_mask``, vision tensors).
            references: per row, ids generated for the previous observation of the same stream (drafts), or None.
        """
        start = time.perf_counter()
        stats = self.stats = DecodeStats()
        input_ids, attention = inputs["input_ids"], inputs["attention_mask"]
        batch = input_ids.shape[0]
        device = input_ids.device
        rows = self._start_rows(input_ids, attention, references)

        cache = self.backbone.decoding_cache()
        positions = self._prompt_positions(inputs)
        logits, closed_rows = self._prefill(inputs, positions, cache)
        self.backbone.start_recording(cache, self.feed_limit)
        next_position = positions[..., -1] + 1  # (B,) or (planes, B)

        choices = self._choose(logits[:, -1:], None, [[(0, self.grammar.allowed(b))] for b in range(batch)])
        done = [False] * batch
        self._draft_length = [
            self.max_draft if r.reference else min(self.max_draft, max(self.min_draft, 4)) for r in rows
        ]
        pending = [self._commit(b, rows[b], choices[b][0], done) for b in range(batch)]
        costs = PassCosts.of(self.model, batch) if self.cost_aware else None
        while not all(done):
            feeds, drafts, length = self._plan_feeds(rows, pending, done, costs)
            ids, fresh = self._chunk_inputs(feeds, length, attention.dtype)
            attention = torch.cat([attention, fresh.to(device)], dim=1)
            reads = self._reads(pending, drafts, feeds)
            closed_only = closed_rows is not None and not any(
                isinstance(s, Free) for row in reads for _, s in row
            )
            tick = time.perf_counter()
            logits, closed = self._verify(
                ids.to(device),
                attention,
                next_position[..., None] + torch.arange(length, device=device),
                cache,
                closed_rows if closed_only else None,
            )
            choices = self._choose(logits, closed, reads)
            if costs is not None:  # the choices read the logits on the host: the pass has finished
                costs.record(length, time.perf_counter() - tick)
            kept = [0] * batch
            pending_next: list[list[int]] = [[] for _ in range(batch)]
            for b in range(batch):
                if feeds[b]:
                    accepted, pending_next[b] = self._accept(b, rows[b], drafts[b], choices[b], done, costs)
                    kept[b] = len(pending[b]) + accepted
            pending = pending_next
            attention = self._roll_back(cache, attention, [length - k for k in kept])
            next_position = next_position + torch.tensor(kept, device=device)
        stats.generated_tokens = sum(len(r.tokens) for r in rows)
        stats.seconds = time.perf_counter() - start
        return [r.tokens for r in rows]

    # -- the loop's steps -------------------------------------------------------------------------------
    def _start_rows(
        self, input_ids: torch.Tensor, attention: torch.Tensor, references: list[list[int] | None] | None
    ) -> list[RowHistory]:
        """Start the grammar on the batch and each row's history: its prompt, its reference and the grammar
        states along that reference."""
        batch = input_ids.shape[0]
        self.grammar.start(batch)
        references = references if references is not None else [None] * batch
        if len(references) != batch:
            raise ValueError(f"references: {len(references)} entries for a batch of {batch}")
        return [
            RowHistory(
                prompt=input_ids[b][attention[b].bool()].tolist(),
                reference=list(ref) if ref else None,
                reference_states=self.grammar.walk(list(ref)) if ref else None,
            )
            for b, ref in enumerate(references)
        ]

    def _prefill(
        self, inputs: dict[str, torch.Tensor], positions: torch.Tensor, cache
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor | None] | None]:
        """The prompt's forward pass (eager, its last position's logits) and this call's rows of the closed
        vocabulary in the LM head (weight, bias), or None where the full head is kept.

        The first prefill of a model also checks that its last hidden state is what its head reads."""
        head = self._head()
        check = head is not None and _HEAD_CHECK_ATTRIBUTE not in self.model.__dict__
        out = self.model(
            **inputs,
            position_ids=positions,
            cache=cache,
            use_cache=True,
            logits_to_keep=1,
            **({"output_hidden_states": True} if check else {}),
        )
        self.stats.forward_passes += 1
        if check:
            self.model.__dict__[_HEAD_CHECK_ATTRIBUTE] = _feeds_head(
                head, out.hidden_states[-1][:, -1:], out.logits
            )
        if head is None or not self.model.__dict__[_HEAD_CHECK_ATTRIBUTE]:
            return out.logits, None
        # read per call: the weights may change between calls (e.g. in training)
        weight = head.weight[self._closed_index.to(head.weight.device)]
        bias = None if head.bias is None else head.bias[self._closed_index.to(head.bias.device)]
        return out.logits, (weight, bias)

    def _plan_feeds(
        self, rows: list[RowHistory], pending: list[list[int]], done: list[bool], costs: PassCosts | None
    ) -> tuple[list[list[int]], list[list[int]], int]:
        """What each row feeds the next pass (its pending tokens, then its draft, cut to what pays for itself
        and to the feed limit), the drafts kept in it, and the chunk width (a compile width when compiled)."""
        batch = len(rows)
        drafts = [[] if done[b] else self._draft(b, rows[b]) for b in range(batch)]
        if costs is not None:
            drafts = [
                d[: worth_drafting(costs, len(pending[b]), len(d), costs.acceptance)]
                for b, d in enumerate(drafts)
            ]
        feeds = [pending[b] + drafts[b] for b in range(batch)]
        length = min(max(len(f) for f in feeds), self.feed_limit)
        feeds = [f[:length] for f in feeds]
        drafts = [feeds[b][len(pending[b]) :] for b in range(batch)]
        if self.compile:  # a few fixed widths: the padding is rolled back as rejected tokens
            length = next(
                (w for w in COMPILE_WIDTHS if w >= length and w <= self.feed_limit), self.feed_limit
            )
        return feeds, drafts, length

    def _chunk_inputs(
        self, feeds: list[list[int]], length: int, dtype: torch.dtype
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The pass's input ids (each row's feed, then padding) and their attention columns (1 where fed)."""
        ids = torch.full((len(feeds), length), self.pad, dtype=torch.long)
        fresh = torch.zeros((len(feeds), length), dtype=dtype)
        for b, feed in enumerate(feeds):
            ids[b, : len(feed)] = torch.tensor(feed, dtype=torch.long)
            fresh[b, : len(feed)] = 1
        return ids, fresh

    def _reads(self, pending: list[list[int]], drafts: list[list[int]], feeds: list[list[int]]) -> list[list]:
        """Per row, the (chunk position, allowed tokens) pairs the pass is read at: the last pending token's
        (it predicts the first draft token) and each draft token's, with the grammar's allowed set there (the
        drafts walked on a copy of the grammar state); none for a row that feeds nothing."""
        reads = []
        for b in range(len(feeds)):
            positions = [len(pending[b]) - 1 + j for j in range(len(drafts[b]) + 1)] if feeds[b] else []
            states = self._states_along(b, drafts[b]) if feeds[b] else []
            reads.append([(r, s) for r, s in zip(positions, states, strict=False)])
        return reads

    def _verify(
        self,
        ids: torch.Tensor,
        attention: torch.Tensor,
        position_ids: torch.Tensor,
        cache,
        closed_rows: tuple[torch.Tensor, torch.Tensor | None] | None,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """One verification pass over the chunk: the full logits, or with ``closed_rows`` the closed
        vocabulary's logits only (the LM head skipped, its rows applied to the last hidden state)."""
        out = self._forward(
            input_ids=ids,
            attention_mask=attention,
            position_ids=position_ids,
            cache=cache,
            use_cache=True,
            **(
                {"logits_to_keep": _NO_POSITIONS.to(ids.device), "output_hidden_states": True}
                if closed_rows is not None
                else {}
            ),
        )
        self.stats.forward_passes += 1
        if closed_rows is None:
            return out.logits, None
        self.stats.closed_head_passes += 1
        return None, torch.nn.functional.linear(out.hidden_states[-1], *closed_rows)

    def _accept(
        self,
        b: int,
        row: RowHistory,
        draft: list[int],
        choices: list[int],
        done: list[bool],
        costs: PassCosts | None,
    ) -> tuple[int, list[int]]:
        """Keep the longest draft prefix the model's choices agree with, commit the model's own token after it
        and adapt the row's draft length. Returns the accepted count and the tokens the next pass feeds."""
        self.stats.drafted_tokens += len(draft)
        accepted, pending = 0, []
        for j, choice in enumerate(choices):
            if j < len(draft) and choice == draft[j] and not done[b]:
                self._commit(b, row, choice, done, chain=False)
                self.stats.accepted_tokens += 1
                accepted += 1
                continue
            if not done[b]:
                pending = self._commit(b, row, choice, done)
            break
        if draft:
            if costs is not None:
                costs.observe(accepted, len(draft))
            grown = self._draft_length[b] + 2 if accepted == len(draft) else accepted + 1
            self._draft_length[b] = min(self.max_draft, max(self.min_draft, grown))
        return accepted, pending

    def _roll_back(self, cache, attention: torch.Tensor, rejected: list[int]) -> torch.Tensor:
        """Drop each row's rejected tokens from the cache; returns the attention mask to go on with.

        The attention layers drop the last ``min(rejected)`` entries of every row; a row's further rejected
        entries stay in the cache as holes, masked out."""
        # compiled: strides are guarded, so views left by crops would recompile
        self.backbone.rollback(cache, rejected, contiguous=self.compile)
        low = min(rejected)
        attention = attention[:, : attention.shape[1] - low].clone()
        for b, r in enumerate(rejected):
            if r > low:
                attention[b, attention.shape[1] - (r - low) :] = 0
        return attention

    # -- pieces -----------------------------------------------------------------------------------------
    def _prompt_positions(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The prompt's position ids exactly as ``generate`` builds them (M-RoPE planes included)."""
        prepare = getattr(self.model, "_prepare_position_ids_for_generation", None)
        kwargs = {k: v for k, v in inputs.items()}
        if prepare is not None:
            return prepare(inputs["input_ids"], kwargs)
        mask = inputs["attention_mask"].long()
        return (mask.cumsum(-1) - 1).masked_fill(mask == 0, 0)

    def _commit(self, b: int, row: RowHistory, token: int, done: list[bool], chain: bool = True) -> list[int]:
        """Append a chosen token to a row; with ``chain``, also the tokens the grammar forces after it.

        Returns the tokens the next forward pass must feed (the token and its forced chain; none after the end).
        """
        fed = []
        for _ in range(self.max_new_tokens):
            self.grammar.advance(b, token)
            row.tokens.append(token)
            if token == self.eos or len(row.tokens) >= self.max_new_tokens:
                done[b] = True
                return []
            fed.append(token)
            allowed = self.grammar.allowed(b)
            if not (chain and self.forced and isinstance(allowed, list) and len(allowed) == 1):
                break
            token = allowed[0]
            self.stats.forced_tokens += 1
        return fed

    def _draft(self, b: int, row: RowHistory) -> list[int]:
        budget = min(self._draft_length[b], self.max_new_tokens - len(row.tokens) - 1)
        return self.grammar.draft(b, row, budget) if budget > 0 else []

    def _states_along(self, b: int, draft: list[int]) -> list:
        """The allowed sets at the row's current state and after each draft prefix (len(draft) + 1 of them)."""
        probe = self.grammar.probe(b)
        sets = [probe.allowed(0)]
        for token in draft:
            probe.advance(0, token)
            sets.append(probe.allowed(0) if token != self.eos else [self.eos])
        return sets

    def _head(self) -> torch.nn.Linear | None:
        """The model's output embedding where the closed head may stand in for it (a plain linear layer)."""
        if not self.closed_head:
            return None
        get = getattr(self.model, "get_output_embeddings", None)
        head = get() if get is not None else None
        return head if type(head) is torch.nn.Linear else None

    def _choose(
        self, logits: torch.Tensor | None, closed: torch.Tensor | None, reads: list[list]
    ) -> list[list[int]]:
        """Grammar-masked argmax at the requested (position, allowed) pairs of each row.

        A single allowed token needs no logits; a list is chosen among the grammar's closed vocabulary, whose
        logits (``closed``, or the full ``logits``' columns) leave the device once per pass; ``Free`` (a text span)
        is the argmax of the full logits without its banned ids.
        """
        closed = (closed if closed is not None else logits[..., self.closed_ids]).float().cpu()
        free_best: dict[tuple[int, ...], list] = {}
        out: list[list[int]] = []
        for b, row_reads in enumerate(reads):
            chosen = []
            for position, allowed in row_reads:
                if isinstance(allowed, Free):
                    if allowed.banned not in free_best:
                        free = logits.clone()
                        free[..., list(allowed.banned)] = float("-inf")
                        free_best[allowed.banned] = free.argmax(-1).tolist()
                    chosen.append(free_best[allowed.banned][b][position])
                elif len(allowed) == 1:
                    chosen.append(allowed[0])
                else:
                    columns = sorted(self._column[t] for t in allowed)
                    best = int(closed[b, position, columns].argmax())
                    chosen.append(self.closed_ids[columns[best]])
            out.append(chosen)
        return out


def _feeds_head(head: torch.nn.Linear, hidden: torch.Tensor, logits: torch.Tensor) -> bool:
    """Whether ``head(hidden)`` gives ``logits``: the last hidden state is what the LM head reads (some models scale
    or soft-cap logits after it, or report a state before the final norm)."""
    if hidden.shape[:-1] != logits.shape[:-1]:
        return False
    mine = torch.nn.functional.linear(hidden, head.weight, head.bias).float()
    return bool(
        torch.allclose(mine, logits.float(), rtol=1e-3, atol=1e-3 * float(logits.float().abs().max()) + 1e-5)
    )
