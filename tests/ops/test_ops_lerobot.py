"""LeRobotSource on small LeRobot-format datasets written here: v2.1 and v3.0 layouts, PNG images and MP4 video."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from clap_lightning.data.lerobot import LeRobotSource
from tests.conftest import random_episode

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
CAMERAS = ("observation.images.image", "observation.images.wrist_image")
TASKS = ["put the bowl on the plate", "open the drawer"]


def frame(episode: int, step: int, camera: int, size: int = 16) -> np.ndarray:
    """A flat colour that identifies (episode, step, camera): survives lossy video coding."""
    value = 20 + 10 * step + 60 * episode
    image = np.full((size, size, 3), value, dtype=np.uint8)
    image[..., 2] = 40 + 100 * camera
    return image


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


def _encode_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    av = pytest.importorskip("av")
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=fps)
        stream.width, stream.height, stream.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        stream.options = {"g": "2", "qscale": "2"}
        for image in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
        container.mux(stream.encode())


def write_lerobot(
    root: Path,
    version: str,
    episodes: list[np.ndarray],
    video: bool = False,
    fps: int = 10,
    stats: bool = True,
) -> Path:
    """A LeRobot-format dataset with two cameras, ``action``, per-frame ``task_index`` (v2.1 or v3.0 layout)."""
    camera_dtype = "video" if video else "image"
    features = {
        **{
            key: {"dtype": camera_dtype, "shape": [16, 16, 3], "names": ["height", "width", "channel"]}
            for key in CAMERAS
        },
        "observation.state": {"dtype": "float32", "shape": [8], "names": None},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        **{
            k: {"dtype": "int64", "shape": [1], "names": None}
            for k in ("frame_index", "episode_index", "index", "task_index")
        },
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    }
    v3 = version == "v3.0"
    info = {
        "codebase_version": version,
        "fps": fps,
        "chunks_size": 1000,
        "total_episodes": len(episodes),
        "features": features,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        if v3
        else "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": (
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
            if v3
            else "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        )
        if video
        else None,
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    if stats:
        actions = np.concatenate(episodes)
        (root / "meta" / "stats.json").write_text(
            json.dumps({"action": {"min": actions.min(0).tolist(), "max": actions.max(0).tolist()}})
        )
    rows, episode_rows, start = [], [], 0
    video_frames = {key: [] for key in CAMERAS}
    for e, actions in enumerate(episodes):
        task = e % len(TASKS)
        episode_rows.append({"episode_index": e, "tasks": [TASKS[task]], "length": len(actions)})
        for t, action in enumerate(actions):
            row = {
                "action": action.tolist(),
                "observation.state": [0.0] * 8,
                "timestamp": t / fps,
                "frame_index": t,
                "episode_index": e,
                "index": start + t,
                "task_index": task,
            }
            for c, key in enumerate(CAMERAS):
                if video:
                    video_frames[key].append(frame(e, t, c))
                else:
                    row[key] = {"bytes": _png(frame(e, t, c)), "path": None}
            rows.append(row)
        if v3:
            episode_rows[-1].update(
                {
                    "data/chunk_index": 0,
                    "data/file_index": 0,
                    "dataset_from_index": start,
                    "dataset_to_index": start + len(actions),
                }
            )
            for key in CAMERAS:
                episode_rows[-1].update(
                    {
                        f"videos/{key}/chunk_index": 0,
                        f"videos/{key}/file_index": 0,
                        f"videos/{key}/from_timestamp": start / fps,
                    }
                )
        elif video:
            for key in CAMERAS:
                _encode_video(
                    root / "videos" / "chunk-000" / key / f"episode_{e:06d}.mp4", video_frames[key], fps
                )
                video_frames[key] = []
        start += len(actions)
    if v3:
        # many episodes per file; rows deliberately shuffled within the file to test the frame_index sort
        order = np.random.default_rng(0).permutation(len(rows))
        _write_parquet(root / "data" / "chunk-000" / "file-000.parquet", [rows[i] for i in order])
        _write_parquet(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet", episode_rows)
        _write_parquet(
            root / "meta" / "tasks.parquet", [{"task_index": i, "task": t} for i, t in enumerate(TASKS)]
        )
        if video:  # one concatenated video per camera; episodes located by from_timestamp
            for key in CAMERAS:
                _encode_video(root / "videos" / key / "chunk-000" / "file-000.mp4", video_frames[key], fps)
    else:
        for e in range(len(episodes)):
            _write_parquet(
                root / "data" / "chunk-000" / f"episode_{e:06d}.parquet",
                [r for r in rows if r["episode_index"] == e],
            )
        (root / "meta" / "episodes.jsonl").write_text("\n".join(json.dumps(r) for r in episode_rows))
        (root / "meta" / "tasks.jsonl").write_text(
            "\n".join(json.dumps({"task_index": i, "task": t}) for i, t in enumerate(TASKS))
        )
    return root


def _write_parquet(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), path)


EPISODES = [random_episode(6, seed=0), random_episode(4, seed=1), random_episode(5, seed=2)]


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
@pytest.mark.parametrize("video", [False, True], ids=["images", "video"])
def test_reads_episodes_actions_tasks_and_frames(tmp_path, version, video):
    source = LeRobotSource(str(write_lerobot(tmp_path / "ds", version, EPISODES, video=video)))
    infos = source.episodes()
    assert [i.length for i in infos] == [6, 4, 5]
    assert [i.instruction for i in infos] == [TASKS[0], TASKS[1], TASKS[0]]
    for e, actions in enumerate(EPISODES):
        np.testing.assert_array_equal(source.actions(e), actions)
    for e, t in [(0, 0), (0, 5), (1, 3), (2, 0), (2, 4), (1, 0)]:  # out of order: seeks back and forth
        agentview, wrist = source.frames(e, t)
        assert agentview.shape == (16, 16, 3) and agentview.dtype == np.uint8
        tolerance = 4 if video else 0  # lossy codec (< 5: neighbouring frames differ by 10)
        assert np.abs(agentview.astype(int) - frame(e, t, 0)).max() <= tolerance, (e, t)
        assert np.abs(wrist.astype(int) - frame(e, t, 1)).max() <= tolerance, (e, t)
    assert source.camera_size() == 16  # as info.json declares the frames (the checkpoint records it)


def test_statistics_from_data_or_meta_and_a_clear_error_without_them(tmp_path):
    from clap_lightning.data.datamodule import ActionChunkDataModule

    with_stats = write_lerobot(tmp_path / "a", "v3.0", EPISODES)
    expected = np.concatenate(EPISODES)
    for stats_from in ("data", "meta"):
        data = ActionChunkDataModule(LeRobotSource(str(with_stats), stats_from=stats_from), cache_stats=False)
        np.testing.assert_allclose(data.action_stats().min, expected.min(0), rtol=1e-6)
        np.testing.assert_allclose(data.action_stats().max, expected.max(0), rtol=1e-6)
    without = write_lerobot(tmp_path / "b", "v2.1", EPISODES, stats=False)
    data = ActionChunkDataModule(LeRobotSource(str(without), stats_from="meta"))
    with pytest.raises(FileNotFoundError, match=r"stats\.json does not exist .*stats_from: data"):
        data.action_stats()
    computed = ActionChunkDataModule(LeRobotSource(str(without)))  # the default computes them
    np.testing.assert_allclose(computed.action_stats().max, expected.max(0), rtol=1e-6)
    assert (without / "data" / "chunk-000" / "action_stats.json").is_file()  # cached beside the data


def test_wrong_keys_and_folders_name_what_exists(tmp_path):
    root = write_lerobot(tmp_path / "ds", "v2.1", EPISODES[:1])
    with pytest.raises(
        ValueError,
        match=r"'observation.images.top' is not an image/video feature; available: \['observation.images.image'",
    ):
        LeRobotSource(str(root), camera_keys=["observation.images.top", CAMERAS[1]]).episodes()
    with pytest.raises(
        ValueError,
        match=r"action_key 'actions' is not a feature; float features: \['action', 'observation.state'\]",
    ):
        LeRobotSource(str(root), action_key="actions").episodes()
    with pytest.raises(FileNotFoundError, match="is not a LeRobot dataset"):
        LeRobotSource(str(tmp_path)).episodes()
    with pytest.raises(ValueError, match=r"episodes \[7\] are not in"):
        LeRobotSource(str(root), episodes=[0, 7]).episodes()


def test_trains_through_the_datamodule_with_workers(tmp_path, tiny_backbone):
    """Samples from a v3.0 video dataset reach the collator in DataLoader workers (handles reopened per worker)."""
    from types import SimpleNamespace

    from clap_lightning.data.datamodule import ActionChunkDataModule
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.representations import Vla0Representation

    root = write_lerobot(tmp_path / "ds", "v3.0", EPISODES, video=True)
    data = ActionChunkDataModule(
        LeRobotSource(str(root)),
        image=ImagePreprocessing(image_size=32),
        batch_size=4,
        num_workers=2,
    )
    # the module served, as a trainer gives it: its representation's format cuts the chunks (collation stubbed)
    module = SimpleNamespace(representation=Vla0Representation(), collator=None)
    data.trainer = SimpleNamespace(lightning_module=module, world_size=1, global_rank=0)
    data.setup("fit")
    data.collate_fns = {"train": lambda samples: samples}
    batches = list(data.train_dataloader())
    assert sum(len(b) for b in batches) == 15
    assert {s["instruction"] for b in batches for s in b} == set(TASKS)
