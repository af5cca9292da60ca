"""The Qwen-VL vision towers' patch embedding run as the matmul it is, not as a 3-D convolution."""

from __future__ import annotations

import types

import torch
import torch.nn.functional as F
from torch import nn

_PATCH_ATTRIBUTES = ("patch_size", "temporal_patch_size", "in_channels", "embed_dim")


def linear_patch_embeds(model: nn.Module) -> int:
    """Make every patch embedding of ``model`` whose ``Conv3d`` has its kernel as its stride (Qwen2.5-VL, Qwen3-VL,
    Qwen3.5) a linear layer over the flattened patch, with the same weights; returns how many it changed.

    The processor already cuts the image into patches of exactly the kernel's size, so the convolution applies
    its kernel once per patch: a matmul, whose backward is much cheaper on a CPU (docs/learning.md, "Where a
    training step's time goes"). The parameters and the state dict stay
    the convolution's, so checkpoints load either way; a projection replaced by something else (a LoRA wrapper)
    keeps the convolution.
    """
    changed = 0
    for module in model.modules():
        proj = getattr(module, "proj", None)
        if (
            type(proj) is nn.Conv3d
            and _patchwise(proj)
            and all(hasattr(module, a) for a in _PATCH_ATTRIBUTES)
        ):
            module.forward = types.MethodType(_linear_forward(type(module).forward), module)
            changed += 1
    return changed


def _patchwise(conv: nn.Conv3d) -> bool:
    return (
        tuple(conv.kernel_size) == tuple(conv.stride)
        and all(p == 0 for p in conv.padding)
        and all(d == 1 for d in conv.dilation)
        and conv.groups == 1
        and conv.padding_mode == "zeros"
    )


def _linear_forward(convolution_forward):
    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        if type(self.proj) is not nn.Conv3d:  # wrapped since (e.g. by peft): the wrapper's own forward
            return convolution_forward(self, hidden_states)
        weight = self.proj.weight
        patches = hidden_states.to(dtype=weight.dtype).reshape(-1, weight[0].numel())
        return F.linear(patches, weight.reshape(weight.shape[0], -1), self.proj.bias).view(-1, self.embed_dim)

    return forward
