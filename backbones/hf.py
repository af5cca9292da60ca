"""A generic backbone over ``AutoModelForImageTextToText`` + ``AutoProcessor`` (hub id or local folder)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import torch
from torch import nn

from backbones.base import Backbone
from backbones.patch_embed import linear_patch_embeds
from clap_lightning.plugins import records_init_args

log = logging.getLogger(__name__)

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


@dataclass
class LoraSettings:
    """LoRA adapters via peft (the rest of the model is frozen).

    Args:
        r: adapter rank.
        alpha: scaling numerator (``lora_alpha``).
        dropout: dropout on the adapter input.
        target_modules: module-name regex or list of names to adapt; the default covers the language model's
            attention, gated-DeltaNet and MLP projections and leaves the vision tower alone.
    """

    r: int = 16
    alpha: int = 32
    dropout: float = 0.0
    target_modules: str | list[str] = field(
        default=r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj|in_proj_qkv|in_proj_z|out_proj)"
    )


@records_init_args
class HFBackbone(Backbone):
    """Any Hugging Face image-text-to-text model.

    Args:
        model_name_or_path: hub id (e.g. ``Qwen/Qwen3.5-0.8B``) or a local folder saved by ``save_pretrained``.
        dtype: weight dtype: ``float32`` (use with ``precision: bf16-mixed``), ``bfloat16``, ``float16`` or ``auto``.
        attn_implementation: ``sdpa``, ``flash_attention_2``, ``eager`` or None for the library's choice.
        lora: LoRA settings; None fine-tunes all weights.
        gradient_checkpointing: recompute activations in the backward pass (less memory, more time).
        freeze_vision: keep the vision tower's weights fixed.
        pretrained: load the weights; False builds the architecture from its config only (checkpoint loading
            then fills the weights).
        processor_kwargs: extra ``AutoProcessor.from_pretrained`` arguments (e.g. ``min_pixels``).
        trust_remote_code: allow model code from the hub.
        revision: hub revision (branch, tag or commit) for reproducible loading.
    """

    def __init__(
        self,
        model_name_or_path: str,
        dtype: str = "float32",
        attn_implementation: str | None = None,
        lora: LoraSettings | None = None,
        gradient_checkpointing: bool = False,
        freeze_vision: bool = False,
        pretrained: bool = True,
        processor_kwargs: dict | None = None,
        trust_remote_code: bool = False,
        revision: str | None = None,
    ) -> None:
        super().__init__()
        if isinstance(lora, dict):  # from a checkpoint spec
            lora = LoraSettings(**lora)
        if dtype != "auto" and dtype not in _DTYPES:
            raise ValueError(f"backbone dtype {dtype!r} is not one of {['auto', *_DTYPES]}")
        from transformers import AutoConfig, AutoModelForImageTextToText

        from clap_lightning.processors import load_processor

        self.model_name_or_path = model_name_or_path
        from clap_lightning.console import quiet_kernel_fallbacks

        quiet_kernel_fallbacks()
        torch_dtype = "auto" if dtype == "auto" else _DTYPES[dtype]
        common = {"trust_remote_code": trust_remote_code, "revision": revision}
        self.processor = load_processor(model_name_or_path, **common, **(processor_kwargs or {}))
        kwargs = {
            "dtype": torch_dtype,
            **({"attn_implementation": attn_implementation} if attn_implementation else {}),
        }
        if pretrained:
            model = AutoModelForImageTextToText.from_pretrained(model_name_or_path, **common, **kwargs)
        else:
            config = AutoConfig.from_pretrained(model_name_or_path, **common)
            model = AutoModelForImageTextToText.from_config(
                config, **kwargs, trust_remote_code=trust_remote_code
            )
        linear_patch_embeds(model)
        if freeze_vision:
            vision = _vision_tower(model)
            if vision is None:
                raise ValueError(f"freeze_vision: found no vision tower in {type(model).__name__}")
            vision.requires_grad_(False)
        if gradient_checkpointing:
            model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
            model.config.use_cache = False
        if lora is not None:
            from peft import LoraConfig, get_peft_model

            if gradient_checkpointing:
                model.enable_input_require_grads()
            config = LoraConfig(
                r=lora.r, lora_alpha=lora.alpha, lora_dropout=lora.dropout, target_modules=lora.target_modules
            )
            model = get_peft_model(model, config)
        model.train()  # from_pretrained returns eval mode; Lightning switches to eval for validation itself
        self.model = model
        self.kernels = linear_attention_kernels(model.config)
        if self.kernels:
            log.info("%s linear-attention kernels: %s", type(model).__name__, self.kernels)

    @property
    def base_model(self) -> nn.Module:
        """The transformers model (under the peft wrapper when LoRA is on)."""
        return self.model.get_base_model() if hasattr(self.model, "get_base_model") else self.model

    @property
    def end_of_turn_token(self) -> str:
        tokenizer = self.tokenizer
        if "<|im_end|>" in tokenizer.get_vocab():
            return "<|im_end|>"
        return tokenizer.eos_token

    def hidden_states(self, **inputs) -> torch.Tensor:
        outputs = self.base_model.model(**inputs, use_cache=False, return_dict=True)
        return outputs.last_hidden_state

    def output_embeddings(self) -> nn.Module:
        return self.base_model.get_output_embeddings()

    def permute_images(self, inputs: dict, order: list[int]) -> dict | None:
        per_image = self._per_image(inputs, len(order))
        if per_image is None:
            return None
        return {**inputs, "pixel_values": per_image[list(order)].reshape(inputs["pixel_values"].shape)}

    def image_rows(self, inputs: dict) -> list[torch.Tensor] | None:
        grids = inputs.get("image_grid_thw")
        per_image = None if grids is None else self._per_image(inputs, len(grids))
        return None if per_image is None else list(per_image)

    @staticmethod
    def _per_image(inputs: dict, rows: int) -> torch.Tensor | None:
        # Qwen-VL processors flatten every image's patches into one `pixel_values` tensor, in row order, with
        # one (t, h, w) grid per image: rows exchange images when all grids are equal.
        grids = inputs.get("image_grid_thw")
        if grids is None or "pixel_values" not in inputs or len(grids) != rows:
            return None
        if not bool((grids == grids[0]).all()):
            return None
        pixels = inputs["pixel_values"]
        return pixels.reshape(rows, -1, *pixels.shape[1:])


def _vision_tower(model: nn.Module) -> nn.Module | None:
    inner = getattr(model, "model", model)
    for name in ("visual", "vision_tower", "vision_model"):
        module = getattr(inner, name, None) or getattr(model, name, None)
        if isinstance(module, nn.Module):
            return module
    return None


def linear_attention_kernels(config) -> dict[str, str]:
    """For a model with gated-DeltaNet layers (Qwen3.5), which kernel packages are importable (they are used on
    CUDA only): ``{"flash-linear-attention": "installed" | "missing", "causal-conv1d": ...}``; {} otherwise."""
    import importlib.util

    text = getattr(config, "text_config", config)
    if "linear_attention" not in (getattr(text, "layer_types", None) or []):
        return {}
    return {
        name: "installed" if importlib.util.find_spec(module) is not None else "missing"
        for name, module in (("flash-linear-attention", "fla"), ("causal-conv1d", "causal_conv1d"))
    }
