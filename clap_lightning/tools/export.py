"""A policy → a standard HF model folder plus ``action_config.json``: what ``export`` writes.

The folder loads with ``AutoModelForImageTextToText.from_pretrained`` alone (weights, config, generation config,
processor, chat template; LoRA merged). ``action_config.json`` holds what acting needs beyond the model: the
representation spec, the action statistics and units, the image preprocessing and the horizon.
``Policy.from_pretrained(folder)`` (or ``Policy.from_checkpoint(folder)``) loads it back.
"""

from __future__ import annotations

from pathlib import Path

from clap_lightning.spec import ACTION_CONFIG, checkpoint_digest, read_export_config, write_export_config

__all__ = ["ACTION_CONFIG", "DTYPES", "export_policy", "load_action_config"]


DTYPES = ("float32", "bfloat16", "float16")  # what the weights may be cast to


def export_policy(
    policy,
    output: str,
    checkpoint: str,
    dtype: str | None = None,
    results: str | None = None,
    training_config: str | None = None,
) -> str:
    """Write a policy loaded from ``checkpoint`` as a plain Hugging Face model folder with a model card.

    Args:
        policy: the ``Policy`` (its LoRA adapters, if any, are merged into the written weights).
        output: the folder to write (created; files in it are overwritten).
        checkpoint: the Lightning checkpoint the policy was loaded from (the card reads its training counters).
        dtype: cast the weights (one of ``DTYPES``); None keeps the checkpoint's.
        results: an ``evaluate`` results file for the card's per-suite table, or None.
        training_config: the fit's ``config.yaml``, quoted in the card, or None.

    Returns:
        The output folder.
    """
    import torch

    from clap_lightning.tools.model_card import model_card

    if dtype is not None and dtype not in DTYPES:
        raise ValueError(f"export dtype {dtype!r} is not one of {list(DTYPES)}")
    out = Path(output)
    model = policy.backbone.model
    if hasattr(model, "merge_and_unload"):  # peft: fold the adapters into the weights
        model = model.merge_and_unload()
    if dtype is not None:
        model = model.to(getattr(torch, dtype))
    out.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out)
    policy.backbone.processor.save_pretrained(out)
    weight_dtype = str(next(model.parameters()).dtype).removeprefix("torch.")
    # the spec's backbone is what it was trained as (informative: loading uses this folder's HF model)
    write_export_config(
        out,
        policy.spec(),
        horizon=policy.horizon,
        action_dim=policy.representation.action_dim,
        end_of_turn_token=policy.backbone.end_of_turn_token,
        dtype=weight_dtype,
        source_checkpoint=Path(checkpoint).name,  # the file's name: a local path says nothing to a reader
        source_checkpoint_digest=checkpoint_digest(checkpoint),
    )
    # memory-mapped: the card needs the training counters, not a second read of the weights
    counters = torch.load(checkpoint, map_location="cpu", weights_only=False, mmap=True)
    counters.pop("state_dict", None)
    card = model_card(
        policy,
        counters,
        checkpoint,
        out.resolve().name,
        results=results,
        training_config=training_config,
    )
    (out / "README.md").write_text(card)
    return str(out)


def load_action_config(folder: str | Path) -> dict:
    """Read an export's ``action_config.json`` (the policy spec and the export's own fields)."""
    return read_export_config(folder)[1]
