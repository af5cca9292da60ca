"""Fast constrained decoding: never malformed, token-identical to generate + grammar, fewer forward passes."""

from __future__ import annotations

import numpy as np
import pytest

from clap_lightning.observation import Observation
from clap_lightning.representations.drafts import IntegerDrafter, lookup_draft


def _policy(representation: str, architecture: str = "qwen3_5", **options):
    from backbones import TinyBackbone
    from clap_lightning.actions import ActionStats
    from clap_lightning.data.datamodule import DataMetadata
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.policy import Policy
    from clap_lightning.representations import (
        ClapRepresentation,
        ClapSuffixRepresentation,
        Vla0Representation,
    )
    from clap_lightning.template import ActionUnits

    rep = {
        "clap": ClapRepresentation,
        "clap_free": lambda: ClapRepresentation(max_think_tokens=12, think_grammar=False),
        "clap_fixed_width": lambda: ClapRepresentation(fixed_width=True),
        "clap_suffix": lambda: ClapSuffixRepresentation(max_description_tokens=12),
        "vla0": Vla0Representation,
    }[representation]()
    metadata = DataMetadata(
        ActionStats((-1.0,) * 7, (1.0,) * 7), ActionUnits(), ImagePreprocessing(image_size=64)
    )
    backbone = TinyBackbone(architecture=architecture)
    backbone.eval()
    return Policy(backbone, rep, metadata, **options)


def _observations(count: int, seed: int = 0) -> list[Observation]:
    rng = np.random.default_rng(seed)
    frame = lambda: rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)  # noqa: E731
    return [Observation(frame(), frame(), f"put bowl {i} on the plate") for i in range(count)]


@pytest.fixture(scope="module", params=["vla0", "clap", "clap_free", "clap_suffix", "clap_fixed_width"])
def policy(request):
    return _policy(request.param)


def test_fast_path_is_token_identical_single_and_batch(policy):
    _check_token_identity(policy)


@pytest.mark.parametrize("architecture", ["qwen2_5_vl", "qwen3_vl"])
@pytest.mark.parametrize("representation", ["vla0", "clap_suffix"])
def test_other_architecture_families_decode_through_the_backbone_contract(architecture, representation):
    """Pure-attention families (no gated DeltaNet): the same decoder, cache and rollback, through the backbone."""
    policy = _policy(representation, architecture)
    classes = {
        "qwen2_5_vl": "Qwen2_5_VLForConditionalGeneration",
        "qwen3_vl": "Qwen3VLForConditionalGeneration",
    }
    assert type(policy.backbone.base_model).__name__ == classes[architecture]
    _check_token_identity(policy)
    chunks, parsed, _ = policy.act_with_details(_observations(2, seed=4))
    assert chunks.shape == (2, 8, 7) and all(p.status == "ok" for p in parsed)


def test_both_paths_decode_greedily_whatever_generation_config_the_checkpoint_ships():
    """The slow path's ``generate`` would apply a shipped repetition penalty and suppressed tokens (Qwen2.5-VL
    ships ``repetition_penalty: 1.05``); the fast decoder never does. Both write the clean greedy tokens."""
    policy = _policy("vla0", "qwen2_5_vl")
    inputs = policy.prompt_inputs(_observations(2, seed=5))
    clean = policy.generate_tokens(inputs, fast=False)
    shipped = policy.backbone.model.generation_config
    shipped.repetition_penalty = 1.05
    shipped.suppress_tokens = [clean[0][0]]  # the first token the policy writes
    assert policy.generate_tokens(inputs, fast=False) == clean
    assert policy.generate_tokens(inputs, fast=True) == clean
    assert (shipped.repetition_penalty, shipped.suppress_tokens) == (1.05, [clean[0][0]])  # left as shipped
    decoding = policy.decoding()
    assert (decoding["sampling"], decoding["penalties"], decoding["beams"]) == (False, None, 1)
    assert decoding["path"].startswith("fast") and decoding["max_new_tokens"] == policy.max_new_tokens
    assert decoding["checkpoint_generation_config"].startswith("not applied")


def _check_token_identity(policy):
    observations = _observations(3)
    for rows in ([observations[0]], observations):
        inputs = policy.prompt_inputs(rows)
        slow = policy.generate_tokens(inputs, fast=False)
        fast = policy.generate_tokens(inputs, fast=True)
        assert fast == slow
        # Drafts from another observation's output are mostly wrong: rows reject different counts.
        other = policy.generate_tokens(policy.prompt_inputs(observations[::-1][: len(rows)]), fast=False)
        assert policy.generate_tokens(inputs, references=other, fast=True) == slow


def test_never_malformed(policy):
    chunks, parsed, texts = policy.act_with_details(_observations(3, seed=1))
    assert chunks.shape == (3, 8, 7)
    for p, text in zip(parsed, texts, strict=False):
        assert p.status == "ok", (p.problems, text)
        assert p.bins.min() >= 0 and p.bins.max() <= 1000
        numbers = policy.representation.split(text)[1].split()
        assert len(numbers) == 56
        if policy.representation.fixed_width:
            assert all(len(n) == 4 for n in numbers), text


def test_stream_drafts_cut_forward_passes(policy, monkeypatch):
    # the drafts' own acceptance, not this machine's pass timings, which decide how much of a draft the
    # cost-aware default feeds (tests/policy/test_pass_costs.py) and vary with the load on the machine
    monkeypatch.setattr(policy, "cost_aware_drafts", False)
    observation = _observations(1, seed=2)[0]
    policy.reset()
    first = policy.act(observation)
    cold = policy.last_stats
    second = policy.act(observation)  # stream 0's previous output is the draft
    warm = policy.last_stats
    np.testing.assert_array_equal(first, second)
    assert cold.forward_passes < cold.generated_tokens  # forced tokens alone save passes
    assert warm.forward_passes <= 0.3 * warm.generated_tokens
    # all but a few tokens come from the accepted draft or are forced by the grammar
    assert warm.accepted_tokens + warm.forced_tokens > 0.85 * warm.generated_tokens


def test_policy_fast_and_generate_agree_on_chunks():
    fast, slow = _policy("vla0"), _policy("vla0", fast_decoding=False)
    observations = _observations(2, seed=3)
    np.testing.assert_array_equal(fast.act(observations), slow.act(observations))
    assert slow.last_stats.forward_passes == max(len(t) for t in slow._last_tokens)


def test_closed_head_serves_grammar_positions_and_steps_aside_for_a_head_it_cannot_reproduce():
    observations = _observations(2, seed=5)
    vla0 = _policy("vla0")
    inputs = vla0.prompt_inputs(observations)
    assert vla0.generate_tokens(inputs, fast=True) == vla0.generate_tokens(inputs, fast=False)
    vla0.generate_tokens(inputs, fast=True)  # last_stats are the last call's
    stats = vla0.last_stats
    assert stats.closed_head_passes == stats.forward_passes - 1  # every pass after the prefill: integers only
    free = _policy("clap_free")  # free think text: its passes need the whole vocabulary's logits
    free.generate_tokens(free.prompt_inputs(observations[:1]), fast=True)
    assert 0 < free.last_stats.closed_head_passes < free.last_stats.forward_passes - 1
    scaled = _policy(
        "vla0"
    )  # logits post-processed after the head: the check finds it, the full head is kept
    head = scaled.backbone.model.get_output_embeddings()
    plain = head.forward
    head.forward = lambda hidden: 2.0 * plain(hidden)
    inputs = scaled.prompt_inputs(observations)
    assert scaled.generate_tokens(inputs, fast=True) == scaled.generate_tokens(inputs, fast=False)
    scaled.generate_tokens(inputs, fast=True)
    assert scaled.last_stats.closed_head_passes == 0


def test_integer_drafter_completes_to_nearest_and_extrapolates():
    from clap_lightning.representations.base import TokenIds

    ids = TokenIds(digits=tuple(range(10, 20)), space=1, question=2, eos=3, think_end=4)
    drafter = IntegerDrafter(ids, num_integers=8, action_dim=2, num_bins=1000)
    assert drafter._complete("5", 523) == "523"
    assert drafter._complete("54", 523) == "540"
    assert drafter._complete("9", 20) == "9"
    assert drafter._complete("9", 50) == "90"
    assert drafter._complete("0", 700) == "0"
    done = [100, 1000, 110, 1000, 120, 1000]
    tokens = drafter.draft(done, None, "", limit=20)
    # linear extrapolation fits best: 130 and 1000, and the eighth integer is the last
    assert tokens == [11, 13, 10, 1, 11, 10, 10, 10]
    assert drafter.draft(done, None, "12", limit=3) == [19, 1, 11]  # "12" completes to the nearest: 129
    # an accelerating dimension (steps of 10, 20, 30): the quadratic fit predicts 200, the linear one 190
    longer = IntegerDrafter(ids, num_integers=10, action_dim=2, num_bins=1000)
    assert longer.predict([100, 1000, 110, 1000, 130, 1000, 160, 1000], None, 1) == [200]
    # a reference chunk (the previous query) at the step shift that fits best
    assert drafter.draft([120, 1000], [100, 1000, 120, 1000, 140, 1000, 160, 1000], "", limit=4) == [
        11,
        14,
        10,
        1,
    ]
    # zero-padded integers: drafts keep the width, a prefix completes to four digits
    padded = IntegerDrafter(ids, num_integers=8, action_dim=2, num_bins=1000, width=4)
    assert padded._complete("", 7) == "0007"
    assert padded._complete("0", 523) == "0523"
    assert padded._complete("1", 523) == "1000"
    assert padded._complete("05", 700) == "0599"
    assert padded._complete("2", 20) is None  # 2000 > K
    # two known steps fit constant and linear equally; constant, listed first, drafts "0110 1000 "
    assert padded.draft([100, 1000, 110, 1000], None, "", limit=10) == [10, 11, 11, 10, 1, 11, 10, 10, 10, 1]


def test_integer_drafter_starts_a_chunk_from_what_the_text_implies():
    from clap_lightning.representations.base import TokenIds

    ids = TokenIds(digits=tuple(range(10, 20)), space=1, question=2, eos=3, think_end=4)
    drafter = IntegerDrafter(ids, num_integers=8, action_dim=2, num_bins=1000)
    implied = [500.0, 1000.0]
    assert drafter.draft([], None, "", limit=8) == []  # nothing to go on before the first step
    # the first step from the text, the next ones holding it: "500 1000 "
    assert drafter.draft([], None, "", limit=8, implied=implied) == [15, 10, 10, 1, 11, 10, 10, 10]
    assert drafter.draft([480], None, "", limit=4, implied=implied) == [11, 10, 10, 10]
    # before any integer the previous query's chunk comes first: "120 "
    reference = [120, 1000, 130, 1000, 140, 1000, 150, 1000]
    assert drafter.draft([], reference, "", limit=4, implied=implied) == [11, 12, 10, 1]


def test_lookup_draft_continues_latest_match():
    assert lookup_draft([[1, 2, 3, 4, 5]], [9, 2, 3], limit=2) == [4, 5]
    tail = [7, 8, 9, 7, 8]
    assert lookup_draft([tail], tail, limit=3) == [9, 7, 8]
    assert lookup_draft([[1, 2]], [5], limit=3) == []
