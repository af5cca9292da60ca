"""``compile=True`` fast decoding: padded fixed-width verification chunks, the same tokens as the eager fast path."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from clap_lightning.policy import decoding
from tests.policy.test_decoding import _observations, _policy


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class _Widths:
    """An eager stand-in for the compiled forward that records the chunk widths it is fed."""

    def __init__(self, model):
        self.model, self.widths = model, []

    def __call__(self, **kwargs):
        self.widths.append(kwargs["input_ids"].shape[1])
        return self.model(**kwargs)


@pytest.mark.parametrize("representation", ["vla0", "clap"])
def test_compile_path_pads_to_fixed_widths_and_keeps_tokens(representation, monkeypatch):
    """The compile path's own logic (padding to ``COMPILE_WIDTHS``, contiguous cache after rollback), run eagerly."""
    spies = []

    def spy(model):
        spies.append(_Widths(model))
        return spies[-1]

    monkeypatch.setattr(decoding, "compiled_forward", spy)
    eager, padded = _policy(representation), _policy(representation, compile=True)
    padded.backbone = eager.backbone  # the same weights
    observations = _observations(3)
    for rows in ([observations[0]], observations):
        inputs = eager.prompt_inputs(rows)
        reference = eager.generate_tokens(inputs, fast=True)
        assert padded.generate_tokens(inputs, fast=True) == reference
        # Drafts from other observations: rows reject different counts (per-row rollback + holes).
        other = eager.generate_tokens(eager.prompt_inputs(observations[::-1][: len(rows)]), fast=True)
        assert padded.generate_tokens(inputs, references=other, fast=True) == reference
    keep = eager.max_draft + eager.grammar().longest_literal() + 3
    widths = {w for s in spies for w in s.widths}
    assert widths <= {*decoding.COMPILE_WIDTHS, keep}, widths


@pytest.mark.slow
def test_torch_compile_decodes_the_same_tokens(clap_checkpoint, monkeypatch):
    """Real ``torch.compile`` (inductor on CPU) against the eager fast path on a trained checkpoint's stream.

    One graph, as small as the path allows (one draft token, no grammar-forced tokens fed, so every chunk is one
    pending token and at most one draft, padded to width 2: compiling is the test's cost, and a wider chunk costs
    more): the KV length grows every pass and must not recompile. Forced tokens and wider
    chunks go through the same padding code, run eagerly in the test above.
    """
    import functools

    from torch._dynamo.utils import counters

    from clap_lightning.policy import Policy
    from clap_lightning.policy import model as policy_module
    from tests.inference_helpers import stream_observations

    checkpoint = clap_checkpoint
    folder = Path(checkpoint).parent
    monkeypatch.setattr(decoding, "COMPILE_WIDTHS", (2,))
    unforced = functools.partial(decoding.ConstrainedDecoder, forced=False)
    monkeypatch.setattr(policy_module, "ConstrainedDecoder", unforced)
    torch._dynamo.reset()
    counters.clear()
    try:
        eager = Policy.from_checkpoint(checkpoint, max_draft=1)
        compiled = Policy.from_checkpoint(checkpoint, max_draft=1, compile=True)
        observations = stream_observations(folder / "data", 0, range(4))
        for policy in (eager, compiled):
            policy.reset()
        expected = [eager.act_with_details([o])[2] for o in observations]
        got = [compiled.act_with_details([o])[2] for o in observations]
        assert got == expected
        assert eager._last_tokens == compiled._last_tokens
        stats = compiled.last_stats
        assert (
            stats.accepted_tokens > 0 and stats.forced_tokens == 0
        )  # stream drafts verified in compiled chunks
        assert counters["stats"]["unique_graphs"] == 1
    finally:
        torch._dynamo.reset()
