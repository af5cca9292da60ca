"""Model FLOPs of one training step, counted per part, and the device peaks they are divided by (MFU / HFU).

A dense matmul costs 2 FLOPs per weight per row it is applied to, forward; a trained weight costs 6 (forward,
input gradient, weight gradient). Counted per part, each over the rows it really sees:

- the text decoder's non-embedding weights, over every text position (image placeholders included: the decoder
  processes them);
- the vision tower's weights, over every image patch (``pixel_values`` rows), not over text positions;
- the LM head (tied to the embedding in Qwen3.5), over the positions whose logits are computed: the supervised
  ones for the chunked / supervised loss, every position for ``model(**batch, labels=...)``;
- the embedding lookup, none (a gather).

A frozen part costs 2 (forward) when nothing before it needs gradients (the vision tower), 4 when gradients
must flow through it to trainable weights before it. Attention's sequence-quadratic terms are left out
(≈ 1 % at these lengths). MFU divides these model FLOPs by the device's dense peak; HFU adds what the hardware
really runs on top, here the forward recomputed under gradient checkpointing (one more forward of the decoder).
"""

from __future__ import annotations

import torch

# Dense (no sparsity) bf16 / fp16 tensor-core peaks in TFLOPS, by the exact name torch.cuda.get_device_name()
# reports; a name not listed gets no MFU rather than a guess.
PEAK_TFLOPS = {
    "NVIDIA H100 80GB HBM3": 989.0,  # SXM5
    "NVIDIA H100 PCIe": 756.0,
    "NVIDIA H100 NVL": 835.0,
    "NVIDIA H200": 989.0,  # SXM
    "NVIDIA H200 NVL": 835.0,
    "NVIDIA A100-SXM4-80GB": 312.0,
    "NVIDIA A100-SXM4-40GB": 312.0,
    "NVIDIA A100 80GB PCIe": 312.0,
    "NVIDIA A100-PCIE-40GB": 312.0,
}


def peak_tflops(device_name: str, dtype: str) -> float | None:
    """The dense half-precision peak of exactly this device, or None (unknown device, or float32)."""
    if dtype not in ("bfloat16", "float16"):
        return None
    return PEAK_TFLOPS.get(device_name.strip())


def _parts(model: torch.nn.Module) -> dict[str, list[torch.nn.Parameter]]:
    """Parameters by part: vision tower, LM head / embedding (one tensor when tied), the rest (text decoder)."""
    head = model.get_output_embeddings().weight
    embedding = model.get_input_embeddings().weight
    parts: dict[str, list[torch.nn.Parameter]] = {"vision": [], "text": []}
    for name, parameter in model.named_parameters():
        if parameter is head or parameter is embedding:
            continue
        parts["vision" if ".visual." in f".{name}" else "text"].append(parameter)
    parts["head"] = [head]
    return parts


def step_flops(
    model: torch.nn.Module,
    batch: dict,
    head_positions: int,
    gradient_checkpointing: bool = False,
) -> dict[str, float]:
    """Model and hardware FLOPs of one training step on ``batch`` (``input_ids``, ``attention_mask``,
    ``pixel_values``) with the LM head applied at ``head_positions`` positions."""
    parts = _parts(model)

    def size(name: str) -> int:
        return sum(p.numel() for p in parts[name])

    def trained(name: str) -> bool:
        return any(p.requires_grad for p in parts[name])

    text_rows = int(batch["attention_mask"].sum())
    patches = int(batch["pixel_values"].shape[0]) if "pixel_values" in batch else 0
    forward = {
        "vision": 2 * size("vision") * patches,
        "text": 2 * size("text") * text_rows,
        "head": 2 * size("head") * head_positions,
    }
    # trained: forward + input and weight gradients (3 forwards); frozen decoder and head still pass gradients
    # back to what is trained before them (2); the frozen vision tower, first in the graph, only runs forward.
    factor = {
        "vision": 3 if trained("vision") else 1,
        "text": 3 if trained("text") else 2,
        "head": 3 if trained("head") else 2,
    }
    model_flops = sum(forward[k] * factor[k] for k in forward)
    recomputed = forward["text"] if gradient_checkpointing else 0
    return {
        "model_flops": float(model_flops),
        "hardware_flops": float(model_flops + recomputed),
        "vision_parameters": size("vision"),
        "text_parameters": size("text"),
        "head_parameters": size("head"),
        "patches": patches,
        "text_positions": text_rows,
        "head_positions": head_positions,
    }
