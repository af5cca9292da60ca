"""``python -m clap_lightning export``: a checkpoint → a standard HF model folder plus ``action_config.json``.

The folder loads with ``AutoModelForImageTextToText.from_pretrained`` alone (weights, config, generation config,
processor, chat template; LoRA merged). ``action_config.json`` holds what acting needs beyond the model: the
representation spec, the action statistics and units, the image preprocessing and the horizon.
``Policy.from_pretrained(folder)`` (or ``Policy.from_checkpoint(folder)``) loads it back.
"""

from __future__ import annotations

import json
from pathlib import Path

from clap_lightning.spec import ACTION_CONFIG, read_export_config, write_export_config

__all__ = ["ACTION_CONFIG", "export", "load_action_config"]


def export(
    checkpoint: str,
    output: str,
    dtype: str | None = None,
    overwrite: bool = False,
    results: str | None = None,
    training_config: str | None = None,
) -> str:
    """Write a trained checkpoint as a plain Hugging Face model folder with a model card (``README.md``).

    Args:
        checkpoint: a Lightning checkpoint written by ``fit``.
        output: the folder to write (created).
        dtype: cast the weights (``float32``, ``bfloat16``, ``float16``); None keeps the checkpoint's.
        overwrite: write into an existing non-empty folder.
        results: an ``evaluate`` results file: the card gets its per-suite table (95 % intervals) and protocol.
        training_config: the fit's ``config.yaml`` (LightningCLI writes it beside the logs), quoted in the card.

    Returns:
        The output folder.
    """
    import torch

    from clap_lightning.policy import Policy

    out = Path(output)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(
            f"export --output {output!r} is not empty; pass --overwrite true to write into it"
        )
    if Path(checkpoint).is_dir():
        raise ValueError(
            f"export --checkpoint {checkpoint!r} is a folder; give the .ckpt file written by fit"
        )
    for value, option in ((results, "results"), (training_config, "training_config")):
        if value is not None and not Path(value).is_file():
            raise FileNotFoundError(f"export --{option} {value!r} does not exist")
    if results is not None:
        try:
            json.loads(Path(results).read_text())["suites"]
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(
                f"export --results {results!r} is not an evaluate results file ({error!r})"
            ) from error
    policy = Policy.from_checkpoint(checkpoint)
    model = policy.backbone.model
    if hasattr(model, "merge_and_unload"):  # peft: fold the adapters into the weights
        model = model.merge_and_unload()
    if dtype is not None:
        dtypes = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
        if dtype not in dtypes:
            raise ValueError(f"export --dtype {dtype!r} is not one of {list(dtypes)}")
        model = model.to(dtypes[dtype])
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
        source_checkpoint=str(checkpoint),
    )
    from clap_lightning.inference.model_card import model_card

    # memory-mapped: the card needs the training counters, not a second read of the weights
    counters = torch.load(checkpoint, map_location="cpu", weights_only=False, mmap=True)
    counters.pop("state_dict", None)
    card = model_card(
        policy,
        counters,
        str(checkpoint),
        out.resolve().name,
        results=results,
        training_config=training_config,
    )
    (out / "README.md").write_text(card)
    return str(out)


def load_action_config(folder: str | Path) -> dict:
    """Read an export's ``action_config.json`` (the policy spec and the export's own fields)."""
    return read_export_config(folder)[1]
