"""Qwen3.5's released sizes (0.8B, 2B, 4B) as configs with random weights: for speed and memory measurements.

Speed and memory do not depend on the weights' values, so a model built from the released config measures what
the hub checkpoint would, with nothing downloaded. The sizes are those of the checkpoints' ``config.json`` (model
cards); the tokenizer is the tiny one (the vocabulary rows are the real 248,320 all the same).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

VOCAB_SIZE = 248_320
"""Rows of Qwen3.5's embedding and LM head."""


@dataclass(frozen=True)
class RealSize:
    """The text and vision sizes of one released Qwen3.5 checkpoint.

    Every size shares: heads 256 wide with a quarter rotated (mrope ``[11, 11, 10]``, interleaved, theta 1e7),
    three gated-DeltaNet layers then one full-attention layer (``LLLF``), DeltaNet heads 128 wide with a
    4-wide convolution, tied embeddings, and a vision tower of 16-pixel patches merged 2 × 2.

    Args:
        hidden: text hidden size.
        intermediate: text MLP width.
        layers: text layers.
        heads: full-attention query heads.
        kv_heads: full-attention key/value heads.
        linear_key_heads: gated-DeltaNet key heads.
        linear_value_heads: gated-DeltaNet value heads.
        vision_depth: vision tower blocks.
        vision_hidden: vision tower width.
        vision_intermediate: vision tower MLP width.
        vision_heads: vision attention heads.
    """

    hidden: int
    intermediate: int
    layers: int
    heads: int
    kv_heads: int
    linear_key_heads: int
    linear_value_heads: int
    vision_depth: int
    vision_hidden: int
    vision_intermediate: int
    vision_heads: int

    def to_dict(self) -> dict:
        return asdict(self)


REAL_SIZES: dict[str, RealSize] = {
    "0.8B": RealSize(
        hidden=1024, intermediate=3584, layers=24, heads=8, kv_heads=2, linear_key_heads=16,
        linear_value_heads=16, vision_depth=12, vision_hidden=768, vision_intermediate=3072, vision_heads=12,
    ),
    "2B": RealSize(
        hidden=2048, intermediate=6144, layers=24, heads=8, kv_heads=2, linear_key_heads=16,
        linear_value_heads=16, vision_depth=24, vision_hidden=1024, vision_intermediate=4096, vision_heads=16,
    ),
    "4B": RealSize(
        hidden=2560, intermediate=9216, layers=32, heads=16, kv_heads=4, linear_key_heads=16,
        linear_value_heads=32, vision_depth=24, vision_hidden=1024, vision_intermediate=4096, vision_heads=16,
    ),
}  # fmt: skip
"""``TinyBackbone(size=...)`` names for the released sizes (random weights, built from the config)."""

MIN_IMAGE_SIDE = 256
"""The released image processor's minimum (``min_pixels`` 65,536): 64 image tokens for a small frame."""


def real_size_config(size: str, tokenizer):
    """The ``Qwen3_5Config`` of a released size, wired to ``tokenizer``'s special-token ids.

    Args:
        size: a name in ``REAL_SIZES``.
        tokenizer: the tiny tokenizer (its ids for the image and end-of-turn tokens).
    """
    from transformers import Qwen3_5Config

    dims = REAL_SIZES[size]
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in tokenizer.all_special_tokens}
    if len(tokenizer) > VOCAB_SIZE:
        raise ValueError(f"the tokenizer has {len(tokenizer)} tokens, more than Qwen3.5's {VOCAB_SIZE} rows")
    text = dict(
        vocab_size=VOCAB_SIZE,
        hidden_size=dims.hidden,
        intermediate_size=dims.intermediate,
        num_hidden_layers=dims.layers,
        num_attention_heads=dims.heads,
        num_key_value_heads=dims.kv_heads,
        head_dim=256,
        layer_types=[
            "full_attention" if (i + 1) % 4 == 0 else "linear_attention" for i in range(dims.layers)
        ],
        linear_conv_kernel_dim=4,
        linear_key_head_dim=128,
        linear_value_head_dim=128,
        linear_num_key_heads=dims.linear_key_heads,
        linear_num_value_heads=dims.linear_value_heads,
        max_position_embeddings=262_144,
        rms_norm_eps=1e-6,
        rope_parameters=dict(
            rope_type="default",
            rope_theta=10_000_000.0,
            partial_rotary_factor=0.25,
            mrope_section=[11, 11, 10],
            mrope_interleaved=True,
        ),
        tie_word_embeddings=True,
        eos_token_id=ids["<|im_end|>"],
        pad_token_id=ids["<|endoftext|>"],
        bos_token_id=None,
    )
    vision = dict(
        depth=dims.vision_depth,
        hidden_size=dims.vision_hidden,
        intermediate_size=dims.vision_intermediate,
        num_heads=dims.vision_heads,
        patch_size=16,
        spatial_merge_size=2,
        temporal_patch_size=2,
        out_hidden_size=dims.hidden,
        num_position_embeddings=2304,
    )
    return Qwen3_5Config(
        text_config=text,
        vision_config=vision,
        tie_word_embeddings=True,
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )
