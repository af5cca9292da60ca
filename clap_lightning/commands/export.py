"""``python -m clap_lightning export``: a checkpoint → a plain Hugging Face model folder with a model card."""

from __future__ import annotations

import json
from pathlib import Path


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
        results: an ``evaluate`` results file of this checkpoint (its digest, ``spec.checkpoint_digest``, is
            checked): the card gets its per-suite table (95 % intervals) and protocol.
        training_config: the fit's ``config.yaml`` (LightningCLI writes it beside the logs), quoted in the card.

    Returns:
        The output folder.
    """
    from clap_lightning.policy import Policy
    from clap_lightning.tools.export import DTYPES, export_policy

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
            data = json.loads(Path(results).read_text())
            data["suites"]
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(
                f"export --results {results!r} is not an evaluate results file ({error!r})"
            ) from error
        _check_results_policy(results, data.get("policy") or {}, checkpoint)
    if dtype is not None and dtype not in DTYPES:
        raise ValueError(f"export --dtype {dtype!r} is not one of {list(DTYPES)}")
    policy = Policy.from_checkpoint(checkpoint)
    return export_policy(
        policy, output, checkpoint, dtype=dtype, results=results, training_config=training_config
    )


def _check_results_policy(results: str, policy: dict, checkpoint: str) -> None:
    """Refuse a results file that is not this checkpoint's: the card would show another policy's success."""
    from clap_lightning.spec import checkpoint_digest

    digest = checkpoint_digest(checkpoint)
    if policy.get("kind") == "model" and policy.get("digest") == digest:
        return
    if policy.get("kind") != "model":
        what = f"of --policy {policy.get('kind')}"
    elif policy.get("digest") is None:
        what = f"of {policy.get('checkpoint')}, without a checkpoint digest (written before digests were recorded)"
    else:
        what = f"of another checkpoint ({policy.get('checkpoint')}, digest {policy['digest']})"
    raise ValueError(
        f"export --results {results!r} holds the evaluation {what}, not of --checkpoint {checkpoint!r} (digest "
        f"{digest}); evaluate this checkpoint (evaluate --checkpoint {checkpoint} --output ...) and pass that file"
    )
