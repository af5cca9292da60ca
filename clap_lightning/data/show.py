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

    action_format = module.representation.action_format
    data.check_action_grid(action_format)  # before the statistics record demos
    data.setup("fit")
    metadata = data.metadata()
    module.metadata = metadata
    train = split == "train"
    dataset = data.dataset(train, action_format)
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


# One sample per row: the frame at a fixed, enlarged width beside a text column that takes the rest of the page
# (about 110 characters a line at 1400 px, so a target of 56 integers wraps into a few lines); long file names break
# anywhere inside the frame's column instead of widening it.
FRAME_WIDTH = 512
_STYLE = (
    "body{font-family:sans-serif;margin:20px;max-width:1800px}"
    f".sample{{display:grid;grid-template-columns:min({FRAME_WIDTH}px,40vw) minmax(0,1fr);gap:20px;"
    "padding:12px 0;border-top:1px solid #ccc}"
    ".frame img{width:100%;height:auto;image-rendering:pixelated;display:block}"
    ".name{font-size:13px;overflow-wrap:anywhere;margin:0 0 6px}.size{color:#666;font-size:12px}"
    ".text>b{display:block;margin:10px 0 2px;font-size:14px}.text>b:first-child{margin-top:0}"
    "pre{white-space:pre-wrap;overflow-wrap:anywhere;font-size:12px;line-height:1.35;margin:0;max-width:120ch}"
    ".text>p{font-size:14px;margin:10px 0 0}.masked{background:#fde2e2}"
)


def render_page(rows: list[dict], title: str) -> str:
    """One HTML page (images embedded) showing each row's frame beside its prompt, target and model input."""
    parts = [
        "<!doctype html><meta charset='utf-8'>",
        f"<title>{html.escape(title)}</title>",
        f"<style>{_STYLE}</style>",
        f"<h2>{html.escape(title)}</h2>",
    ]
    for row in rows:
        image = row["image"]
        height, width = int(image.shape[-2]), int(image.shape[-1])
        masked = row["input"] != row["target"]
        input_html = html.escape(row["input"]).replace("?", "<b class='masked'>?</b>")
        parts.append(
            "<section class='sample'><div class='frame'>"
            f"<p class='name'><b>{html.escape(row['name'])}</b></p>"
            f"<img alt='the image the processor receives' src='data:image/png;base64,{_png(image)}'>"
            f"<span class='size'>the image the processor receives, {width}×{height} px, shown enlarged</span>"
            "</div><div class='text'>"
            f"<b>prompt</b><pre>{html.escape(row['prompt'])}</pre>"
            f"<b>target (the loss is on these tokens)</b><pre class='target'>{html.escape(row['target'])}</pre>"
            + (
                f"<b>model input for the target (masked)</b><pre>{input_html}</pre>"
                if masked
                else "<p><i>model input = target (no masking in this sample)</i></p>"
            )
            + "</div></section>"
        )
    return "\n".join(parts)
