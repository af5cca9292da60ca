"""The backbone interface: a HF vision-language model, its processor, and the two calls training needs."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import nn


class Backbone(nn.Module, ABC):
    """A vision-language model with its processor.

    Training calls ``hidden_states`` and applies ``output_embeddings`` only at supervised positions (full
    logits over a 248k vocabulary are the largest tensor of a step); inference calls ``generate``.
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

    def generate(self, **kwargs) -> torch.Tensor:
        return self.model.generate(**kwargs)

    @property
    def tokenizer(self):
        return getattr(self.processor, "tokenizer", self.processor)
