"""show-data's page as a browser lays it out: the README's command writes it, headless Chromium at 1400 px measures
it and takes a screenshot (skipped without Chromium; Debian: ``apt-get install chromium``, as scripts/install.sh)."""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from clap_lightning.data.show import FRAME_WIDTH
from tests.conftest import random_episode, write_libero_hdf5

CHROMIUM = next(
    (path for name in ("chromium", "chromium-browser", "google-chrome") if (path := shutil.which(name))), None
)
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="needs a headless Chromium (apt-get install chromium)"
)
WINDOW = (1400, 1000)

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


def _show_data(tmp_path: Path, tiny_model_dir: str) -> Path:
    """README: ``show-data --configs '[configs/qwen3_5-0.8b-vla0.yaml]'``, on the tiny model and a LIBERO task file
    with the long name LIBERO gives it; the held-out split, whose frames are not augmented."""
    from clap_lightning.commands.show_data import show_data

    data = tmp_path / "data" / "libero" / "libero_spatial"
    data.mkdir(parents=True)
    task = "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"
    write_libero_hdf5(data / f"{task}_demo.hdf5", [random_episode(12, s) for s in range(4)], size=128)
    overrides = [
        f"--model.backbone.init_args.model_name_or_path={tiny_model_dir}",
        f"--data.source.init_args.files=[{data}]",
    ]
    config = str(Path(__file__).resolve().parents[2] / "configs" / "qwen3_5-0.8b-vla0.yaml")
    return Path(
        show_data([config], str(tmp_path / "show_data.html"), samples=2, split="val", overrides=overrides)
    )


def _chromium(page: Path, *options: str) -> str:
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    command += [
        f"--window-size={WINDOW[0]},{WINDOW[1]}",
        "--force-device-scale-factor=1",
        *options,
        page.as_uri(),
    ]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, check=True).stdout


def test_show_data_page_puts_an_enlarged_frame_beside_readable_text(tmp_path, tiny_model_dir):
    import base64
    import io

    from PIL import Image

    page = _show_data(tmp_path, tiny_model_dir)
    measured = page.with_name("measured.html")
    measured.write_text(page.read_text() + MEASURE)
    dom = _chromium(measured, "--dump-dom", "--virtual-time-budget=5000")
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
    _chromium(page, f"--screenshot={screenshot}")
    box = layout["samples"][0]["img"]
    first = re.search(r"base64,([A-Za-z0-9+/=]+)'", page.read_text()).group(1)
    with Image.open(io.BytesIO(base64.b64decode(first))) as frame, Image.open(screenshot) as shot:
        assert shot.size == WINDOW and frame.size == (224, 224)
        frame, shot = frame.convert("RGB"), shot.convert("RGB")
        for x, y in [
            (0, 0),
            (37, 150),
            (111, 111),
            (200, 20),
            (223, 223),
        ]:  # drawn where the browser placed it
            scale = box["width"] / frame.width
            at = (int(box["left"] + (x + 0.5) * scale), int(box["top"] + (y + 0.5) * scale))
            assert shot.getpixel(at) == frame.getpixel((x, y)), (x, y)
