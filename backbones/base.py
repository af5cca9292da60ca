"""The backbone interface: a HF vision-language model, its processor, and everything model-specific the
training and decoding code asks of it (inputs, hidden states, LM head, image exchange, the decoding cache)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import nn


def vision_input_names(processor) -> tuple[str, ...]:
    """The processor outputs that describe images (its image processor's ``model_input_names``)."""
    names = getattr(getattr(processor, "image_processor", None), "model_input_names", None)
    return tuple(names) if names else ("pixel_values",)


class Backbone(nn.Module, ABC):
    """A vision-language model with its processor.

    Training calls ``hidden_states`` and applies ``output_embeddings`` only at supervised positions (full
    logits over a 248k vocabulary are the largest tensor of a step); inference calls ``generate`` or the fast
    decoder, which feeds the model through a cache from ``decoding_cache`` and rolls rejected drafts back with
    ``rollback``. Which processor outputs the model takes (``input_names``) and which of them describe images
    (``vision_input_names``) come from the processor (HF's ``model_input_names``). A new architecture family is
    a subclass overriding what differs, plus a YAML.
    """

    model: nn.Module
    processor: object

    @property
    @abstractmethod
    def end_of_turn_token(self) -> str:
        """The token that ends the assistant's turn (generation stops there)."""

    @abstractmethod
    def hidden_states(self, **inputs) -> torch.Tensor:
        """Last-layer hidden states, B×T×H, for processor inputs (ids, masks, vision tensors)."""

    @abstractmethod
    def output_embeddings(self) -> nn.Module:
        """The LM head mapping hidden states to vocabulary logits."""

    def permute_images(self, inputs: dict, order: list[int]) -> dict | None:
        """Processor inputs whose row ``i`` sees the image of row ``order[i]`` (text unchanged), or None when the
        images cannot be exchanged (e.g. rows with different image sizes). Used to measure how much the model
        relies on what it sees (``val/vision_gap``)."""
        return None

    def image_rows(self, inputs: dict) -> list[torch.Tensor] | None:
        """Each row's image inputs as one tensor (equal tensors: the same picture), or None when ``permute_images``
        cannot exchange them. ``val/vision_gap`` swaps images only between rows whose pictures differ."""
        return None

    def generate(self, **kwargs) -> torch.Tensor:
        return self.model.generate(**kwargs)

    @property
    def input_names(self) -> tuple[str, ...]:
        """The processor outputs the model's forward takes."""
        names = getattr(self.processor, "model_input_names", None)
        return tuple(names) if names else ("input_ids", "attention_mask", "pixel_values")

    @property
    def vision_input_names(self) -> tuple[str, ...]:
        """The inputs that describe images (per image, not per token: never padded with the text)."""
        return vision_input_names(self.processor)

    def model_inputs(self, batch: dict) -> dict:
        """The entries of a batch the model takes."""
        return {k: batch[k] for k in self.input_names if k in batch}

    def decoding_cache(self):
        """A fresh KV cache for the fast decoder's prefill (``transformers.DynamicCache`` of the model's config)."""
        from transformers import DynamicCache

        return DynamicCache(config=self.model.config)

    def start_recording(self, cache, max_rollback: int) -> None:
        """After the prefill: make ``cache`` keep what rolling back up to ``max_rollback`` tokens needs
        (transformers' past recording: per-token recurrent states and conv windows of linear-attention layers)."""
        cache.activate_past_recording(recurrent_states_to_keep=max_rollback)

    def rollback(self, cache, rejected: list[int], contiguous: bool = False) -> None:
        """Drop each row's last ``rejected[b]`` tokens from a recording cache (attention layers by the smallest
        count: the decoder masks the rest out); ``contiguous`` copies views left by cropping (compiled decoding)."""
        from backbones.cache import make_contiguous, rollback

        rollback(cache, rejected)
        if contiguous:
            make_contiguous(cache)

    @property
    def tokenizer(self):
        return getattr(self.processor, "tokenizer", self.processor)
