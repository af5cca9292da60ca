"""Tests of the tiny offline model builder: loading, chat template, tokenizer, processor, forward and generate."""

import os

os.environ["HF_HUB_OFFLINE"] = "1"

import json
import shutil

import numpy as np
import pytest
import torch
from transformers import AutoModelForImageTextToText, AutoProcessor

from clap_lightning import tiny
from clap_lightning.processors import load_processor, register_processors
from clap_lightning.tiny import make_tiny_model, tiny_model_path

torch.set_num_threads(1)

SYSTEM = "You are a robot policy."
TASK = "put the black bowl on the plate"
USER = {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": TASK}]}
PROMPT = (
    f"<|im_start|>system\n{SYSTEM}<|im_end|>\n"
    f"<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>{TASK}<|im_end|>\n"
    "<|im_start|>assistant\n"
)


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return make_tiny_model(str(tmp_path_factory.mktemp("tiny") / "qwen3_5"))


@pytest.fixture(scope="module")
def processor(tiny_dir):
    register_processors()
    return AutoProcessor.from_pretrained(tiny_dir)


@pytest.fixture(scope="module")
def model(tiny_dir):
    return AutoModelForImageTextToText.from_pretrained(tiny_dir).eval()


def _messages(*extra):
    return [{"role": "system", "content": SYSTEM}, USER, *extra]


def _batch(processor, enable_thinking=False):
    image = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    text = processor.apply_chat_template(
        _messages(), add_generation_prompt=True, enable_thinking=enable_thinking, tokenize=False
    )
    return processor(images=[image], text=[text], return_tensors="pt")


def test_loads_offline_with_real_classes(model, processor):
    assert type(model).__name__ == "Qwen3_5ForConditionalGeneration"
    assert type(processor).__name__ == "Qwen3VLProcessorNoVideo"
    assert type(processor.tokenizer).__name__ == "Qwen3_5Tokenizer"
    assert type(processor.image_processor).__name__ == "Qwen2VLImageProcessorPil"
    text = model.config.text_config
    assert text.layer_types == ["linear_attention"] * 3 + ["full_attention"]
    assert (text.hidden_size, text.num_attention_heads, text.num_key_value_heads, text.head_dim) == (
        128,
        4,
        2,
        32,
    )
    rope = text.rope_parameters
    assert sum(rope["mrope_section"]) == text.head_dim * rope["partial_rotary_factor"] / 2
    assert model.config.vision_config.out_hidden_size == text.hidden_size
    assert model.config.image_token_id == processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert model.generation_config.eos_token_id[0] == processor.tokenizer.eos_token_id


@pytest.mark.parametrize(
    ("enable_thinking", "ending"), [(True, "<think>\n"), (False, "<think>\n\n</think>\n\n")]
)
def test_chat_template_generation_prompt(processor, enable_thinking, ending):
    text = processor.apply_chat_template(
        _messages(), add_generation_prompt=True, enable_thinking=enable_thinking, tokenize=False
    )
    assert text == PROMPT + ending


@pytest.mark.parametrize(
    "assistant",
    [
        {"role": "assistant", "content": "408 980 166", "reasoning_content": "move left, then down"},
        {"role": "assistant", "content": "<think>\nmove left, then down\n</think>\n\n408 980 166"},
    ],
    ids=["reasoning_content", "think_in_content"],
)
def test_chat_template_assistant_turn_with_reasoning(processor, assistant):
    text = processor.apply_chat_template(_messages(assistant), tokenize=False)
    assert text == PROMPT + "<think>\nmove left, then down\n</think>\n\n408 980 166<|im_end|>\n"


def test_chat_template_last_turn_without_reasoning_and_history_turns(processor):
    last = processor.apply_chat_template(_messages({"role": "assistant", "content": "7"}), tokenize=False)
    assert last == PROMPT + "<think>\n\n</think>\n\n7<|im_end|>\n"
    # An assistant turn before the last user query loses its reasoning, as in Qwen3.5.
    history = [USER, {"role": "assistant", "content": "1 2", "reasoning_content": "r"}, USER]
    text = processor.apply_chat_template(
        history, add_generation_prompt=True, enable_thinking=True, tokenize=False
    )
    user = f"<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>{TASK}<|im_end|>\n"
    assert text == user + "<|im_start|>assistant\n1 2<|im_end|>\n" + user + "<|im_start|>assistant\n<think>\n"


def test_tokenizer_behaves_like_qwen(processor):
    tokenizer = processor.tokenizer
    for digit in "0123456789":
        assert len(tokenizer.encode(digit)) == 1
    assert tokenizer.convert_ids_to_tokens(tokenizer.encode("408 980")) == ["4", "0", "8", "Ġ", "9", "8", "0"]
    for token in ("?", "<think>", "</think>", "<|im_end|>", "<|image_pad|>"):
        ids = tokenizer.encode(token)
        assert len(ids) == 1 and tokenizer.convert_ids_to_tokens(ids) == [token]
    assert tokenizer.eos_token == "<|im_end|>" and tokenizer.pad_token == "<|endoftext|>"
    text = "Tilt left 10 degrees? Ünïcödé, 日本 🤖\n\tok"
    assert tokenizer.decode(tokenizer.encode(text)) == text
    assert len(tokenizer.encode("move forward 3 cm, tilt left 10 degrees, close gripper")) < 20


def test_processor_and_forward(model, processor):
    batch = _batch(processor)
    assert {"input_ids", "attention_mask", "pixel_values", "image_grid_thw", "mm_token_type_ids"} <= set(
        batch
    )
    assert batch["image_grid_thw"].tolist() == [[1, 16, 16]]  # 224 is upscaled to 256 (min_pixels), patch 16
    assert int((batch["input_ids"] == model.config.image_token_id).sum()) == 64  # after the 2x2 merge
    with torch.no_grad():
        logits = model(**batch).logits
    assert logits.shape == (1, batch["input_ids"].shape[1], model.config.text_config.vocab_size)
    assert torch.isfinite(logits).all()


def test_greedy_generate(model, processor):
    batch = _batch(processor, enable_thinking=True)
    prompt = batch["input_ids"]
    out = model.generate(**batch, max_new_tokens=4, min_new_tokens=4, do_sample=False)
    assert out.shape == (1, prompt.shape[1] + 4) and torch.equal(out[:, : prompt.shape[1]], prompt)
    assert torch.equal(out, model.generate(**batch, max_new_tokens=4, min_new_tokens=4, do_sample=False))


def test_save_load_gives_identical_logits(model, processor, tmp_path):
    batch = _batch(processor)
    model.save_pretrained(tmp_path)
    processor.save_pretrained(tmp_path)
    again = AutoModelForImageTextToText.from_pretrained(tmp_path).eval()
    with torch.no_grad():
        assert torch.equal(model(**batch).logits, again(**batch).logits)
    assert AutoProcessor.from_pretrained(tmp_path).chat_template == processor.chat_template


def test_seeded_build_is_reproducible(tiny_dir, tmp_path):
    again = make_tiny_model(str(tmp_path / "again"))
    for name in ("model.safetensors", "tokenizer.json", "chat_template.jinja", "config.json"):
        with open(os.path.join(again, name), "rb") as new, open(os.path.join(tiny_dir, name), "rb") as old:
            assert new.read() == old.read(), name


@pytest.mark.parametrize(
    ("architecture", "model_class", "processor_class"),
    [
        ("qwen2_5_vl", "Qwen2_5_VLForConditionalGeneration", "Qwen2_5_VLProcessorNoVideo"),
        ("qwen3_vl", "Qwen3VLForConditionalGeneration", "Qwen3VLProcessorNoVideo"),
    ],
)
def test_other_architectures_load_and_run(tmp_path, architecture, model_class, processor_class):
    path = make_tiny_model(str(tmp_path / architecture), architecture=architecture)
    model = AutoModelForImageTextToText.from_pretrained(path).eval()
    processor = load_processor(path)
    assert (type(model).__name__, type(processor).__name__) == (model_class, processor_class)
    assert type(processor.tokenizer).__name__ == "Qwen2Tokenizer"
    text = processor.apply_chat_template(_messages(), add_generation_prompt=True, tokenize=False)
    assert "<think>" not in text and text.endswith("<|im_start|>assistant\n")
    image = np.zeros((224, 224, 3), dtype=np.uint8)
    batch = processor(images=[image], text=[text], return_tensors="pt")
    assert int((batch["input_ids"] == model.config.image_token_id).sum()) == 64
    with torch.no_grad():
        logits = model(**batch).logits
    assert logits.shape[-1] == model.config.text_config.vocab_size and torch.isfinite(logits).all()


def test_vocab_size_pads_embeddings(tmp_path):
    path = make_tiny_model(str(tmp_path / "big"), vocab_size=4096)
    model = AutoModelForImageTextToText.from_pretrained(path)
    assert model.get_input_embeddings().weight.shape[0] == 4096
    assert model.get_output_embeddings().weight.shape[0] == 4096
    with pytest.raises(ValueError, match="smaller than the tiny tokenizer"):
        make_tiny_model(str(tmp_path / "small"), vocab_size=100)


def test_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="qwen3_5, qwen3_vl, qwen2_5_vl"):
        make_tiny_model(str(tmp_path), architecture="llama")
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="overwrite"):
        make_tiny_model(str(tmp_path))


def test_tiny_model_path_builds_once(tmp_path, monkeypatch):
    monkeypatch.setenv("CLAP_LIGHTNING_CACHE", str(tmp_path))
    path = tiny_model_path()
    assert path.endswith(f"tiny-qwen3_5-v{tiny.BUILDER_VERSION}")
    stamp = os.path.getmtime(os.path.join(path, "model.safetensors"))
    assert tiny_model_path() == path
    assert os.path.getmtime(os.path.join(path, "model.safetensors")) == stamp
    assert [p.name for p in tmp_path.iterdir()] == [os.path.basename(path)]  # no staging folders left


def test_tiny_model_path_loses_race_gracefully(tmp_path, monkeypatch):
    """Another process finishing first must not break the loser, whose copy is discarded."""
    monkeypatch.setenv("CLAP_LIGHTNING_CACHE", str(tmp_path))
    winner = tmp_path / f"tiny-qwen3_5-v{tiny.BUILDER_VERSION}"
    build = tiny.make_tiny_model

    def build_then_get_overtaken(output, **kwargs):
        build(output, **kwargs)
        shutil.copytree(output, winner)
        (winner / "winner").write_text("")
        return output

    monkeypatch.setattr(tiny, "make_tiny_model", build_then_get_overtaken)
    assert tiny_model_path() == str(winner)
    assert (winner / "winner").exists()
    assert [p.name for p in tmp_path.iterdir()] == [winner.name]


def test_load_processor_falls_back_for_hub_layout(tiny_dir, tmp_path):
    """A hub checkpoint names the stock Qwen3VLProcessor and ships a video processor config (needs torchvision)."""
    hub = tmp_path / "hub"
    shutil.copytree(tiny_dir, hub)
    image_processor = json.loads((hub / "processor_config.json").read_text())["image_processor"]
    (hub / "processor_config.json").unlink()
    (hub / "preprocessor_config.json").write_text(
        json.dumps({**image_processor, "processor_class": "Qwen3VLProcessor"})
    )
    video = {"video_processor_type": "Qwen3VLVideoProcessor", "processor_class": "Qwen3VLProcessor"}
    (hub / "video_preprocessor_config.json").write_text(json.dumps(video))
    tokenizer_config = json.loads((hub / "tokenizer_config.json").read_text())
    (hub / "tokenizer_config.json").write_text(
        json.dumps({**tokenizer_config, "processor_class": "Qwen3VLProcessor"})
    )
    processor = load_processor(str(hub))
    assert type(processor.image_processor).__name__ == "Qwen2VLImageProcessorPil"
    assert processor.apply_chat_template(
        _messages(), add_generation_prompt=True, enable_thinking=False, tokenize=False
    )


def test_cli_make_tiny_model(tmp_path):
    from clap_lightning.cli import main

    main(["make-tiny-model", "--output", str(tmp_path / "cli"), "--architecture", "qwen2_5_vl"])
    assert json.loads((tmp_path / "cli" / "config.json").read_text())["model_type"] == "qwen2_5_vl"


def test_small_size_rotates_whole_heads_and_micro_keeps_qwen35s_share(processor):
    """Qwen3.5 rotates a quarter of its 256-wide heads (32 frequencies); on 32-wide heads that leaves 4, so the
    ``small`` model rotates them whole (16 frequencies over t/h/w as 8/4/4) and ``micro`` stays as it was."""
    from clap_lightning.tiny.configs import model_config_for

    small = model_config_for("qwen3_5", processor.tokenizer, size="small").text_config.rope_parameters
    micro = model_config_for("qwen3_5", processor.tokenizer, size="micro").text_config.rope_parameters
    assert (small["partial_rotary_factor"], small["mrope_section"]) == (1.0, [8, 4, 4])
    assert (micro["partial_rotary_factor"], micro["mrope_section"]) == (0.25, [2, 1, 1])


@pytest.mark.parametrize(
    "size, hidden, layers, linear_value_heads, vision_depth, billions",
    [
        ("0.8B", 1024, 24, 16, 12, (0.8, 0.9)),
        ("2B", 2048, 24, 16, 24, (2.0, 2.4)),
        ("4B", 2560, 32, 32, 24, (4.3, 4.7)),
    ],
)
def test_released_sizes_have_the_model_cards_shapes(
    size, hidden, layers, linear_value_heads, vision_depth, billions
):
    """The released Qwen3.5 configs, built on the meta device (no memory): every fourth layer full attention,
    248,320 tied vocabulary rows, and a parameter count within the model card's rounded size."""
    from backbones.qwen3_5 import QWEN3_5_SIZES
    from clap_lightning.tiny.real_sizes import REAL_SIZES, real_size_config
    from clap_lightning.tiny.tokenizer import train_tokenizer

    assert list(REAL_SIZES) == list(QWEN3_5_SIZES)  # the same names as the hub backbone's sizes
    config = real_size_config(size, train_tokenizer("qwen3_5", seed=0))
    text = config.text_config
    assert (text.hidden_size, text.num_hidden_layers, text.linear_num_value_heads) == (
        hidden,
        layers,
        linear_value_heads,
    )
    assert text.layer_types[:4] == ["linear_attention"] * 3 + ["full_attention"]
    assert text.layer_types.count("full_attention") == layers // 4
    assert (text.head_dim, text.vocab_size, text.rope_parameters["mrope_section"]) == (
        256,
        248320,
        [11, 11, 10],
    )
    assert config.vision_config.depth == vision_depth and config.vision_config.out_hidden_size == hidden
    with torch.device("meta"):
        model = AutoModelForImageTextToText.from_config(config)
    assert model.get_output_embeddings().weight is model.get_input_embeddings().weight  # tied
    count = sum(p.numel() for p in model.parameters()) / 1e9
    assert billions[0] <= count <= billions[1]


def test_released_size_folder_holds_no_weights(tmp_path):
    """A released size writes its config, tokenizer and the released processor's minimum, not gigabytes of
    random weights (the backbone builds them from the config)."""
    path = make_tiny_model(str(tmp_path / "real"), size="0.8B")
    names = sorted(p.name for p in (tmp_path / "real").iterdir())
    assert "config.json" in names and not any(n.endswith(".safetensors") for n in names)
    register_processors()
    processor = AutoProcessor.from_pretrained(path)
    assert processor.image_processor.size["shortest_edge"] == 256 * 256
    with open(os.path.join(path, "config.json")) as handle:
        assert json.load(handle)["text_config"]["hidden_size"] == 1024


def test_released_sizes_fail_clearly(tmp_path):
    with pytest.raises(
        ValueError, match="'0.8B' is a released Qwen3.5 size: it needs architecture 'qwen3_5'"
    ):
        make_tiny_model(str(tmp_path / "a"), architecture="qwen3_vl", size="0.8B")
    with pytest.raises(
        ValueError,
        match=r"'1B' is not a model size; choose a tiny one \(micro, small, keen, wide\) or a released",
    ):
        tiny_model_path(size="1B")
    with pytest.raises(ValueError, match="248320 vocabulary rows, not 4096"):
        make_tiny_model(str(tmp_path / "b"), size="2B", vocab_size=4096)


def test_keen_and_wide_grow_one_tower_of_small(processor):
    """``keen`` is ``small`` with a larger vision tower (192 wide, 4 blocks) and ``wide`` is ``small`` with a text
    tower twice as wide: each changes one tower's parameters and leaves the other's as ``small`` has them (the merger between
    them, sized by both, apart), and
    all three keep 16 image tokens at 128 px."""
    from clap_lightning.tiny.configs import image_processor_for, model_config_for

    def towers(size: str) -> tuple[int, int]:
        with torch.device("meta"):
            model = AutoModelForImageTextToText.from_config(
                model_config_for("qwen3_5", processor.tokenizer, size=size)
            )
        visual = model.model.visual
        vision = sum(p.numel() for p in visual.parameters())
        merger = sum(p.numel() for p in visual.merger.parameters())
        return vision - merger, sum(p.numel() for p in model.parameters()) - vision

    small, keen, wide = towers("small"), towers("keen"), towers("wide")
    assert keen[1] == small[1] and keen[0] > 2 * small[0]
    assert wide[0] == small[0] and wide[1] > 2 * small[1]
    for size in ("small", "keen", "wide"):
        assert image_processor_for("qwen3_5", size).size["shortest_edge"] == 128 * 128
