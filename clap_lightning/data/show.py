"""``python -m clap_lightning show-data --configs '[CONFIG]'``: training samples as the model sees them, in one HTML page.

For each sample: the tiled, augmented image the processor receives, the rendered prompt (system turn, image
tokens, instruction, state), the target the loss is on (the assistant turn) and the model's input for it (with
masked representations, integers replaced by ``?``).
"""

from __future__ import annotations

import base64
import html
import io
import re
from pathlib import Path

import numpy as np

IGNORE = -100


def _png(image) -> str:
    from PIL import Image

    array = image.permute(1, 2, 0).numpy() if hasattr(image, "permute") else np.asarray(image)
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(array.astype(np.uint8))).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _collapse_image_tokens(text: str) -> str:
    """``<|image_pad|>`` × N → one marker with the count (the page stays readable)."""
    return re.sub(
        r"((<\|image_pad\|>)+)", lambda m: f"<|image_pad|> × {m.group(1).count('<|image_pad|>')}", text
    )


def samples_as_the_model_sees_them(cli_args: list[str], samples: int, split: str, seed: int) -> list[dict]:
    """Build the config's model and data (no training), collate ``samples`` samples of ``split``; per sample its
    image, name, prompt, target and input texts."""
    import torch

    from clap_lightning.collate import Collator
    from clap_lightning.lightning_cli import build_cli

    cli = build_cli(cli_args, run=False)
    module, data = cli.model, cli.datamodule
    data.setup("fit")
    metadata = data.metadata()
    module.metadata = metadata
    train = split == "train"
    dataset = data._dataset(train=train)
    if len(dataset) == 0:
        raise ValueError(f"show-data: the {split} split has no samples (data.val_episodes / data.val_source)")
    picks = np.random.default_rng(seed).choice(len(dataset), size=min(samples, len(dataset)), replace=False)
    collator: Collator = module.collator(train=train)
    collator.reseed(seed)
    tokenizer = collator.tokenizer
    out = []
    torch.manual_seed(seed)
    for index in sorted(picks.tolist()):
        sample = dataset[index]
        batch = collator([sample])
        ids, labels = batch["input_ids"][0], batch["labels"][0]
        supervised = labels != IGNORE
        first = int(supervised.nonzero()[0]) if supervised.any() else len(ids)
        out.append(
            {
                "name": sample["name"],
                "image": sample["image"],
                "prompt": _collapse_image_tokens(tokenizer.decode(ids[:first])),
                "target": tokenizer.decode(labels[supervised]),
                "input": tokenizer.decode(ids[first:]),
            }
        )
    return out


def render_page(rows: list[dict], title: str) -> str:
    parts = [
        "<!doctype html><meta charset='utf-8'>",
        f"<title>{html.escape(title)}</title>",
        "<style>body{font-family:sans-serif;margin:20px}td{vertical-align:top;padding:8px;border-top:1px solid #ccc}"
        "pre{white-space:pre-wrap;font-size:12px;margin:0;max-width:720px}img{image-rendering:pixelated}"
        ".masked{background:#fde2e2}</style>",
        f"<h2>{html.escape(title)}</h2>",
        "<table><tr><th>image the processor receives</th><th>prompt / target (loss) / model input</th></tr>",
    ]
    for row in rows:
        image = row["image"]
        width = int(image.shape[-1])
        masked = row["input"] != row["target"]
        input_html = html.escape(row["input"]).replace("?", "<b class='masked'>?</b>")
        parts.append(
            "<tr><td>"
            f"<b>{html.escape(row['name'])}</b><br><img width='{2 * width}' src='data:image/png;base64,{_png(image)}'>"
            "</td><td>"
            f"<b>prompt</b><pre>{html.escape(row['prompt'])}</pre>"
            f"<b>target (the loss is on these tokens)</b><pre>{html.escape(row['target'])}</pre>"
            + (
                f"<b>model input for the target (masked)</b><pre>{input_html}</pre>"
                if masked
                else "<i>model input = target (no masking in this sample)</i>"
            )
            + "</td></tr>"
        )
    parts.append("</table>")
    return "\n".join(parts)


def show_data(
    configs: list[str],
    output: str = "show_data.html",
    samples: int = 8,
    split: str = "train",
    seed: int = 0,
    overrides: list[str] | None = None,
) -> str:
    """Render training samples as the model sees them into one HTML page.

    Args:
        configs: the fit config file(s), as given to ``fit --config`` (later ones override earlier ones).
        output: the HTML file to write (images embedded).
        samples: how many samples (drawn at random with ``seed``).
        split: ``train`` (with the training augmentation and masking) or ``val``.
        seed: which samples, and their augmentation and masking.
        overrides: further ``fit`` arguments, e.g. ``["--data.batch_size=2"]``.

    Returns:
        The written page's path.
    """
    if split not in ("train", "val"):
        raise ValueError(f"show-data --split must be train or val, got {split!r}")
    if samples < 1:
        raise ValueError(f"show-data --samples must be >= 1, got {samples}")
    for file in configs:
        if not Path(file).is_file():
            raise FileNotFoundError(f"show-data --configs: {file!r} does not exist")
    args = [a for file in configs for a in ("--config", file)] + list(overrides or [])
    rows = samples_as_the_model_sees_them(args, samples, split, seed)
    page = render_page(rows, f"{len(rows)} {split} samples of {', '.join(configs)}")
    path = Path(output)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page)
    print(f"show-data: {len(rows)} samples -> {path}")
    return str(path)
