"""Draft lengths that pay for themselves: pass costs by fed width and draft acceptance, measured and kept per model."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
import torch

from clap_lightning.policy.pass_costs import PassCosts, worth_drafting


def costs_of(seconds: dict[int, float]) -> PassCosts:
    costs = PassCosts()
    for width, s in seconds.items():
        costs.record(width, s)
    return costs


def test_costs_are_each_widths_mean_and_a_line_through_them_elsewhere():
    costs = costs_of({1: 0.8, 4: 1.7})
    costs.record(1, 1.0)
    assert costs.estimate(1) == pytest.approx(0.9)
    assert costs.estimate(4) == pytest.approx(1.7)
    assert costs.estimate(7) == pytest.approx(0.9 + (1.7 - 0.9) / 3 * 6)  # extrapolated along the line
    assert costs_of({2: 1.0}).estimate(9) == 1.0  # one width: flat
    # never a falling line: flat at the mean
    assert costs_of({1: 1.0, 3: 0.8}).estimate(6) == pytest.approx(0.9)
    assert PassCosts().estimate(3) is None


def test_a_draft_is_fed_as_far_as_it_pays():
    flat = costs_of({1: 0.02})  # a GPU, or overhead-bound: a longer pass costs the same
    assert worth_drafting(flat, 1, 12, 0.3) == 12
    # steep: each fed token costs a large part of a pass (the shape of Qwen3.5 0.8B's on one CPU thread)
    steep = costs_of({1: 0.8, 2: 0.92, 4: 1.73, 8: 2.87, 13: 4.66})
    assert worth_drafting(steep, 1, 12, 0.1) == 0  # mostly wrong drafts: one pass per token, as generate
    often = worth_drafting(steep, 1, 12, 0.9)
    assert 0 < often < 12
    # the choice maximises the expected tokens per second over every length
    rates = [sum(0.9**i for i in range(d + 1)) / steep.estimate(1 + d) for d in range(13)]
    assert often == int(np.argmax(rates))
    assert worth_drafting(PassCosts(), 2, 5, 0.0) == 5  # nothing measured yet: feed it and measure
    assert worth_drafting(steep, 1, 0, 0.9) == 0


def test_acceptance_counts_kept_prefixes_and_fades():
    costs = PassCosts()
    assert costs.acceptance == 0.5
    for _ in range(50):
        costs.observe(accepted=9, drafted=10)  # nine right, then one wrong
    assert costs.acceptance == pytest.approx(0.9, abs=0.01)
    for _ in range(50):
        costs.observe(accepted=0, drafted=4)
    assert costs.acceptance < 0.2  # the recent drafts count most
    costs.observe(accepted=0, drafted=0)  # nothing drafted: nothing learnt
    model, other = torch.nn.Linear(1, 1), torch.nn.Linear(1, 1)
    assert PassCosts.of(model, 1) is PassCosts.of(model, 1)
    assert PassCosts.of(model, 2) is not PassCosts.of(model, 1)
    assert PassCosts.of(other, 1) is not PassCosts.of(model, 1)


def test_a_decoder_where_drafts_cost_more_than_they_gain_feeds_none_and_writes_the_same_tokens(monkeypatch):
    from tests.policy.test_decoding import _observations, _policy

    fast, slow = _policy("clap"), _policy("clap", fast_decoding=False)
    slow.backbone.model.load_state_dict(fast.backbone.model.state_dict())
    observations = _observations(1, seed=4)
    costs = PassCosts.of(fast.backbone.model, 1)
    for width in range(1, 40):  # each fed token costs a whole pass
        costs.record(width, float(width))
    # this tiny model's own timings are flat: they are not recorded here
    monkeypatch.setattr(PassCosts, "record", lambda self, width, seconds: None)
    costs.hits, costs.misses = 0.01, 100.0  # drafts are wrong
    fast.reset()
    np.testing.assert_array_equal(fast.act(observations), slow.act(observations))
    stats = fast.last_stats
    assert stats.drafted_tokens == 0
    assert stats.forward_passes == stats.generated_tokens - stats.forced_tokens  # one pass per chosen token
    costs.seconds.clear()
    costs.seconds[1] = deque([1.0])  # one width known: a flat line, drafts pay
    fast.act(observations)
    assert fast.last_stats.drafted_tokens > 0
