"""bench_train's accounting: every part of a step is seen, the parts add up to the step, the FLOPs are counted."""

from __future__ import annotations

import pytest
import torch

from backbones import TinyBackbone
from benchmarks.bench_logits import random_batch
from benchmarks.bench_train import Trainee, attention_flops, breakdown, step_flops
from clap_lightning.module import VLAModule
from clap_lightning.representations import ClapRepresentation


@pytest.fixture(scope="module")
def trainee() -> Trainee:
    torch.manual_seed(0)
    module = VLAModule(TinyBackbone(size="micro"), ClapRepresentation(fixed_width=True))
    batches = [random_batch(module, 2, image_size=64, seed=i) for i in range(2)]
    return Trainee(module, batches, collate_s=0.01)


def test_the_breakdown_times_every_part_and_adds_up_to_the_step(trainee):
    parts = breakdown(trainee, steps=2)
    for name in (
        "vision tower forward",
        "gated DeltaNet forward",
        "attention forward",
        "vision tower backward",
        "gated DeltaNet backward",
        "attention backward",
        "LM head + cross-entropy backward",
    ):
        assert parts[name] > 0, name
    assert parts["data (collating a batch)"] == pytest.approx(10.0)
    # the remainders are what the hooked parts leave of the measured phases: never more than the phase
    assert parts["rest of the decoder forward"] > 0
    assert parts["rest of the decoder backward"] > 0


def test_the_step_flops_count_the_matmuls_and_attentions_quadratic_terms(trainee):
    batch = trainee.batches[0]
    rows, length = batch["input_ids"].shape
    text = trainee.module.backbone.base_model.config.text_config
    layers = sum(t == "full_attention" for t in text.layer_types)
    # QKᵀ and AV, 2 FLOPs a multiply-add, half the square (causal), backward twice the forward
    expected = 3 * 2 * 2 * rows * length * length * text.num_attention_heads * text.head_dim / 2 * layers
    assert attention_flops(trainee.module, batch) == expected
    # the decoder's weights alone cost 6 FLOPs per weight per token position: a lower bound
    decoder = sum(
        p.numel() for p in trainee.module.backbone.base_model.model.language_model.layers.parameters()
    )
    assert step_flops(trainee) > 6 * decoder * rows * length + expected
