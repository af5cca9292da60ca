"""Rolling a transformers KV cache back per row: what draft-and-verify decoding needs from a backbone's cache.

transformers crops a whole batch by one count (``Cache.crop``); rows of a batch accept different numbers of
drafted tokens, so linear-attention (gated-DeltaNet) layers are restored per row from the history that
``Cache.activate_past_recording`` keeps, and attention layers are cropped by the smallest count (the decoder masks
the rest of each row out with the attention mask).
"""

from __future__ import annotations

import torch


def rollback(cache, rejected: list[int]) -> None:
    """Drop each row's last ``rejected[b]`` tokens from a cache that records its past.

    Equal counts use transformers' ``Cache.crop``. Otherwise attention layers are cropped by the smallest count
    (the caller masks the rest out) and linear-attention layers are restored per row from their recorded
    history: the conv window ending before the rejected tokens, and the recurrent state before the first of them.
    """
    from transformers.cache_utils import DynamicLayer, LinearAttentionCacheLayerMixin

    low = min(rejected)
    if low == max(rejected):
        cache.crop(-low)
        return
    for layer in cache.layers:
        if isinstance(layer, LinearAttentionCacheLayerMixin):
            _restore_linear_rows(layer, rejected, low)
        if isinstance(layer, DynamicLayer):
            DynamicLayer.crop(layer, -low)


def make_contiguous(cache) -> None:
    """Replace the cache's non-contiguous tensors (views left by cropping) with contiguous copies."""
    for layer in cache.layers:
        for name in ("keys", "values"):
            tensor = getattr(layer, name, None)
            if isinstance(tensor, torch.Tensor) and not tensor.is_contiguous():
                setattr(layer, name, tensor.contiguous())
        for states in (getattr(layer, "conv_states", None), getattr(layer, "recurrent_states", None)):
            for i, tensor in (states or {}).items():
                if isinstance(tensor, torch.Tensor) and not tensor.is_contiguous():
                    states[i] = tensor.contiguous()


def _restore_linear_rows(layer, rejected: list[int], low: int) -> None:
    layer.cumulative_length_linear.sub_(low)
    for i in range(layer.number_of_states):
        if layer.is_conv_states_initialized[i]:
            full, width = layer.conv_states[i], layer.conv_kernel_size[i]
            end = full.shape[-1]
            layer.conv_states[i] = torch.stack(
                [full[b, :, end - r - width : end - r] for b, r in enumerate(rejected)]
            )
        if layer.is_recurrent_states_initialized[i]:
            history, current = layer.recurrent_states_history[i], layer.recurrent_states[i]
            layer.recurrent_states[i] = torch.stack(
                [history[-r][b] if r else current[b] for b, r in enumerate(rejected)]
            )
            layer.recurrent_states_history[i] = []
