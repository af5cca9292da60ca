"""The training step's FLOPs, counted per part over the rows each part sees, and the exact-name device peaks."""

from __future__ import annotations

import torch

from benchmarks.flops import peak_tflops, step_flops


def test_each_part_is_counted_over_its_own_rows(tiny_backbone):
    model = tiny_backbone.model
    batch = {"attention_mask": torch.ones(2, 30, dtype=torch.long), "pixel_values": torch.zeros(64, 12)}
    counted = step_flops(model, batch, head_positions=10)
    vision, text, head = (counted[f"{k}_parameters"] for k in ("vision", "text", "head"))
    everything = {p.data_ptr(): p.numel() for p in model.parameters()}
    embedding = model.get_input_embeddings().weight
    tied = embedding is model.get_output_embeddings().weight
    # every weight in exactly one part, the embedding lookup (when untied from the head) in none
    assert vision + text + head == sum(everything.values()) - (0 if tied else embedding.numel())
    assert vision > 0 and text > 0 and head == model.get_output_embeddings().weight.numel()
    assert (counted["patches"], counted["text_positions"], counted["head_positions"]) == (64, 60, 10)
    assert counted["model_flops"] == 6 * (vision * 64 + text * 60 + head * 10)  # all trained
    assert counted["hardware_flops"] == counted["model_flops"]
    checkpointed = step_flops(model, batch, head_positions=10, gradient_checkpointing=True)
    assert (
        checkpointed["hardware_flops"] - checkpointed["model_flops"] == 2 * text * 60
    )  # the recomputed forward
    for p in model.parameters():  # a frozen backbone (e.g. LoRA elsewhere): vision forward only, the rest 4x
        p.requires_grad_(False)
    try:
        frozen = step_flops(model, batch, head_positions=10)
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
    assert frozen["model_flops"] == 2 * vision * 64 + 4 * (text * 60 + head * 10)


def test_device_peaks_are_looked_up_by_exact_name():
    assert peak_tflops("NVIDIA H100 80GB HBM3", "bfloat16") == 989.0
    assert peak_tflops("NVIDIA H100 PCIe", "bfloat16") == 756.0  # not the SXM peak
    assert peak_tflops("NVIDIA H200", "float16") == 989.0
    assert peak_tflops("NVIDIA H100 80GB HBM3", "float32") is None
    assert peak_tflops("NVIDIA H100 something new", "bfloat16") is None  # unknown: no MFU, not a guess
    assert peak_tflops("cpu", "bfloat16") is None
