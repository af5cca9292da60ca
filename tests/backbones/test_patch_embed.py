"""The vision towers' patch embedding as a matmul: the convolution's outputs and gradients, its state dict."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from backbones import TinyBackbone
from backbones.patch_embed import linear_patch_embeds


@pytest.mark.parametrize("architecture", ["qwen3_5", "qwen3_vl", "qwen2_5_vl"])
def test_the_patch_embedding_is_the_convolutions_matmul(architecture):
    torch.manual_seed(0)
    backbone = TinyBackbone(architecture=architecture)
    embed = backbone.base_model.model.visual.patch_embed
    assert "forward" in vars(embed)  # the backbone made it linear
    keys = set(backbone.base_model.state_dict())
    inputs = torch.randn(12, embed.proj.weight[0].numel())
    linear = embed(inputs)
    linear.square().sum().backward()
    linear_grad = embed.proj.weight.grad.clone()
    embed.proj.weight.grad = None
    convolution = type(embed).forward(embed, inputs)  # the class's own forward: the 3-D convolution
    convolution.square().sum().backward()
    torch.testing.assert_close(linear, convolution, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(linear_grad, embed.proj.weight.grad, rtol=1e-4, atol=1e-4)  # summation order
    assert set(backbone.base_model.state_dict()) == keys


def test_a_projection_wrapped_since_keeps_its_own_forward():
    class Wrapped(nn.Module):  # what a LoRA wrapper does: another module in the convolution's place
        def __init__(self, conv):
            super().__init__()
            self.conv, self.calls = conv, 0

        @property
        def weight(self):  # as peft's layers expose their base layer's
            return self.conv.weight

        def forward(self, x):
            self.calls += 1
            return self.conv(x)

    torch.manual_seed(0)
    backbone = TinyBackbone()
    embed = backbone.base_model.model.visual.patch_embed
    embed.proj = Wrapped(embed.proj)
    embed(torch.randn(4, embed.proj.conv.weight[0].numel()))
    assert embed.proj.calls == 1
    assert linear_patch_embeds(backbone.base_model) == 0  # nothing left to change
