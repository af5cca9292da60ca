"""show-data's page as a browser lays it out: headless Chromium at 1400 px measures it and takes a screenshot
(skipped where no Chromium is installed; Debian: ``apt-get install chromium``, which scripts/install.sh does)."""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from clap_lightning.data.show import FRAME_WIDTH, render_page

CHROMIUM = next(
    (path for name in ("chromium", "chromium-browser", "google-chrome") if (path := shutil.which(name))), None
)
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="needs a headless Chromium (apt-get install chromium)"
)
WINDOW = (1400, 1000)
QUADRANTS = {(0, 0): (220, 30, 30), (0, 1): (30, 160, 40), (1, 0): (30, 60, 220), (1, 1): (240, 200, 20)}

# Appended to a copy of the page: the boxes the browser gave each part, as JSON in a <pre id=layout>.
MEASURE = """<script>
const box = e => { const r = e.getBoundingClientRect(); return {left: r.left, right: r.right, top: r.top,
  width: r.width, height: r.height}; };
const samples = [...document.querySelectorAll('.sample')].map(s => ({frame: box(s.querySelector('.frame')),
  name: box(s.querySelector('.name')), img: box(s.querySelector('img')), text: box(s.querySelector('.text')),
  target: box(s.querySelector('.target')),
  line: parseFloat(getComputedStyle(s.querySelector('.target')).lineHeight)}));
const out = document.createElement('pre'); out.id = 'layout';
out.textContent = JSON.stringify({samples, scroll_width: document.scrollingElement.scrollWidth});
document.body.appendChild(out);
</script>"""


def _frame() -> torch.Tensor:
    """A 224×224 frame of four coloured quadrants (C×H×W uint8, as the processor receives it)."""
    image = np.zeros((224, 224, 3), np.uint8)
    for (row, column), colour in QUADRANTS.items():
        image[row * 112 : (row + 1) * 112, column * 112 : (column + 1) * 112] = colour
    return torch.from_numpy(image).permute(2, 0, 1)


def _rows() -> list[dict]:
    name = (
        "data/libero/libero_spatial/pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_"
        "plate_demo.hdf5:demo_12:40"
    )
    target = " ".join(str(100 + (37 * i) % 900) for i in range(56)) + "<|im_end|>"  # VLA-0: 56 integers
    prompt = "<|im_start|>system\nAnalyze the input image and predict robot actions." + " More words." * 30
    masked = re.sub(r"\b(\d)\d*\b", "?", target, count=9)
    return [
        {"name": name, "image": _frame(), "prompt": prompt, "target": target, "input": i}
        for i in (masked, target)
    ]


def _chromium(page: Path, *options: str) -> str:
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    command += [
        f"--window-size={WINDOW[0]},{WINDOW[1]}",
        "--force-device-scale-factor=1",
        *options,
        page.as_uri(),
    ]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, check=True).stdout


def test_show_data_page_puts_an_enlarged_frame_beside_readable_text(tmp_path):
    from PIL import Image

    page = render_page(_rows(), "2 train samples of configs/qwen3_5-0.8b-vla0.yaml")
    (tmp_path / "measured.html").write_text(page + MEASURE)
    dom = _chromium(tmp_path / "measured.html", "--dump-dom", "--virtual-time-budget=5000")
    layout = json.loads(html.unescape(re.search(r"<pre id=\"layout\">(.*?)</pre>", dom, re.S).group(1)))
    assert len(layout["samples"]) == 2 and layout["scroll_width"] <= WINDOW[0]  # no sideways scrolling
    for sample in layout["samples"]:
        frame, name, img, text, target = (sample[k] for k in ("frame", "name", "img", "text", "target"))
        assert (img["width"], img["height"]) == (FRAME_WIDTH, FRAME_WIDTH)  # 224 px shown at 512
        assert (
            name["width"] <= frame["width"] and name["height"] >= 2 * 13
        )  # the name wraps: 2 lines of 13 px
        assert text["left"] >= frame["right"] + 20 and text["top"] == frame["top"]  # side by side
        assert text["width"] > 800 and round(target["height"] / sample["line"]) <= 3  # 56 integers: 3 lines
    screenshot = tmp_path / "show_data.png"
    _chromium(tmp_path / "measured.html", f"--screenshot={screenshot}")
    img = layout["samples"][0]["img"]
    with Image.open(screenshot) as shot:
        assert shot.size == WINDOW
        for (row, column), colour in QUADRANTS.items():  # the frame is drawn where the browser placed it
            x = img["left"] + (column + 0.5) * img["width"] / 2
            y = img["top"] + (row + 0.5) * img["height"] / 2
            assert shot.convert("RGB").getpixel((int(x), int(y))) == colour
