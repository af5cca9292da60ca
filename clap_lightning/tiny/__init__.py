"""Tiny, randomly initialised Qwen-VL checkpoints built offline: the model every test and the quickstart use.

`make_tiny_model` writes a folder that `AutoModelForImageTextToText` and `AutoProcessor` (after
`clap_lightning.processors.register_processors()`) load with nothing downloaded; `tiny_model_path` builds it once
into a cache folder and returns its path.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

# Bump when the builder's output changes, so that cached folders are rebuilt.
BUILDER_VERSION = 1
ARCHITECTURES = ("qwen3_5", "qwen3_vl", "qwen2_5_vl")
_TEMPLATES = Path(__file__).parent / "templates"


def make_tiny_model(
    output: str,
    architecture: str = "qwen3_5",
    vocab_size: int | None = None,
    size: str = "micro",
    seed: int = 0,
    overwrite: bool = False,
) -> str:
    """Build a tiny random checkpoint (model, tokenizer, image processor, chat template) into a folder.

    Args:
        output: Folder to write; created if missing.
        architecture: One of "qwen3_5" (Qwen3_5ForConditionalGeneration), "qwen3_vl" (Qwen3VLForConditionalGeneration)
            or "qwen2_5_vl" (Qwen2_5_VLForConditionalGeneration).
        vocab_size: Rows of the embedding and lm_head; defaults to the tokenizer size rounded up to 64. Give the real
            vocabulary size (248320 for Qwen3.5) to measure logits memory at real scale; extra ids are never produced
            by the tokenizer.
        size: a tiny size (``micro``, ``small``) or a released Qwen3.5 size (``0.8B``, ``2B``, ``4B``: the
            config, tokenizer and processor only, no weights; the model is built from the config with random
            weights when loaded, for speed and memory measurements).
        seed: Seed of the weights and of the tokenizer corpus.
        overwrite: Replace `output` if it already holds files.

    Returns:
        The output folder.
    """
    _check_size(architecture, size)  # an unknown size fails before anything is written
    out = Path(output)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out} is not empty; pass overwrite=True (--overwrite true) to replace it")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)

    import torch
    from transformers import AutoModelForImageTextToText, GenerationConfig

    from clap_lightning.processors import processor_class_for, register_processors
    from clap_lightning.tiny.configs import image_processor_for, model_config_for
    from clap_lightning.tiny.real_sizes import REAL_SIZES, VOCAB_SIZE, real_size_config
    from clap_lightning.tiny.tokenizer import train_tokenizer

    tokenizer = train_tokenizer(architecture, seed=seed)
    ids = _ids(tokenizer)
    generation = GenerationConfig(
        eos_token_id=[ids["<|im_end|>"], ids["<|endoftext|>"]],
        pad_token_id=ids["<|endoftext|>"],
        do_sample=False,
        max_new_tokens=256,
    )
    if size in REAL_SIZES:  # gigabytes of random weights are not worth writing: built from the config instead
        if vocab_size not in (None, VOCAB_SIZE):
            raise ValueError(f"size {size!r} has Qwen3.5's {VOCAB_SIZE} vocabulary rows, not {vocab_size}")
        real_size_config(size, tokenizer).save_pretrained(out)
        generation.save_pretrained(out)
    else:
        config = model_config_for(architecture, tokenizer, vocab_size, size)
        with torch.random.fork_rng(devices=[]):  # seed the weights without touching the caller's generator
            torch.manual_seed(seed)
            model = AutoModelForImageTextToText.from_config(config, dtype=torch.float32)
        model.generation_config = generation
        model.save_pretrained(out)

    register_processors()
    chat_template = (_TEMPLATES / f"{architecture}.jinja").read_text()
    processor = processor_class_for(architecture)(
        image_processor=image_processor_for(architecture, size),
        tokenizer=tokenizer,
        chat_template=chat_template,
    )
    processor.save_pretrained(out)
    return str(out)


def tiny_model_path(architecture: str = "qwen3_5", vocab_size: int | None = None, size: str = "micro") -> str:
    """Return the cached tiny checkpoint folder for an architecture, building it on first use.

    The cache is `$CLAP_LIGHTNING_CACHE` or `~/.cache/clap_lightning`. Concurrent callers (pytest workers, DDP
    ranks) are safe: each builds into its own temporary folder and renames it into place atomically; a loser of the
    race discards its copy.

    Args:
        architecture: As in `make_tiny_model`.
        vocab_size: As in `make_tiny_model`.
        size: As in `make_tiny_model`.
    """
    dims = _check_size(architecture, size)
    root = Path(os.environ.get("CLAP_LIGHTNING_CACHE") or Path.home() / ".cache" / "clap_lightning")
    # The micro size keeps the folder name it had before sizes existed, so existing caches stay valid; other sizes
    # carry a digest of their dimensions, so that changing a size's definition builds a new folder.
    suffix = "" if size == "micro" else f"-{size}-{_digest(dims.to_dict())}"
    name = (
        f"tiny-{architecture}{suffix}"
        + (f"-vocab{vocab_size}" if vocab_size else "")
        + f"-v{BUILDER_VERSION}"
    )
    final = root / name
    if (final / "config.json").is_file():
        return str(final)
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=root))
    staging.chmod(0o755)  # mkdtemp makes it private; the cache is meant to be shared
    try:
        make_tiny_model(
            str(staging), architecture=architecture, vocab_size=vocab_size, size=size, overwrite=True
        )
        for file in staging.iterdir():
            file.chmod(0o644)  # safetensors writes its file private too
        try:
            # Atomic; fails when another process has already put its (complete) folder there.
            os.replace(staging, final)
        except OSError:
            if not (final / "config.json").is_file():
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return str(final)


def _digest(value: dict) -> str:
    import hashlib
    import json

    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()[:8]


def _check_size(architecture: str, size: str):
    """The dimensions of ``size`` (a tiny or a released size) for ``architecture``; a clear error otherwise."""
    _check_architecture(architecture)
    from clap_lightning.tiny.configs import SIZES, tiny_size
    from clap_lightning.tiny.real_sizes import REAL_SIZES

    if size in REAL_SIZES:
        if architecture != "qwen3_5":
            raise ValueError(f"size {size!r} is a released Qwen3.5 size: it needs architecture 'qwen3_5'")
        return REAL_SIZES[size]
    if size not in SIZES:
        raise ValueError(
            f"{size!r} is not a model size; choose a tiny one ({', '.join(SIZES)}) or a released Qwen3.5 "
            f"size ({', '.join(REAL_SIZES)})"
        )
    return tiny_size(size)


def _check_architecture(architecture: str) -> None:
    if architecture not in ARCHITECTURES:
        raise ValueError(
            f"{architecture!r} is not a supported tiny architecture; choose one of {', '.join(ARCHITECTURES)}"
        )


def _ids(tokenizer) -> dict[str, int]:
    return {t: tokenizer.convert_tokens_to_ids(t) for t in ("<|im_end|>", "<|endoftext|>")}
