"""Training samples as the model sees them, in one HTML page: what ``show-data`` writes.

For each sample: the tiled, augmented image the processor receives, the rendered prompt (system turn, image
tokens, instruction, state), the target the loss is on (the assistant turn) and the model's input for it (with
masked representations, integers replaced by ``?``).
"""

from __future__ import annotations

import base64
import html
import io
import re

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


def samples_as_the_model_sees_them(module, data, samples: int, split: str, seed: int) -> list[dict]:
    """Collate ``samples`` samples of ``split`` as a built module (``VLAModule``) and datamodule would train on
    them; per sample its image, name, prompt, target and input texts."""
    import torch

    data.setup("fit")
    metadata = data.metadata()
    module.metadata = metadata
    train = split == "train"
    dataset = data._dataset(train=train)
    if len(dataset) == 0:
        raise ValueError(f"show-data: the {split} split has no samples (data.val_episodes / data.val_source)")
    picks = np.random.default_rng(seed).choice(len(dataset), size=min(samples, len(dataset)), replace=False)
    collator = module.collator(train=train)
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
