"""Episode videos: upright agentview beside the wrist camera, each frame captioned with the query that chose its
action (what the policy wrote, the parsed chunk's action, the query latency)."""

from __future__ import annotations

import os
import tempfile
import textwrap

import numpy as np

WIDTH = 768
"""Frames are enlarged (nearest neighbour, an integer factor) to about this width, so that captions are legible."""
CAPTION_LINES = 6


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def scale_for(width: int) -> int:
    return max(1, round(WIDTH / width))


def _note_at(notes: list[dict], step: int) -> tuple[int, dict | None]:
    """The query whose chunk the action of env step ``step`` came from (its index, its note)."""
    current, index = None, -1
    for i, note in enumerate(notes):
        if note["step"] <= step:
            current, index = note, i
    return index, current


def annotated_frames(result, fps: int = 20) -> np.ndarray:
    """The episode's frames with a caption panel under each: episode, step, outcome, and the current query's
    think text (CLAP) or integers, first action and latency."""
    from PIL import Image, ImageDraw

    frames = result.video
    notes = result.notes or []
    scale = scale_for(frames.shape[2])
    height, width = frames.shape[1] * scale, frames.shape[2] * scale
    font = _font(max(11, width // 60))
    line = int(font.size * 1.3) if hasattr(font, "size") else 14
    panel = line * (CAPTION_LINES + 1)
    chars = max(20, int(width / (0.55 * (font.size if hasattr(font, "size") else 11))))
    out = np.zeros((len(frames), height + panel, width, 3), dtype=np.uint8)
    outcome = "success" if result.success else "failure" if result.error is None else f"error: {result.error}"
    for t, frame in enumerate(frames):
        image = Image.new("RGB", (width, height + panel), (20, 20, 20))
        image.paste(Image.fromarray(frame).resize((width, height), Image.NEAREST), (0, 0))
        draw = ImageDraw.Draw(image)
        # frame t shows the state after t actions; the next action (step t) comes from the query at or before t
        index, note = _note_at(notes, t)
        lines = [
            f"{result.suite} task {result.task_id} episode {result.episode} · step {t}/{len(frames) - 1} · {outcome}"
        ]
        if note is not None:
            timing = f"{1000 * note['latency_s']:.0f} ms" if "latency_s" in note else "-"
            status = note.get("status", "")
            lines.append(f"query {index + 1}/{len(notes)} at step {note['step']} · {timing} · {status}")
            text = " ".join(str(note.get("text", "")).split())
            think = text.split("</think>")[0].replace("<think>", "").strip() if "</think>" in text else text
            if think:
                lines += textwrap.wrap(think, chars)[: CAPTION_LINES - 3]
            action = (
                note["chunk"][min(t - note["step"], len(note["chunk"]) - 1)] if t >= note["step"] else None
            )
            if action is not None:
                lines.append("action: " + " ".join(f"{a:+.2f}" for a in action))
        for i, text in enumerate(lines[:CAPTION_LINES]):
            draw.text((6, height + 4 + i * line), text, fill=(235, 235, 235), font=font)
        out[t] = np.asarray(image)
    return out


def write_mp4(frames: np.ndarray, path: str | None = None, fps: int = 20) -> str:
    """Write T×H×W×3 RGB frames as an mp4 (OpenCV comes with LIBERO); a temporary file when ``path`` is None."""
    import cv2

    if path is None:
        fd, path = tempfile.mkstemp(suffix=".mp4", prefix="rollout_")
        os.close(fd)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    height, width = frames.shape[1:3]
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write an mp4 to {path}")
    for frame in frames:
        writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def write_episode_video(result, path: str | None = None) -> str:
    """The captioned video of an episode recorded with ``record_video``."""
    if result.video is None:
        raise ValueError(f"episode {result.key} was run without record_video")
    return write_mp4(annotated_frames(result), path)
