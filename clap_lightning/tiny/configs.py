"""Sizes of the tiny models per architecture: small enough to build, train and generate on one CPU."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

HEAD_DIM = 32


@dataclass(frozen=True)
class TinySize:
    """The sizes of one tiny model (text tower heads are 32 wide; KV heads are half the query heads).

    Args:
        hidden: text hidden size.
        layers: text layers (for qwen3_5 every 4th is full attention, the others gated DeltaNet).
        vision_hidden: vision tower width.
        vision_depth: vision tower blocks.
        vision_heads: vision attention heads.
        layer_pattern: text layer types for qwen3_5, ``L`` gated DeltaNet (linear attention) and ``F`` full
            attention, repeated over ``layers`` (Qwen3.5's checkpoints: ``LLLF``).
        min_image_side: the image processor enlarges smaller images to this many pixels square (Qwen3.5's
            checkpoints: 256, so 64 image tokens); smaller gives fewer image tokens.
        rotary_fraction: share of each 32-wide head that is rotated (Qwen3.5's ``partial_rotary_factor``:
            0.25 of its 256-wide heads, 32 frequencies). On a 32-wide head 0.25 leaves 4 frequencies, too few
            for the model to tell the 56 integers' positions apart; 1.0 gives 16.
    """

    hidden: int
    layers: int
    vision_hidden: int
    vision_depth: int
    vision_heads: int
    layer_pattern: str = "LLLF"
    min_image_side: int = 256
    rotary_fraction: float = 0.25

    def to_dict(self) -> dict:
        values = asdict(self)
        if self.rotary_fraction == 0.25:
            values.pop("rotary_fraction")  # sizes defined before the option keep their cache folders
        return values


SMALL = TinySize(
    hidden=128,
    layers=4,
    vision_hidden=128,
    vision_depth=2,
    vision_heads=4,
    layer_pattern="LFFF",
    min_image_side=128,
    rotary_fraction=1.0,
)
"""The quickstart's and the benchmarks' tiny size."""


SIZES: dict[str, TinySize] = {
    # ≈ 1 M parameters: the unit tests' model; fast, but too small a vision tower to tell frames apart.
    "micro": TinySize(hidden=128, layers=4, vision_hidden=32, vision_depth=2, vision_heads=2),
    # The smallest that learns to act in the simulator on a CPU (the quickstart; see the README). One gated-
    # DeltaNet layer then full attention (the hybrid cache stays exercised; DeltaNet's CPU reference kernel costs
    # several times a full-attention layer), 16 image tokens at 128 px, and fully rotary heads: with 4 frequencies
    # it memorised its demos' 56-integer chunks slower and lost its place in them when generating
    # (docs/learning.md).
    "small": SMALL,
    # `small` with a vision tower 1.5x as wide and twice as deep (docs/learning.md, "Which tiny size learns most per
    # CPU-minute: `small`": at small's training time it learnt less).
    "keen": replace(SMALL, vision_hidden=192, vision_depth=4, vision_heads=6),
    # `small` with a text tower twice as wide (8 heads; the same section).
    "wide": replace(SMALL, hidden=256),
}
"""Named tiny sizes (``TinyBackbone(size=...)``)."""


def tiny_size(size: str) -> TinySize:
    if size not in SIZES:
        raise ValueError(f"{size!r} is not a tiny model size; choose one of {', '.join(SIZES)}")
    return SIZES[size]


def model_config_for(architecture: str, tokenizer, vocab_size: int | None = None, size: str = "micro"):
    """Return the transformers config of the tiny model for `architecture`, wired to `tokenizer`'s token ids.

    Args:
        architecture: "qwen3_5", "qwen3_vl" or "qwen2_5_vl".
        tokenizer: The tiny tokenizer (for the special-token ids and the vocabulary size).
        vocab_size: Rows of embedding / lm_head; defaults to `len(tokenizer)` rounded up to a multiple of 64.
        size: a name in `SIZES`.
    """
    dims = tiny_size(size)
    hidden, heads = dims.hidden, dims.hidden // HEAD_DIM
    n_tokens = len(tokenizer)
    if vocab_size is None:
        vocab_size = -(-n_tokens // 64) * 64
    elif vocab_size < n_tokens:
        raise ValueError(f"vocab_size={vocab_size} is smaller than the tiny tokenizer ({n_tokens} tokens)")
    ids = {
        t: tokenizer.convert_tokens_to_ids(t) for t in tokenizer.all_special_tokens + ["<think>", "</think>"]
    }
    token_ids = dict(
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )
    text = dict(
        vocab_size=vocab_size,
        hidden_size=hidden,
        intermediate_size=2 * hidden,
        num_hidden_layers=dims.layers,
        num_attention_heads=heads,
        num_key_value_heads=max(1, heads // 2),
        head_dim=HEAD_DIM,
        max_position_embeddings=4096,
        eos_token_id=ids["<|im_end|>"],
        pad_token_id=ids["<|endoftext|>"],
        bos_token_id=None,
        tie_word_embeddings=False,
    )
    vision = dict(
        depth=dims.vision_depth,
        hidden_size=dims.vision_hidden,
        intermediate_size=2 * dims.vision_hidden,
        num_heads=dims.vision_heads,
        patch_size=16,
        spatial_merge_size=2,
        temporal_patch_size=2,
        out_hidden_size=hidden,
    )
    if architecture == "qwen3_5":
        from transformers import Qwen3_5Config

        # Partial rotary: 32 * 0.25 = 8 rotary dims = 4 frequencies split over (t, h, w) by mrope_section
        # [2, 1, 1], scaled with the rotated share (1.0: 16 frequencies, [8, 4, 4]).
        scale = round(dims.rotary_fraction / 0.25)
        if scale * 0.25 != dims.rotary_fraction or not 1 <= scale <= 4:
            raise ValueError(
                f"rotary_fraction must be a multiple of 0.25 up to 1, got {dims.rotary_fraction}"
            )
        text.update(
            layer_types=[
                "full_attention"
                if dims.layer_pattern[i % len(dims.layer_pattern)] == "F"
                else "linear_attention"
                for i in range(dims.layers)
            ],
            linear_conv_kernel_dim=4,
            linear_key_head_dim=HEAD_DIM,
            linear_value_head_dim=HEAD_DIM,
            linear_num_key_heads=max(1, heads // 2),
            linear_num_value_heads=heads,
            rope_parameters=dict(
                rope_type="default",
                rope_theta=10_000_000.0,
                partial_rotary_factor=dims.rotary_fraction,
                mrope_section=[2 * scale, scale, scale],
                mrope_interleaved=True,
            ),
        )
        vision.update(num_position_embeddings=64)
        return Qwen3_5Config(text_config=text, vision_config=vision, tie_word_embeddings=False, **token_ids)
    if architecture == "qwen3_vl":
        from transformers import Qwen3VLConfig

        text.update(
            rope_parameters=dict(
                rope_type="default", rope_theta=5_000_000.0, mrope_section=[6, 5, 5], mrope_interleaved=True
            )
        )
        vision.update(num_position_embeddings=64, deepstack_visual_indexes=[dims.vision_depth - 1])
        return Qwen3VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=False, **token_ids)
    if architecture == "qwen2_5_vl":
        from transformers import Qwen2_5_VLConfig

        text.pop("head_dim")  # Qwen2.5-VL derives it: hidden / heads = 32.
        text.update(
            rope_parameters=dict(rope_type="default", rope_theta=1_000_000.0, mrope_section=[4, 6, 6])
        )
        vision.update(patch_size=14, window_size=112, fullatt_block_indexes=[dims.vision_depth - 1])
        return Qwen2_5_VLConfig(
            text_config=text, vision_config=vision, tie_word_embeddings=False, **token_ids
        )
    raise ValueError(f"{architecture!r} is not a supported tiny architecture")


def image_processor_for(architecture: str, size: str = "micro"):
    """Return the torchvision-free image processor with the real checkpoints' settings for `architecture`.

    Args:
        architecture: "qwen3_5", "qwen3_vl" or "qwen2_5_vl".
        size: a name in `SIZES` (its ``min_image_side``; Qwen2.5-VL keeps its own minimum) or in
            ``real_sizes.REAL_SIZES`` (the released processor's minimum).
    """
    from clap_lightning.tiny.real_sizes import MIN_IMAGE_SIDE, REAL_SIZES

    side = MIN_IMAGE_SIDE if size in REAL_SIZES else tiny_size(size).min_image_side
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    if architecture == "qwen2_5_vl":
        clip_mean, clip_std = [0.48145466, 0.4578275, 0.40821073], [0.26862954, 0.26130258, 0.27577711]
        return Qwen2VLImageProcessorPil(
            patch_size=14,
            merge_size=2,
            temporal_patch_size=2,
            image_mean=clip_mean,
            image_std=clip_std,
            size={"shortest_edge": 56 * 56, "longest_edge": 28 * 28 * 16384},
        )
    return Qwen2VLImageProcessorPil(
        patch_size=16,
        merge_size=2,
        temporal_patch_size=2,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
        size={"shortest_edge": side * side, "longest_edge": 16777216},
    )
