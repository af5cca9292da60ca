"""The Qwen-VL processor's outputs computed in torch (``clap_lightning.qwen_vl_inputs``): equal to the processor's
on frames it keeps at their size, the processor itself everywhere else, and off for good after a difference."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from clap_lightning.actions import ActionStats
from clap_lightning.collate import PromptBuilder
from clap_lightning.representations import ClapRepresentation, Vla0Representation

INSTRUCTIONS = ["put the bowl on the plate", "open the top drawer of the cabinet", "pick up the ketchup"]


@functools.cache
def _processor(architecture: str):
    """The small tiny model's processor (128 px minimum: the quickstart's frames are kept at size)."""
    from backbones import TinyBackbone

    return TinyBackbone(architecture=architecture, size="small").processor


@pytest.fixture(params=["qwen3_5", "qwen3_vl"])
def small_processor(request):
    return _processor(request.param)


def _images(count: int, side: int = 128, seed: int = 0) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return [
        torch.randint(0, 256, (3, side, side), dtype=torch.uint8, generator=generator) for _ in range(count)
    ]


def _states(count: int, seed: int = 0) -> list[np.ndarray]:
    return list(np.random.default_rng(seed).uniform(-1, 1, (count, 8)))


def _assert_equal(fast, reference) -> None:
    (rows, vision), (ref_rows, ref_vision) = fast, reference
    assert len(rows) == len(ref_rows)
    for row, ref in zip(rows, ref_rows, strict=True):
        assert set(row) == set(ref)
        for key in ref:
            assert row[key].dtype == ref[key].dtype and torch.equal(row[key], ref[key]), key
    assert set(vision) == set(ref_vision)
    assert torch.equal(vision["image_grid_thw"], ref_vision["image_grid_thw"])
    assert vision["pixel_values"].dtype == ref_vision["pixel_values"].dtype
    torch.testing.assert_close(vision["pixel_values"], ref_vision["pixel_values"], rtol=0, atol=1e-5)


@pytest.mark.parametrize(
    "architecture, representation",
    [
        ("qwen3_5", ClapRepresentation()),
        ("qwen3_5", Vla0Representation()),
        ("qwen3_vl", Vla0Representation()),
    ],
    ids=["qwen3_5-clap", "qwen3_5-vla0", "qwen3_vl-vla0"],  # CLAP's <think> needs Qwen3.5's chat template
)
def test_fast_inputs_equal_the_processor_and_skip_it_once_checked(architecture, representation, monkeypatch):
    small_processor = _processor(architecture)
    stats = ActionStats((-1.0,) * 8, (1.0,) * 8)
    builder = PromptBuilder(small_processor, representation, state_stats=stats)
    processor_encode = builder._processor_encode
    images, states = _images(3), _states(3)
    first = builder.encode(images, INSTRUCTIONS, states)  # the first batch of a size: both ways, compared
    users = [builder.user_text(i, s) for i, s in zip(INSTRUCTIONS, states, strict=True)]
    _assert_equal(first, processor_encode(images, users))
    assert first[1]["image_grid_thw"].tolist() == [[1, 8, 8]] * 3  # 128 px, 16 px patches: kept at size
    assert int((first[0][0]["input_ids"] == small_processor.image_token_id).sum()) == 16

    def refused(*args):
        raise AssertionError("the processor ran after the check")

    monkeypatch.setattr(builder, "_processor_encode", refused)
    others = ["put the cream cheese in the bowl", "turn on the stove and put the moka pot on it"]
    images, states = _images(2, seed=1), _states(2, seed=1)
    got = builder.encode(images, others, states)
    users = [builder.user_text(i, s) for i, s in zip(others, states, strict=True)]
    _assert_equal(got, processor_encode(images, users))


def test_frames_the_processor_enlarges_are_resized_as_its_pil_backend_does(small_processor, monkeypatch):
    builder = PromptBuilder(small_processor, Vla0Representation())
    images = _images(2, side=96)  # below the 128 px minimum: the processor enlarges them (bicubic, PIL)
    got = builder.encode(images, INSTRUCTIONS[:2])
    assert builder._fast.checked((tuple(images[0].shape), builder._frame))
    _assert_equal(got, builder._processor_encode(images, INSTRUCTIONS[:2]))
    assert got[1]["image_grid_thw"].tolist() == [[1, 8, 8]] * 2


def test_what_the_fast_path_cannot_reproduce_takes_the_processor(small_processor, monkeypatch):
    builder = PromptBuilder(small_processor, Vla0Representation())
    calls = []
    processor_encode = builder._processor_encode
    monkeypatch.setattr(builder, "_processor_encode", lambda *a: calls.append(1) or processor_encode(*a))
    builder._fast.pil_resample = None  # a torchvision-backend processor resizes with its own kernels
    images = _images(2, side=96)
    assert builder._fast.encode(images, builder._frame, INSTRUCTIONS[:2]) is None
    builder.encode(images, INSTRUCTIONS[:2])
    builder.encode(images, INSTRUCTIONS[:2])
    assert len(calls) == 2
    # a user turn with outer whitespace is rendered by the template, not framed
    builder.encode(_images(1), [" put the bowl on the plate "])
    assert len(calls) == 3
    builder.encode(_images(1), ["put the bowl on the plate"])  # first of its size: both ways
    builder.encode(_images(1), ["put the bowl on the plate"])
    assert len(calls) == 4


def test_a_difference_turns_the_fast_path_off_with_a_warning_naming_it(small_processor):
    builder = PromptBuilder(small_processor, Vla0Representation())
    builder._fast.mean = builder._fast.mean + 0.01  # as a processor normalising differently would
    images = _images(2)
    with pytest.warns(UserWarning, match=r"fast Qwen-VL input path differs .*pixel_values differ by up to"):
        got = builder.encode(images, INSTRUCTIONS[:2])
    _assert_equal(got, builder._processor_encode(images, INSTRUCTIONS[:2]))
    assert not builder._fast.enabled
    assert builder._fast.encode(images, builder._frame, INSTRUCTIONS[:2]) is None


def test_other_families_are_not_taken_for_qwen_vl():
    from types import SimpleNamespace

    from clap_lightning.qwen_vl_inputs import QwenVLInputs

    assert not QwenVLInputs.supports(SimpleNamespace(image_processor=None))
    assert not QwenVLInputs.supports(SimpleNamespace(image_processor=SimpleNamespace(patch_size=14)))
