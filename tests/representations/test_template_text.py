"""The CLAP template's grammar (``TemplateText``) on the real (tiny, offline) Qwen3.5 tokenizer."""

import re

import numpy as np
import pytest

from clap_lightning.representations import ActionGrammar, ClapRepresentation, TokenIds
from clap_lightning.representations.grammar import bind_segments
from clap_lightning.representations.segments import FreeText
from clap_lightning.representations.template_text import TemplateText
from clap_lightning.template import PHRASE_ORDERS, PHRASES, ActionUnits, describe_chunk

TEMPLATE_SENTENCE = re.compile(
    r"(?:(?:move (?:forward|back|left|right|up|down) [1-9]\d* cm"
    r"|(?:tilt (?:left|right|back|forward)|rotate (?:counterclockwise|clockwise)) [1-9]\d*0 degrees), )*"
    r"(?:open|close) gripper"
)
"""Any sentence of the template's words (the order of the phrases is checked separately)."""


@pytest.fixture(scope="module")
def tokenizer(tiny_model_dir):
    from clap_lightning.processors import load_processor

    return load_processor(tiny_model_dir).tokenizer


@pytest.fixture(scope="module")
def ids(tokenizer):
    return TokenIds.from_tokenizer(tokenizer, "<|im_end|>")


def span(tokenizer, ids, order="xyz", format="{}\n") -> TemplateText:
    return TemplateText(order=PHRASE_ORDERS[order], format=format).bind(tokenizer, ids)


def encode(tokenizer, text):
    return tokenizer.encode(text, add_special_tokens=False)


def options_after(segment, tokenizer, text):
    """The texts of the tokens the grammar allows after ``text`` (walked as the tokenizer writes it)."""
    state = segment.start()
    for token in encode(tokenizer, text):
        assert token in segment.options(state), text
        segment.feed(state, token)
    return sorted(tokenizer.decode([t]) for t in segment.options(state))


def first_tokens(tokenizer, *words):
    """The first token of each word as the tokenizer writes it, sorted."""
    return sorted({tokenizer.decode(encode(tokenizer, w)[:1]) for w in words})


def dimensions_of(sentence):
    """The dimension (index into PHRASES) of each non-gripper phrase of a sentence, in order."""
    out = []
    for phrase in sentence.split(", ")[:-1]:
        words = phrase.rsplit(" ", 2)[0]
        out.append(next(d for d, (pos, neg, _) in enumerate(PHRASES) if words in (pos, neg)))
    return out


@pytest.mark.parametrize("order", ["xyz", "xzy"])
@pytest.mark.parametrize("template_units", ["physical", "raw"])
def test_every_description_the_template_writes_is_walked_token_for_token(
    tokenizer, ids, order, template_units
):
    segment = span(tokenizer, ids, order)
    rng = np.random.default_rng(0)
    for _ in range(200):
        chunk = rng.uniform(-1, 1, (8, 7)) * rng.uniform(0, 1, (1, 7)) * (rng.random((1, 7)) < 0.7)
        text = describe_chunk(chunk, ActionUnits(), order, template_units)
        assert segment.accepts(encode(tokenizer, text + "\n")), text
    # the paper's example, and the gripper alone
    assert segment.accepts(encode(tokenizer, "move forward 3 cm, move down 2 cm, close gripper\n"))
    assert segment.accepts(encode(tokenizer, "open gripper\n"))


@pytest.mark.parametrize(
    "text",
    [
        "rotate counterclockwise 1000 0557, close gripper\n",  # integers inside the span
        "move left 4 cm, move forward 3 cm, close gripper\n",  # out of order
        "move forward 3 cm, move back 2 cm, open gripper\n",  # one dimension twice
        "move forward 3 cm\n",  # no gripper phrase
        "move forward 3 cm, open gripper, close gripper\n",  # two gripper phrases
        "tilt left 15 degrees, close gripper\n",  # degrees come in tens
        "tilt left 10 cm, close gripper\n",  # the unit of another dimension
        "move forward 03 cm, open gripper\n",  # a leading zero
        "move forward 0 cm, open gripper\n",  # zero motion is left out, not said
        "move forward 12345 cm, open gripper\n",  # more than max_digits
        "move forward 3 cm, close gripper",  # the span's closing newline missing
        "move sideways 3 cm, close gripper\n",
    ],
)
def test_what_the_template_cannot_say_is_refused(tokenizer, ids, text):
    assert not span(tokenizer, ids).accepts(encode(tokenizer, text))


def test_options_at_each_piece(tokenizer, ids):
    segment = span(tokenizer, ids)

    def first(*words):
        return first_tokens(tokenizer, *words)

    assert options_after(segment, tokenizer, "") == first("close", "move", "open", "rotate", "tilt")
    assert options_after(segment, tokenizer, "move") == first(
        " back", " down", " forward", " left", " right", " up"
    )
    assert options_after(segment, tokenizer, "move forward") == [" "]
    assert options_after(segment, tokenizer, "move forward ") == list("123456789")
    assert options_after(segment, tokenizer, "move forward 3") == sorted([*first(" cm"), *"0123456789"])
    assert options_after(segment, tokenizer, "move forward 3 cm") == [","]
    # after x, only the later dimensions and the gripper
    assert options_after(segment, tokenizer, "move forward 3 cm,") == first(
        " close", " move", " open", " rotate", " tilt"
    )
    assert options_after(segment, tokenizer, "move forward 3 cm, move") == first(
        " down", " left", " right", " up"
    )
    assert options_after(segment, tokenizer, "move forward 3 cm, move down 2 cm,") == first(
        " close", " open", " rotate", " tilt"
    )
    # degrees in tens: the unit only after a trailing zero, the last digit place only for that zero
    assert options_after(segment, tokenizer, "tilt left 1") == list("0123456789")
    assert options_after(segment, tokenizer, "tilt left 10") == sorted([*first(" degrees"), *"0123456789"])
    assert options_after(segment, tokenizer, "tilt left 123") == ["0"]
    assert options_after(segment, tokenizer, "close") == first(" gripper")
    assert options_after(segment, tokenizer, "close gripper") == ["\n"]


def test_limits_bound_each_dimensions_number(tokenizer, ids):
    # LIBERO-like range: 38 cm per chunk at most, 90 degrees of roll and pitch, no yaw at all
    limits = (38, 38, 38, 90, 90, 0)
    segment = TemplateText(format="{}\n", limits=limits).bind(tokenizer, ids)
    assert options_after(segment, tokenizer, "move left 3") == sorted(
        [*first_tokens(tokenizer, " cm"), *"012345678"]
    )
    assert options_after(segment, tokenizer, "move left 4") == first_tokens(tokenizer, " cm")  # 40 > 38
    assert options_after(segment, tokenizer, "tilt left ") == list("123456789")
    assert options_after(segment, tokenizer, "tilt left 9") == ["0"]
    assert options_after(segment, tokenizer, "tilt left 90") == first_tokens(tokenizer, " degrees")
    # yaw cannot reach 10 degrees: its phrase is never offered
    assert options_after(segment, tokenizer, "") == first_tokens(tokenizer, "close", "move", "open", "tilt")
    assert not segment.accepts(encode(tokenizer, "move left 40 cm, close gripper\n"))
    assert segment.accepts(encode(tokenizer, "move left 38 cm, tilt back 90 degrees, close gripper\n"))
    assert segment.max_tokens() < TemplateText(format="{}\n").bind(tokenizer, ids).max_tokens()


def test_a_policy_bounds_its_description_by_its_data(tokenizer, ids):
    from backbones import TinyBackbone
    from clap_lightning.actions import ActionStats
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.policy import Policy
    from clap_lightning.spec import DataMetadata

    stats = ActionStats((-0.9375,) * 3 + (-0.375,) * 3 + (-1.0,), (0.9375,) * 3 + (0.375,) * 3 + (1.0,))
    metadata = DataMetadata(stats, ActionUnits(), ImagePreprocessing(image_size=64))
    policy = Policy(TinyBackbone(), ClapRepresentation(), metadata)
    assert policy.grammar().segments[0].limits == (38, 38, 38, 90, 90, 90)
    raw = Policy(TinyBackbone(), ClapRepresentation(template_units="raw"), metadata)
    assert raw.grammar().segments[0].limits == (750, 750, 750, 170, 170, 170)


def test_the_phrase_order_option_is_the_grammars_order(tokenizer, ids):
    text = "move forward 3 cm, move down 2 cm, move left 1 cm, close gripper\n"
    assert span(tokenizer, ids, "xzy").accepts(encode(tokenizer, text))
    assert not span(tokenizer, ids, "xyz").accepts(encode(tokenizer, text))


def test_random_walks_end_in_template_sentences_within_max_tokens(tokenizer, ids):
    segment = span(tokenizer, ids)
    rng = np.random.default_rng(0)
    for _ in range(500):
        state, tokens = segment.start(), []
        while not segment.can_end(state):
            options = segment.options(state)
            assert options, tokenizer.decode(tokens)  # no dead end short of a whole sentence
            token = int(rng.choice(options))
            segment.feed(state, token)
            tokens.append(token)
        text = tokenizer.decode(tokens)
        assert text.endswith("\n") and TEMPLATE_SENTENCE.fullmatch(text[:-1]), text
        order = dimensions_of(text[:-1])
        assert order == sorted(order) and len(set(order)) == len(order), text
        assert len(tokens) <= segment.max_tokens()
        assert encode(tokenizer, text) == tokens  # the tokenizer's own writing of what was generated


def test_clap_constrains_its_think_span_unless_told_not_to(tokenizer, ids):
    grammar = ActionGrammar(
        bind_segments(ClapRepresentation(template_order="xzy").segments(), tokenizer, ids), ids
    )
    assert isinstance(grammar.segments[0], TemplateText) and grammar.segments[0].order == (0, 2, 1, 3, 4, 5)
    free_text = ClapRepresentation(think_grammar=False, max_think_tokens=7).segments()
    free = ActionGrammar(bind_segments(free_text, tokenizer, ids), ids)
    assert type(free.segments[0]) is FreeText and free.segments[0].max_length == 7
    # the text it parses back as reasoning
    reasoning, _ = ClapRepresentation().split("<think>\nmove up 2 cm, open gripper\n</think>\n\n1 2 3")
    assert reasoning == "move up 2 cm, open gripper"


class _MergingTokenizer:
    """Characters as tokens, except that ", " is one token: the comma and the next phrase are not written apart."""

    def encode(self, text, add_special_tokens=False):
        out, i = [], 0
        while i < len(text):
            if text.startswith(", ", i):
                out.append(1000)
                i += 2
            else:
                out.append(ord(text[i]))
                i += 1
        return out

    def decode(self, tokens):
        return "".join(", " if t == 1000 else chr(t) for t in tokens)


def test_a_tokenizer_that_writes_across_the_pieces_is_refused_naming_the_option():
    ids = TokenIds(digits=tuple(ord(str(d)) for d in range(10)), space=32, question=63, eos=0, think_end=None)
    with pytest.raises(ValueError, match="think_grammar: false"):
        TemplateText(format="{}\n").bind(_MergingTokenizer(), ids)


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="order must list the dimensions"):
        TemplateText(order=(0, 1, 2))
    with pytest.raises(ValueError, match="must start with its one"):
        TemplateText(format="<think>{}")
    with pytest.raises(ValueError, match="max_digits must be positive"):
        TemplateText(max_digits=0)
    with pytest.raises(ValueError, match="limits need one number per dimension"):
        TemplateText(limits=(38, 38, 38))


def test_a_finished_description_implies_the_bins_of_its_mean_step(tokenizer, ids):
    from clap_lightning.actions import ActionStats, Discretizer
    from clap_lightning.representations.template_text import DescribedBins

    stats = ActionStats((-0.375, -0.25, -1.0, -0.5, -0.5, -0.5, -1.0), (1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 1.0))
    segment = TemplateText(format="{}\n", bins=DescribedBins(Discretizer(stats, 1000), horizon=8))
    segment = segment.bind(tokenizer, ids)
    tokens = encode(
        tokenizer, "move forward 4 cm, move down 2 cm, rotate counterclockwise 10 degrees, close gripper\n"
    )
    state = segment.start()
    for token in tokens[:-1]:
        segment.feed(state, token)
    assert segment.implied(state) is None  # the description may still go on
    segment.feed(state, tokens[-1])
    assert state.said == {0: 4, 2: -2, 5: 10} and state.open is False
    # per step: x 0.1 -> (0.1 + 0.375) / 1.375 * 1000 = 345.5; y, roll, pitch 0 -> the bin of 0; z -0.05 -> 475;
    # yaw 10 degrees / 8 = 0.0436 units -> 543.6; close -> 1000
    assert segment.implied(state) == [345.0, 200.0, 475.0, 500.0, 500.0, 544.0, 1000.0]
    back = segment.start()
    for token in encode(tokenizer, "move back 3 cm, open gripper\n"):
        segment.feed(back, token)
    assert back.said == {0: -3} and back.open is True
    assert segment.implied(back)[0] == 218.0 and segment.implied(back)[6] == 0.0  # (-0.075 + 0.375) / 1.375


def test_a_clap_policy_drafts_the_first_step_from_its_description(tokenizer, ids):
    from backbones import TinyBackbone
    from clap_lightning.actions import ActionStats
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.policy import Policy
    from clap_lightning.representations.drafts import RowHistory
    from clap_lightning.spec import DataMetadata

    stats = ActionStats((-0.9375,) * 3 + (-0.375,) * 3 + (-1.0,), (0.9375,) * 3 + (0.375,) * 3 + (1.0,))
    metadata = DataMetadata(stats, ActionUnits(), ImagePreprocessing(image_size=64))
    policy = Policy(TinyBackbone(), ClapRepresentation(), metadata)
    grammar = policy.grammar()
    written = encode(tokenizer, "move forward 4 cm, close gripper\n</think>\n\n")
    grammar.start(1)
    for token in written:
        grammar.advance(0, token)
    draft = grammar.draft(0, RowHistory(tokens=list(written)), budget=12)
    # x: 0.1 per step -> (0.1 + 0.9375) / 1.875 * 1000 = 553.3; the unsaid dimensions 0 -> 500
    assert tokenizer.decode(draft) == "553 500 500 "


def test_a_clap_suffix_policy_drafts_its_description_from_the_integers_before_it(tokenizer, ids):
    from backbones import TinyBackbone
    from clap_lightning.actions import ActionStats
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.policy import Policy
    from clap_lightning.representations import ClapSuffixRepresentation
    from clap_lightning.representations.drafts import RowHistory
    from clap_lightning.spec import DataMetadata

    stats = ActionStats((-0.9375,) * 3 + (-0.375,) * 3 + (-1.0,), (0.9375,) * 3 + (0.375,) * 3 + (1.0,))
    metadata = DataMetadata(stats, ActionUnits(), ImagePreprocessing(image_size=64))
    policy = Policy(TinyBackbone(), ClapSuffixRepresentation(), metadata)
    grammar = policy.grammar()
    # x bin 553 -> 0.099 per step, 4 cm over 8 steps; z bin 447 -> -0.099, down 4 cm; the rest 0; 1000 -> close
    chunk = " ".join(["553 500 447 500 500 500 1000"] * 8)
    written = encode(tokenizer, chunk + "\nmove forward")
    grammar.start(1)
    for token in written:
        grammar.advance(0, token)
    draft = grammar.draft(0, RowHistory(tokens=list(written)), budget=40)
    assert tokenizer.decode(draft) == " 4 cm, move down 4 cm, close gripper<|im_end|>"
    # a description that went another way is not drafted from the chunk
    other = encode(tokenizer, chunk + "\nmove back")
    grammar.start(1)
    for token in other:
        grammar.advance(0, token)
    assert "4 cm" not in tokenizer.decode(grammar.draft(0, RowHistory(tokens=list(other)), budget=40))
