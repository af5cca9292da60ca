"""LeRobotDataset folders (format v2.0/v2.1 and v3.0: parquet + PNG images or MP4 videos) as an episode source.

Read with pyarrow (parquet), Pillow (PNG cells) and PyAV (video frames), not the ``lerobot`` package: at the
time of writing ``lerobot`` pins its own torch and torchvision. Install the readers with
``pip install pyarrow av`` (the ``[lerobot]`` extra).
"""

from __future__ import annotations

import io
import json
from collections import OrderedDict
from pathlib import Path

import numpy as np

from clap_lightning.actions import ActionStats
from clap_lightning.data.source import EpisodeInfo, EpisodeSource
from clap_lightning.observation import upright
from clap_lightning.plugins import records_init_args
from clap_lightning.sim.instruction import TASK_LANGUAGE, check_convention
from clap_lightning.template import ActionUnits

_CAMERA_DTYPES = ("image", "video")


def _pyarrow():
    try:
        import pyarrow.parquet as pq
    except ImportError as error:  # pragma: no cover - depends on the install
        raise ImportError(
            "LeRobotSource needs pyarrow: pip install 'pyarrow' (or the [lerobot] extra)"
        ) from error
    return pq


@records_init_args
class LeRobotSource(EpisodeSource):
    """Episodes of a local LeRobotDataset (``meta/info.json`` + ``data/`` parquet + images or ``videos/``).

    Both layouts are read: v2.x (one parquet and one MP4 per episode, ``meta/episodes.jsonl``,
    ``meta/tasks.jsonl``) and v3.0 (many episodes per file, ``meta/episodes/*/*.parquet``,
    ``meta/tasks.parquet``). The instruction of an episode is the task of its first frame.

    Orientation: frames must come out upright, as from every source. The LeRobot copies of LIBERO
    (``physical-intelligence/libero``, ``HuggingFaceVLA/libero``) are stored upright already; a dataset
    recorded from raw (upside-down) OpenGL frames needs ``rotate_180: true``.

    Args:
        root: the dataset folder (the one holding ``meta/``).
        camera_keys: the third-person and wrist camera features, in that order (``dtype`` image or video).
        action_key: the action feature (``action`` in LeRobot's convention, ``actions`` in openpi's copy).
        units: physical meaning of the actions (LIBERO's: 0.05 m and 0.5 rad per unit; gripper -1 open).
        episodes: episode indices to use (None for all), e.g. to hold some out with a second source.
        stats_from: ``data`` computes action min/max from the episodes; ``meta`` uses ``meta/stats.json``
            (an error if the file or its action entry is missing).
        video_tolerance_s: largest distance between a requested timestamp and the decoded video frame.
        rotate_180: the dataset stores upside-down frames: rotate them on read.
        instruction: the convention its task texts follow (the LIBERO copies carry ``task.language``:
            ``task_language``; ``bddl`` for BDDL texts); recorded in the checkpoint, checked by ``evaluate``.
        state_key: column of the proprioceptive state, read when the prompt carries it (``data.state: true``;
            the LIBERO copies: eef position, axis-angle and gripper, 8-D, as the simulator gives it).
    """

    def __init__(
        self,
        root: str,
        camera_keys: list[str] = ["observation.images.image", "observation.images.wrist_image"],  # noqa: B006
        action_key: str = "action",
        units: ActionUnits = ActionUnits(),  # noqa: B008 - frozen dataclass, shown by jsonargparse
        episodes: list[int] | None = None,
        stats_from: str = "data",
        video_tolerance_s: float | None = None,
        rotate_180: bool = False,
        instruction: str = TASK_LANGUAGE,
        state_key: str = "observation.state",
    ) -> None:
        self.state_key = state_key
        self.instruction_convention = check_convention(instruction, "LeRobotSource.instruction")
        self.rotate_180 = rotate_180
        if len(camera_keys) != 2:
            raise ValueError(
                f"LeRobotSource.camera_keys needs two keys (third-person, wrist), got {camera_keys}"
            )
        if stats_from not in ("data", "meta"):
            raise ValueError(f"LeRobotSource.stats_from must be 'data' or 'meta', got {stats_from!r}")
        self.root, self.camera_keys, self.action_key, self.units = (
            str(root),
            list(camera_keys),
            action_key,
            units,
        )
        self.episode_filter = None if episodes is None else [int(e) for e in episodes]
        self.stats_from, self.video_tolerance_s = stats_from, video_tolerance_s
        self.info: dict | None = None
        self._episodes: list[EpisodeInfo] | None = None
        self._records: list[dict] = []
        self._actions: list[np.ndarray] = []
        self._handles: dict[str, object] = {}
        self._cells: OrderedDict = OrderedDict()

    # -- metadata -------------------------------------------------------------------------------------
    @property
    def path(self) -> Path:
        return Path(self.root).expanduser()

    def _read_info(self) -> dict:
        info_path = self.path / "meta" / "info.json"
        if not info_path.is_file():
            raise FileNotFoundError(f"{self.root!r} is not a LeRobot dataset: {info_path} does not exist")
        info = json.loads(info_path.read_text())
        version = str(info.get("codebase_version", ""))
        if not (version.startswith("v2") or version.startswith("v3")):
            raise ValueError(f"{info_path}: codebase_version {version!r} is not supported (v2.0, v2.1, v3.0)")
        features = info.get("features", {})
        cameras = sorted(k for k, f in features.items() if f.get("dtype") in _CAMERA_DTYPES)
        for key in self.camera_keys:
            if key not in features or features[key].get("dtype") not in _CAMERA_DTYPES:
                raise ValueError(
                    f"{info_path}: LeRobotSource.camera_keys entry {key!r} is not an image/video feature; available: {cameras}"
                )
        if self.action_key not in features:
            vectors = sorted(
                k
                for k, f in features.items()
                if f.get("dtype") in ("float32", "float64") and k != "timestamp"
            )
            raise ValueError(
                f"{info_path}: LeRobotSource.action_key {self.action_key!r} is not a feature; float features: {vectors}"
            )
        return info

    @property
    def version(self) -> int:
        return 3 if str(self.info["codebase_version"]).startswith("v3") else 2

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    def resolved_files(self) -> list[Path]:
        """The data parquet files (the datamodule caches statistics beside the first)."""
        self.episodes()
        return sorted({Path(r["data_file"]) for r in self._records})

    def declared_stats(self) -> ActionStats | None:
        """``meta/stats.json``'s action min/max when ``stats_from='meta'`` (else None: compute from the data)."""
        if self.stats_from != "meta":
            return None
        path = self.path / "meta" / "stats.json"
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} does not exist (LeRobotSource.stats_from='meta'); use stats_from: data to compute the "
                "action statistics from the episodes"
            )
        entry = json.loads(path.read_text()).get(self.action_key)
        if not entry or "min" not in entry or "max" not in entry:
            raise ValueError(
                f"{path} has no min/max for {self.action_key!r}; use LeRobotSource.stats_from: data"
            )
        return ActionStats.from_dict(
            {"min": np.ravel(entry["min"]).tolist(), "max": np.ravel(entry["max"]).tolist()}
        )

    # -- the index --------------------------------------------------------------------------------------
    def episodes(self) -> list[EpisodeInfo]:
        if self._episodes is None:
            self._load_index()
        return self._episodes

    def _load_index(self) -> None:
        self.info = self._read_info()
        tasks = self._tasks()
        rows = self._episode_rows()
        if self.episode_filter is not None:
            known = {int(r["episode_index"]) for r in rows}
            missing = sorted(set(self.episode_filter) - known)
            if missing:
                raise ValueError(
                    f"LeRobotSource.episodes {missing} are not in {self.root!r} ({len(known)} episodes)"
                )
            rows = [r for r in rows if int(r["episode_index"]) in set(self.episode_filter)]
        if not rows:
            raise ValueError(f"{self.root!r}: the dataset has no episodes")
        tables = self._frame_tables(rows)
        records, episodes, actions = [], [], []
        for row in rows:
            index = int(row["episode_index"])
            name = f"{self.root}:episode_{index}"
            data_file, table = tables[index]
            episode_actions = np.asarray(table[self.action_key], dtype=np.float32)
            if episode_actions.ndim == 1:
                episode_actions = episode_actions[:, None]
            if len(episode_actions) == 0:
                raise ValueError(f"{name}: no frames in {data_file}")
            if not np.isfinite(episode_actions).all():
                step = int(np.argwhere(~np.isfinite(episode_actions))[0][0])
                raise ValueError(f"{name}: {self.action_key!r} contains NaN or inf (first at frame {step})")
            task_index = table.get("task_index")
            instruction = tasks.get(int(task_index[0])) if task_index is not None else None
            if instruction is None:
                listed = row.get("tasks") or []
                instruction = listed[0] if len(listed) else None
            if instruction is None:
                raise ValueError(
                    f"{name}: no task text (no task_index column and no tasks in the episode metadata)"
                )
            records.append(
                {
                    "episode_index": index,
                    "data_file": str(data_file),
                    "row": row,
                    "rows": table["_rows"],
                    "timestamp": table["timestamp"],
                    "states": table.get(self.state_key),
                }
            )
            actions.append(episode_actions)
            episodes.append(EpisodeInfo(name, len(episode_actions), " ".join(str(instruction).split())))
        dims = {a.shape[1] for a in actions}
        if len(dims) != 1:
            raise ValueError(f"{self.root!r}: episodes have different action dimensions {sorted(dims)}")
        self._records, self._episodes, self._actions = records, episodes, actions

    def _tasks(self) -> dict[int, str]:
        meta = self.path / "meta"
        if (meta / "tasks.jsonl").is_file():
            lines = [
                json.loads(line) for line in (meta / "tasks.jsonl").read_text().splitlines() if line.strip()
            ]
            return {int(t["task_index"]): t["task"] for t in lines}
        if (meta / "tasks.parquet").is_file():
            table = _pyarrow().read_table(meta / "tasks.parquet").to_pydict()
            # pandas writes the task strings as the index column ("task" or "__index_level_0__").
            text_key = next((k for k in ("task", "__index_level_0__") if k in table), None)
            if text_key is None or "task_index" not in table:
                raise ValueError(
                    f"{meta / 'tasks.parquet'}: expected task_index and task columns, got {list(table)}"
                )
            return {int(i): t for i, t in zip(table["task_index"], table[text_key], strict=True)}
        return {}

    def _episode_rows(self) -> list[dict]:
        meta = self.path / "meta"
        if self.version == 2:
            path = meta / "episodes.jsonl"
            if not path.is_file():
                raise FileNotFoundError(f"{path} does not exist (LeRobot v2.x episode metadata)")
            return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        files = sorted((meta / "episodes").glob("*/*.parquet"))
        if not files:
            raise FileNotFoundError(
                f"{meta / 'episodes'} holds no parquet files (LeRobot v3.0 episode metadata)"
            )
        rows: list[dict] = []
        for file in files:
            table = _pyarrow().read_table(file).to_pylist()
            rows.extend(table)
        return sorted(rows, key=lambda r: int(r["episode_index"]))

    def _frame_tables(self, rows: list[dict]) -> dict[int, tuple[Path, dict]]:
        """Per episode: its data file and its non-image columns (sorted by frame_index)."""
        pq = _pyarrow()
        columns = [self.action_key, "episode_index", "frame_index", "timestamp", "task_index", self.state_key]
        chunks = int(self.info.get("chunks_size", 1000))
        by_file: dict[Path, list[int]] = {}
        for row in rows:
            index = int(row["episode_index"])
            if self.version == 2:
                relative = self.info["data_path"].format(episode_chunk=index // chunks, episode_index=index)
            else:
                relative = self.info["data_path"].format(
                    chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"])
                )
            by_file.setdefault(self.path / relative, []).append(index)
        tables: dict[int, tuple[Path, dict]] = {}
        for file, wanted in by_file.items():
            if not file.is_file():
                raise FileNotFoundError(
                    f"{self.root!r}: data file {file} of episodes {wanted[:5]} does not exist"
                )
            present = pq.read_schema(file).names
            table = pq.read_table(file, columns=[c for c in columns if c in present]).to_pydict()
            if self.action_key not in table:
                raise ValueError(f"{file}: no column {self.action_key!r}")
            episode_column = np.asarray(table.get("episode_index", [wanted[0]] * len(table[self.action_key])))
            for index in wanted:
                rows_of = np.flatnonzero(episode_column == index)
                frames = (
                    np.asarray(table["frame_index"])[rows_of]
                    if "frame_index" in table
                    else np.arange(len(rows_of))
                )
                rows_of = rows_of[np.argsort(frames, kind="stable")]
                picked = {k: [v[i] for i in rows_of] for k, v in table.items()}
                picked["_rows"] = rows_of  # positions in the file, for image cells
                if "timestamp" not in picked:
                    picked["timestamp"] = (np.arange(len(rows_of)) / self.fps).tolist()
                tables[index] = (file, picked)
        return tables

    # -- the EpisodeSource interface --------------------------------------------------------------------
    def actions(self, episode: int) -> np.ndarray:
        self.episodes()
        return self._actions[episode]

    def states(self, episode: int) -> np.ndarray:
        self.episodes()
        record = self._records[episode]
        if record["states"] is None:
            raise ValueError(
                f"{self._episodes[episode].name}: no column {self.state_key!r} for the robot state "
                "(data.state: true); set LeRobotSource.state_key"
            )
        states = np.asarray(record["states"], dtype=np.float32)
        return states[:, None] if states.ndim == 1 else states

    def frames(self, episode: int, step: int) -> tuple[np.ndarray, np.ndarray]:
        self.episodes()
        frames = (self._frame(episode, step, key) for key in self.camera_keys)
        agentview, wrist = (upright(f) for f in frames) if self.rotate_180 else frames
        return agentview, wrist

    def _frame(self, episode: int, step: int, key: str) -> np.ndarray:
        record = self._records[episode]
        if self.info["features"][key]["dtype"] == "image":
            return self._image_cell(record, step, key)
        return self._video_frame(record, step, key)

    def _image_cell(self, record: dict, step: int, key: str) -> np.ndarray:
        from PIL import Image

        cache_key = (record["episode_index"], key)
        cells = self._cells.get(cache_key)
        if cells is None:  # one episode's encoded images per camera; decoding happens per frame
            pq = _pyarrow()
            column = pq.read_table(record["data_file"], columns=[key]).column(key)
            cells = [column[int(i)].as_py() for i in record["rows"]]
            self._cells[cache_key] = cells
            while len(self._cells) > 8:
                self._cells.popitem(last=False)
        cell = cells[step]
        data = cell.get("bytes") if isinstance(cell, dict) else cell
        if data is None and isinstance(cell, dict) and cell.get("path"):
            data = (self.path / cell["path"]).read_bytes()
        if data is None:
            raise ValueError(
                f"{self.root}:episode_{record['episode_index']}: frame {step} of {key!r} holds no image"
            )
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def _video_frame(self, record: dict, step: int, key: str) -> np.ndarray:
        index, row = record["episode_index"], record["row"]
        chunks = int(self.info.get("chunks_size", 1000))
        if self.version == 2:
            relative = self.info["video_path"].format(
                episode_chunk=index // chunks, video_key=key, episode_index=index
            )
            offset = 0.0
        else:
            relative = self.info["video_path"].format(
                video_key=key,
                chunk_index=int(row[f"videos/{key}/chunk_index"]),
                file_index=int(row[f"videos/{key}/file_index"]),
            )
            offset = float(row[f"videos/{key}/from_timestamp"])
        target = offset + float(record["timestamp"][step])
        tolerance = self.video_tolerance_s if self.video_tolerance_s is not None else 0.5 / self.fps
        return decode_frame(
            self._container(self.path / relative),
            target,
            tolerance,
            where=f"{relative} (episode {index}, frame {step})",
        )

    def _container(self, path: Path):
        handle = self._handles.get(str(path))
        if handle is None:  # opened lazily in each DataLoader worker
            try:
                import av
            except ImportError as error:  # pragma: no cover - depends on the install
                raise ImportError(
                    "video features need PyAV: pip install av (or the [lerobot] extra)"
                ) from error
            if not path.is_file():
                raise FileNotFoundError(f"video file {path} does not exist")
            handle = self._handles[str(path)] = av.open(str(path))
            # One decoding thread: DataLoader workers already use the cores.
            handle.streams.video[0].thread_count = 1
        return handle

    def camera_size(self) -> int | None:
        """The cameras' side as ``meta/info.json`` declares their features' shapes, when both are one square size."""
        self.episodes()
        sizes = {_height_width(self.info["features"][key]) for key in self.camera_keys}
        if len(sizes) != 1:
            return None
        ((height, width),) = sizes
        return height if height is not None and height == width else None

    def fingerprint(self) -> str:
        return f"lerobot:{self.action_key}:" + super().fingerprint()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_handles"], state["_cells"] = {}, OrderedDict()
        return state


def _height_width(feature: dict) -> tuple[int | None, int | None]:
    """(height, width) of an image or video feature: by its ``names`` when given, else its shape read as H×W×C or
    C×H×W (whichever has the 3 channels); (None, None) when neither fits."""
    shape, names = list(feature.get("shape") or []), feature.get("names")
    if len(shape) != 3:
        return None, None
    if isinstance(names, list) and {"height", "width"} <= set(names) and len(names) == 3:
        return int(shape[names.index("height")]), int(shape[names.index("width")])
    if shape[-1] == 3:
        return int(shape[0]), int(shape[1])
    if shape[0] == 3:
        return int(shape[1]), int(shape[2])
    return None, None


def decode_frame(container, timestamp: float, tolerance: float, where: str = "video") -> np.ndarray:
    """The H×W×3 uint8 frame nearest ``timestamp`` (seconds): seek to the keyframe before it, decode forward."""
    stream = container.streams.video[0]
    base = float(stream.time_base)
    container.seek(max(0, int((timestamp - tolerance) / base)), stream=stream, backward=True, any_frame=False)
    best, best_gap = None, float("inf")
    for frame in container.decode(stream):
        seconds = frame.pts * base
        gap = abs(seconds - timestamp)
        if gap < best_gap:
            best, best_gap = frame, gap
        if seconds > timestamp + tolerance:
            break
    if best is None or best_gap > tolerance:
        raise ValueError(
            f"{where}: no video frame within {tolerance:.4g} s of t={timestamp:.4f} s (nearest {best_gap:.4g} s)"
        )
    # One swscale thread, from a fresh reformatter: a threaded scaler created before a DataLoader fork
    # deadlocks in the forked workers.
    from av.video.reformatter import VideoReformatter

    return VideoReformatter().reformat(best, format="rgb24", threads=1).to_ndarray()
