"""Representations on the real (tiny, offline) Qwen3.5 tokenizer: token alignment, masking, parsing, grammar."""

import numpy as np
import pytest
import torch

from clap_lightning.representations import (
    ActionGrammar,
    ClapRepresentation,
    ClapSuffixRepresentation,
    TokenIds,
    Vla0Representation,
)
from clap_lightning.representations.grammar import bind_segments
from clap_lightning.representations.segments import Free
from clap_lightning.template import ActionUnits, describe_chunk
from tests.representations.test_template_text import TEMPLATE_SENTENCE


@pytest.fixture(scope="module")
def processor(tiny_model_dir):
    from clap_lightning.processors import load_processor

    return load_processor(tiny_model_dir)


@pytest.fixture(scope="module")
def ids(processor):
    return TokenIds.from_tokenizer(processor.tokenizer, "<|im_end|>")


def sample_chunk(seed=0):
    rng = np.random.default_rng(seed)
    chunk = rng.uniform(-0.5, 0.5, (8, 7))
    chunk[:, 6] = 1.0
    bins = rng.integers(0, 1001, (8, 7))
    bins[0, 0], bins[0, 1], bins[0, 2] = 0, 1000, 7
    return chunk, bins


@pytest.mark.parametrize(
    "representation",
    [
        Vla0Representation(),
        ClapRepresentation(),
        ClapSuffixRepresentation(),
        Vla0Representation(fixed_width=True),
        ClapRepresentation(fixed_width=True),
        ClapSuffixRepresentation(fixed_width=True),
        ClapRepresentation(fixed_width=True, system_message=False),
    ],
    ids=["vla0", "clap", "clap_suffix", "vla0_fixed", "clap_fixed", "clap_suffix_fixed", "clap_no_system"],
)
def test_prompt_plus_completion_is_the_chat_template_rendering(processor, ids, representation):
    chunk, bins = sample_chunk()
    tokenizer = processor.tokenizer
    messages = representation.messages("pick up the bowl")
    prompt = processor.apply_chat_template(
        messages, add_generation_prompt=True, enable_thinking=representation.enable_thinking, tokenize=False
    )
    completion = representation.completion(tokenizer, ids, bins, chunk, ActionUnits(), rng=None)
    reasoning = representation.reasoning(chunk, ActionUnits())
    content = " ".join(representation.integers().format(int(b)) for b in bins.reshape(-1))
    if isinstance(representation, ClapSuffixRepresentation):
        content += "\n" + reasoning  # the description is ordinary content after the integers
    assistant = {"role": "assistant", "content": [{"type": "text", "text": content}]}
    if representation.enable_thinking:
        assistant["reasoning_content"] = reasoning
    full = processor.apply_chat_template(
        messages + [assistant], enable_thinking=representation.enable_thinking, tokenize=False
    )
    assert full.rstrip("\n") == prompt + completion.text
    # Token ids built piecewise equal the tokenizer's ids of the whole completion text.
    assert completion.input_ids == tokenizer.encode(completion.text, add_special_tokens=False)
    assert completion.labels == completion.input_ids
    digits = 4 * 56 if representation.fixed_width else sum(len(str(b)) for b in bins.reshape(-1))
    assert sum(completion.action_mask) == digits + 55  # digits plus the 55 separating spaces


@pytest.mark.parametrize("representation", [Vla0Representation, ClapRepresentation, ClapSuffixRepresentation])
def test_without_the_system_message_the_prompt_opens_with_the_user_turn(processor, representation):
    from clap_lightning.collate import PromptBuilder

    with_system = PromptBuilder(processor, representation()).prompt_text("pick up the bowl")
    without = PromptBuilder(processor, representation(system_message=False)).prompt_text("pick up the bowl")
    assert with_system.startswith("<|im_start|>system\n" + representation().system_prompt() + "<|im_end|>\n")
    assert with_system.endswith(without)
    assert without.startswith("<|im_start|>user\n") and "system" not in without
    # the checkpoint rebuilds it from its recorded arguments
    assert representation(system_message=False).init_args["system_message"] is False


def test_fixed_width_zero_pads_every_integer_and_parses_back(processor, ids):
    chunk, bins = sample_chunk()
    rep = Vla0Representation(fixed_width=True)
    completion = rep.completion(processor.tokenizer, ids, bins, chunk, ActionUnits(), rng=None)
    assert completion.text.startswith("0000 1000 0007 ")
    assert "zero-padded to 4 digits" in rep.system_prompt()
    assert "zero-padded" not in Vla0Representation().system_prompt()
    numbers = completion.text.removesuffix("<|im_end|>").split(" ")
    assert len(numbers) == 56 and all(len(n) == 4 for n in numbers)
    parsed = rep.parse(completion.text.removesuffix("<|im_end|>"))
    assert parsed.status == "ok" and parsed.bins.tolist() == bins.tolist()
    # masking hides all four digits of a masked integer
    masked = ClapRepresentation(fixed_width=True, mask_p_max=1.0, unmasked_prob=0.0)
    rng = np.random.default_rng(3)
    out = masked.completion(processor.tokenizer, ids, bins, chunk, ActionUnits(), rng=rng)
    hidden = sum(t == ids.question for t in out.input_ids)
    assert hidden > 0 and hidden % 4 == 0


def test_clap_text_is_think_template_then_integers(processor, ids):
    chunk, bins = sample_chunk()
    completion = ClapRepresentation().completion(
        processor.tokenizer, ids, bins, chunk, ActionUnits(), rng=None
    )
    numbers = " ".join(str(b) for b in bins.reshape(-1))
    assert completion.text == f"{describe_chunk(chunk)}\n</think>\n\n{numbers}<|im_end|>"


def test_clap_template_options_reach_the_text_and_the_checkpoint_spec(processor, ids):
    from clap_lightning.plugins import instantiate, spec

    chunk, bins = sample_chunk()
    representation = ClapRepresentation(template_order="xzy", template_units="raw")
    completion = representation.completion(processor.tokenizer, ids, bins, chunk, ActionUnits(), rng=None)
    assert completion.text.startswith(describe_chunk(chunk, ActionUnits(), "xzy", "raw") + "\n</think>")
    saved = spec(representation)
    assert saved["init_args"]["template_order"] == "xzy" and saved["init_args"]["template_units"] == "raw"
    rebuilt = instantiate(saved)
    assert rebuilt.reasoning(chunk, ActionUnits()) == representation.reasoning(chunk, ActionUnits())
    assert spec(ClapRepresentation())["init_args"]["template_order"] == "xyz"  # the default is unchanged
    with pytest.raises(ValueError, match="template_units='cm'"):
        ClapRepresentation(template_units="cm")


def test_masking_replaces_whole_integers_in_the_numeric_tail_only(processor, ids):
    chunk, bins = sample_chunk(1)
    representation = ClapRepresentation(mask_p_max=0.4, unmasked_prob=0.0)
    rng = np.random.default_rng(3)
    completion = representation.completion(processor.tokenizer, ids, bins, chunk, ActionUnits(), rng)
    inputs, labels = np.array(completion.input_ids), np.array(completion.labels)
    differs = inputs != labels
    assert differs.any()
    assert (inputs[differs] == ids.question).all()  # masked tokens read "?"
    assert np.array(completion.action_mask)[differs].all()  # ... and only inside the numeric tail
    assert set(labels[differs].tolist()) <= set(ids.digits)  # the targets keep the true digits
    # Whole integers are masked: decode the input and check each token is an integer or a run of "?".
    tail = processor.tokenizer.decode(inputs[np.array(completion.action_mask)].tolist())
    words = tail.split(" ")
    assert len(words) == 56
    truth = [str(b) for b in bins.reshape(-1)]
    for word, true in zip(words, truth, strict=True):
        assert word == true or word == "?" * len(true)


def test_masking_fraction_follows_uniform_p_max_and_unmasked_probability(processor, ids):
    chunk, bins = sample_chunk(2)
    representation = Vla0Representation(mask_p_max=0.4, unmasked_prob=0.4)
    rng = np.random.default_rng(0)
    fractions = []
    for _ in range(400):
        c = representation.completion(processor.tokenizer, ids, bins, chunk, ActionUnits(), rng)
        masked_integers = processor.tokenizer.decode(c.input_ids).count("?")
        fractions.append(masked_integers)
    fractions = np.array(fractions)
    unmasked = (fractions == 0).mean()
    assert 0.35 < unmasked < 0.55  # 40 % unmasked, plus draws that round to zero integers
    assert fractions.max() <= sum(len(str(b)) for b in bins.reshape(-1))


def test_parse_layered_fallbacks():
    rep = Vla0Representation(horizon=2, action_dim=3)
    ok = rep.parse("1 2 3 4 5 6")
    assert ok.status == "ok" and ok.bins.tolist() == [[1, 2, 3], [4, 5, 6]]
    short = rep.parse("1 2 3 4")  # trimmed to one step, padded with it
    assert short.status == "repaired" and short.bins.tolist() == [[1, 2, 3], [1, 2, 3]]
    long = rep.parse("1 2 3 4 5 6 7 8 9")
    assert long.status == "repaired" and long.bins.tolist() == [[1, 2, 3], [4, 5, 6]]
    failed = rep.parse("garbage")
    assert failed.failed and failed.bins.tolist() == [[500, 500, 500]] * 2
    clap = ClapRepresentation(horizon=1).parse("<think>move up 2 cm, open gripper</think> 1 2 3 4 5 6 7")
    assert clap.status == "ok" and clap.reasoning == "move up 2 cm, open gripper"


def _run_grammar(grammar, ids, choose):
    """Drive the grammar token by token with a chooser over the allowed set (free steps get a letter)."""
    grammar.start(1)
    out = []
    for _ in range(2000):
        allowed = grammar.allowed(0)
        token = choose(allowed)
        out.append(token)
        if token == ids.eos:
            break
        grammar.advance(0, token)
    return out


@pytest.mark.parametrize(
    "rep",
    [
        Vla0Representation(),
        ClapRepresentation(),
        ClapSuffixRepresentation(),
        ClapRepresentation(fixed_width=True),
        ClapRepresentation(max_think_tokens=5, think_grammar=False),
        ClapSuffixRepresentation(max_description_tokens=5, description_grammar=False),
    ],
    ids=["vla0", "clap", "clap_suffix", "clap_fixed_width", "clap_free", "clap_suffix_free"],
)
def test_grammar_only_admits_well_formed_chunks(processor, ids, rep):
    tokenizer = processor.tokenizer
    letter = tokenizer.encode("a", add_special_tokens=False)[0]
    rng = np.random.default_rng(0)
    for _ in range(20):
        grammar = ActionGrammar(bind_segments(rep.segments(), tokenizer, ids), ids)
        tokens = _run_grammar(
            grammar, ids, lambda allowed: letter if isinstance(allowed, Free) else int(rng.choice(allowed))
        )
        text = tokenizer.decode(tokens[:-1])
        parsed = rep.parse(text)
        assert parsed.status == "ok", (text, parsed.problems)
        reasoning, numbers = rep.split(text)
        numbers = numbers.strip().split(" ")
        written = rep.integers().format
        assert len(numbers) == 56 and all(n == written(int(n)) and 0 <= int(n) <= 1000 for n in numbers)
        if isinstance(rep, Vla0Representation):
            continue
        if getattr(rep, "think_grammar", None) is False or getattr(rep, "description_grammar", None) is False:
            assert reasoning == "a" * 5  # the free text is cut at its budget
        else:
            assert TEMPLATE_SENTENCE.fullmatch(reasoning), reasoning


def test_grammar_as_logits_processor_masks_scores(processor, ids):
    rep = Vla0Representation(horizon=1, action_dim=2)
    grammar = ActionGrammar(bind_segments(rep.segments(), processor.tokenizer, ids), ids)
    vocab = max(max(ids.digits), ids.space, ids.eos) + 5
    scores = torch.zeros(1, vocab)
    first = grammar(torch.tensor([[1, 2, 3]]), scores.clone())
    assert torch.isfinite(first[0]).nonzero().flatten().tolist() == sorted(ids.digits)
    after_zero = grammar(torch.tensor([[1, 2, 3, ids.digits[0]]]), scores.clone())
    assert torch.isfinite(after_zero[0]).nonzero().flatten().tolist() == [ids.space]


def test_fixed_width_grammar_allows_exactly_the_padded_integers(processor, ids):
    rep = Vla0Representation(horizon=1, action_dim=2, fixed_width=True)
    grammar = ActionGrammar(bind_segments(rep.segments(), processor.tokenizer, ids), ids)
    grammar.start(1)
    digits = ids.digits
    assert sorted(grammar.allowed(0)) == sorted(digits[:2])  # 0xxx or 1000
    grammar.advance(0, digits[1])
    assert grammar.allowed(0) == [digits[0]]  # 1 -> 10 -> 100 -> 1000 only
    for _ in range(3):
        grammar.advance(0, digits[0])
    assert grammar.allowed(0) == [ids.space]  # four digits written: the next integer
    grammar.advance(0, ids.space)
    grammar.advance(0, digits[0])
    for _ in range(2):
        assert sorted(grammar.allowed(0)) == sorted(digits)  # 0xxx: any digit after a leading 0
        grammar.advance(0, digits[0])
    assert sorted(grammar.allowed(0)) == sorted(digits)  # 000x: any last digit
    grammar.advance(0, digits[7])
    assert grammar.allowed(0) == [ids.eos]  # the last integer is complete: end of turn


def test_clap_suffix_writes_the_integers_then_the_description(processor, ids):
    chunk, bins = sample_chunk()
    rep = ClapSuffixRepresentation()
    completion = rep.completion(processor.tokenizer, ids, bins, chunk, ActionUnits(), rng=None)
    numbers = " ".join(str(b) for b in bins.reshape(-1))
    assert completion.text == f"{numbers}\n{describe_chunk(chunk)}<|im_end|>"
    parsed = rep.parse(completion.text.removesuffix("<|im_end|>"))
    assert parsed.status == "ok" and parsed.reasoning == describe_chunk(chunk)
    np.testing.assert_array_equal(parsed.bins, bins)
    # the action mask covers the integers only, which come first
    mask = completion.action_mask
    assert mask[0] and sum(mask) == sum(len(str(b)) for b in bins.reshape(-1)) + 55
    assert not any(mask[sum(mask) :])


def test_a_new_format_is_its_segments_alone(processor, ids):
    """A format no shipped representation writes (a tag before the integers) works through completion, grammar
    and parse from its segments alone."""
    from clap_lightning.representations.segments import Integers, Literal

    class Tagged(Vla0Representation):
        def segments(self):
            return [Literal("ACT:"), Integers(self.num_integers, self.num_bins, self.action_dim)]

    rep = Tagged(horizon=1)
    chunk, bins = sample_chunk()
    completion = rep.completion(processor.tokenizer, ids, bins[:1], chunk[:1], ActionUnits(), rng=None)
    assert completion.text.startswith("ACT:") and completion.text.endswith("<|im_end|>")
    grammar = ActionGrammar(bind_segments(rep.segments(), processor.tokenizer, ids), ids)
    grammar.start(1)
    forced = []
    while len(grammar.allowed(0)) == 1:
        forced.append(grammar.allowed(0)[0])
        grammar.advance(0, forced[-1])
    assert processor.tokenizer.decode(forced) == "ACT:"
    assert rep.parse("ACT: 1 2 3 4 5 6 7").bins.tolist() == [[1, 2, 3, 4, 5, 6, 7]]
