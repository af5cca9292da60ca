"""A tiny randomly initialised backbone built offline: what the tests and the quickstart train."""

from __future__ import annotations

from backbones.hf import HFBackbone, LoraSettings
from clap_lightning.plugins import records_init_args


@records_init_args
class TinyBackbone(HFBackbone):
    """A tiny randomly initialised Qwen-architecture VLM, built into a local cache on first use.

    The model classes, tokenizer behaviour and chat template are the real architecture's, so everything
    that works on it works on the hub checkpoints; only the sizes and the (random) weights differ.

    Args:
        architecture: ``qwen3_5`` (the default backbones' architecture), ``qwen3_vl`` or ``qwen2_5_vl``.
        size: ``micro`` (≈ 1 M parameters; fast, for unit tests, but its vision tower is too small to tell
            camera frames apart), ``small`` (a vision tower that learns to see on a CPU: the quickstart's), or a
            released Qwen3.5 size, ``0.8B``, ``2B`` or ``4B`` (the checkpoints' config with random weights,
            built from the config on every load: for speed and memory measurements at the sizes users train).
        vocab_size: embedding rows (e.g. 248320 to measure memory at Qwen3.5's real vocabulary size; the
            released sizes always have it).
        dtype: weight dtype.
        lora: LoRA settings; None trains all weights.
        gradient_checkpointing: recompute activations in the backward pass.
        freeze_vision: keep the vision tower's weights fixed.
        pretrained: load the built (random) weights; False builds from the config only (the released sizes
            always are).
        attn_implementation: ``sdpa``, ``eager`` or None for the library's choice (as ``HFBackbone``).
    """

    def __init__(
        self,
        architecture: str = "qwen3_5",
        size: str = "micro",
        vocab_size: int | None = None,
        dtype: str = "float32",
        lora: LoraSettings | None = None,
        gradient_checkpointing: bool = False,
        freeze_vision: bool = False,
        pretrained: bool = True,
        attn_implementation: str | None = None,
    ) -> None:
        import contextlib

        import torch
        from transformers.utils import logging as hf_logging

        from clap_lightning.tiny import tiny_model_path
        from clap_lightning.tiny.real_sizes import REAL_SIZES

        # A released size's random weights are drawn where they will run: on a GPU that takes seconds, on
        # the CPU minutes.
        real = size in REAL_SIZES
        place = torch.device("cuda") if real and torch.cuda.is_available() else contextlib.nullcontext()
        shown = hf_logging.is_progress_bar_enabled()
        hf_logging.disable_progress_bar()  # "Loading weights" of a 1 M-parameter local model is only noise
        try:
            with place:
                super().__init__(
                    tiny_model_path(architecture, vocab_size, size),
                    dtype=dtype,
                    lora=lora,
                    gradient_checkpointing=gradient_checkpointing,
                    freeze_vision=freeze_vision,
                    attn_implementation=attn_implementation,
                    pretrained=pretrained and not real,  # no weights are written for those
                )
        finally:
            if shown:
                hf_logging.enable_progress_bar()
