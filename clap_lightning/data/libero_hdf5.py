"""LIBERO's HDF5 demonstration files (``data/demo_N/obs/agentview_rgb``, ``eye_in_hand_rgb``, ``actions``)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from clap_lightning.data.source import EpisodeInfo, EpisodeSource
from clap_lightning.observation import upright
from clap_lightning.plugins import records_init_args
from clap_lightning.sim.instruction import TASK_LANGUAGE, check_convention, task_instruction, task_language
from clap_lightning.template import ActionUnits
from clap_lightning.unreadable import UnreadableFileError

_HDF5_REMEDY = "record or copy it again, or leave it out of data.source.init_args.files"
_BDDL_LANGUAGE = re.compile(r"\(:language\s+([^)]*)\)")


def _attr(data, key: str) -> str | None:
    value = data.attrs.get(key)
    return value.decode() if isinstance(value, bytes) else (None if value is None else str(value))


def _demo_sort_key(name: str) -> tuple[int, str]:
    digits = re.findall(r"\d+", name)
    return (int(digits[-1]) if digits else -1, name)


@records_init_args
class LiberoHdf5Source(EpisodeSource):
    """Episodes from LIBERO-format HDF5 files (the original LIBERO datasets or files recorded here).

    Frames come out upright: files in LIBERO's OpenGL convention (``macros_image_convention`` ``opengl``, or
    absent) store them upside down and are rotated by 180° on read; ``opencv`` files are read as stored.

    Args:
        files: HDF5 files or folders of them (folders are searched for ``*.hdf5`` recursively).
        agentview_key: observation key of the third-person camera.
        wrist_key: observation key of the wrist camera.
        units: physical meaning of the actions (LIBERO: 0.05 m and 0.5 rad per unit; gripper -1 open, +1 close).
        instruction: ``task_language``: LIBERO's ``task.language`` (from the task's BDDL file name, else the
            file name ``<task>_demo.hdf5``), as the standard evaluation scripts and the LeRobot / RLDS copies
            prompt, and the file's ``problem_info`` text for LIBERO-PRO suites that perturb the instruction
            (``_lan``, ``_task``); ``bddl``: the ``problem_info`` (BDDL) text the file stores. Recorded in the
            checkpoint; ``evaluate`` must use the same.
    """

    def __init__(
        self,
        files: list[str],
        agentview_key: str = "agentview_rgb",
        wrist_key: str = "eye_in_hand_rgb",
        units: ActionUnits = ActionUnits(),  # noqa: B008 - frozen config value, shown by --help
        instruction: str = TASK_LANGUAGE,
    ) -> None:
        self.instruction_convention = check_convention(instruction, "LiberoHdf5Source.instruction")
        if isinstance(files, (str, Path)):
            files = [str(files)]
        if not files:
            raise ValueError("LiberoHdf5Source.files is empty: give at least one HDF5 file or folder")
        self.files = [str(f) for f in files]
        self.agentview_key, self.wrist_key, self.units = agentview_key, wrist_key, units
        self._index: list[tuple[str, str]] | None = None
        self._episodes: list[EpisodeInfo] | None = None
        self._actions: list[np.ndarray] = []
        self._handles: dict[str, object] = {}
        self._cameras: dict[int, tuple] = {}  # each episode's two frame datasets, in the open files
        self._states: dict[int, np.ndarray] = {}
        self._flip: dict[str, bool] = {}
        self._frame_sizes: set[tuple[int, int]] = set()

    def resolved_files(self) -> list[Path]:
        paths: list[Path] = []
        for entry in self.files:
            path = Path(entry).expanduser()
            if path.is_dir():
                found = sorted(path.rglob("*.hdf5"))
                if not found:
                    raise FileNotFoundError(f"data file folder {str(path)!r} holds no *.hdf5 files")
                paths.extend(found)
            elif path.is_file():
                paths.append(path)
            else:
                raise FileNotFoundError(
                    f"data file {str(path)!r} does not exist (from LiberoHdf5Source.files)"
                )
        return paths

    def episodes(self) -> list[EpisodeInfo]:
        if self._episodes is None:
            self._load_index()
        return self._episodes

    def _load_index(self) -> None:
        import h5py

        index, episodes, actions, sizes = [], [], [], set()
        for path in self.resolved_files():
            try:
                handle = h5py.File(path, "r")
            except OSError as error:
                raise UnreadableFileError(path, "HDF5 demonstration file", error, _HDF5_REMEDY) from None
            with handle:
                if "data" not in handle:
                    raise ValueError(f"{path}: no 'data' group; expected LIBERO's data/demo_N/... layout")
                data = handle["data"]
                instruction = self._instruction(data, path)
                convention = (_attr(data, "macros_image_convention") or "opengl").lower()
                if convention not in ("opengl", "opencv"):
                    raise ValueError(
                        f"{path}: data.attrs['macros_image_convention']={convention!r}; expected 'opengl' or 'opencv'"
                    )
                self._flip[str(path)] = convention == "opengl"
                demos = sorted(data.keys(), key=_demo_sort_key)
                if not demos:
                    raise ValueError(f"{path}: the 'data' group has no demonstrations")
                for demo in demos:
                    name = f"{path}:{demo}"
                    group = data[demo]
                    for key in ("actions", f"obs/{self.agentview_key}", f"obs/{self.wrist_key}"):
                        if key not in group:
                            raise ValueError(f"{name}: missing dataset {key!r}")
                    try:
                        episode_actions = np.asarray(group["actions"], dtype=np.float32)
                    except OSError as error:
                        raise UnreadableFileError(
                            name, "HDF5 demonstration file", error, _HDF5_REMEDY
                        ) from None
                    if episode_actions.ndim != 2 or len(episode_actions) == 0:
                        raise ValueError(
                            f"{name}: 'actions' must be T×D with T > 0, got {episode_actions.shape}"
                        )
                    if not np.isfinite(episode_actions).all():
                        step = int(np.argwhere(~np.isfinite(episode_actions))[0][0])
                        raise ValueError(f"{name}: actions contain NaN or inf (first at step {step})")
                    for key in (self.agentview_key, self.wrist_key):
                        frames = group["obs"][key]
                        if (
                            frames.ndim != 4
                            or frames.shape[-1] != 3
                            or frames.shape[0] != len(episode_actions)
                        ):
                            raise ValueError(
                                f"{name}: obs/{key} must be T×H×W×3 with T={len(episode_actions)}, got {frames.shape}"
                            )
                        sizes.add(tuple(frames.shape[1:3]))
                    index.append((str(path), demo))
                    actions.append(episode_actions)
                    episodes.append(EpisodeInfo(name, len(episode_actions), instruction))
        dims = {a.shape[1] for a in actions}
        if len(dims) != 1:
            raise ValueError(f"episodes have different action dimensions {sorted(dims)} in {self.files}")
        self._index, self._episodes, self._actions, self._frame_sizes = index, episodes, actions, sizes

    def _instruction(self, data, path: Path) -> str:
        bddl_text = None
        info = _attr(data, "problem_info")
        if info is not None:
            try:
                bddl_text = json.loads(info).get("language_instruction")
            except (ValueError, AttributeError) as error:
                raise ValueError(f"{path}: data.attrs['problem_info'] is not valid JSON ({error})") from error
        if not bddl_text and (match := _BDDL_LANGUAGE.search(_attr(data, "bddl_file_content") or "")):
            bddl_text = match.group(1)
        bddl_file = _attr(data, "bddl_file_name")
        suite = Path(bddl_file).parent.name if bddl_file else None
        recording = _attr(data, "recording")
        if recording:
            try:
                suite = json.loads(recording).get("suite", suite)
            except ValueError:
                pass
        task_name = Path(bddl_file).name if bddl_file else path.name
        return task_instruction(
            suite, task_name, bddl_text or task_language(task_name), self.instruction_convention
        )

    def actions(self, episode: int) -> np.ndarray:
        self.episodes()
        return self._actions[episode]

    def camera_size(self) -> int | None:
        """The frames' side when every episode's two cameras share one square size (LIBERO's files: 128)."""
        self.episodes()
        if len(self._frame_sizes) != 1:
            return None
        ((height, width),) = self._frame_sizes
        return height if height == width else None

    def states(self, episode: int) -> np.ndarray:
        """``obs/ee_states`` (eef position + axis-angle) beside ``obs/gripper_states``: the 8-D state the env
        wrapper gives a policy (see ``clap_lightning.sim.env.robot_state``)."""
        import h5py

        self.episodes()
        cached = self._states.get(episode)
        if cached is not None:
            return cached
        path, demo = self._index[episode]
        name = self._episodes[episode].name
        with h5py.File(path, "r") as handle:
            obs = handle["data"][demo]["obs"]
            missing = [k for k in ("ee_states", "gripper_states") if k not in obs]
            if missing:
                raise ValueError(f"{name}: no obs/{missing[0]} for the robot state (data.state: true)")
            parts = [np.asarray(obs[k], dtype=np.float32) for k in ("ee_states", "gripper_states")]
        length = self._episodes[episode].length
        if any(p.ndim != 2 or len(p) != length for p in parts) or parts[0].shape[1] != 6:
            raise ValueError(
                f"{name}: obs/ee_states must be T×6 and obs/gripper_states T×2 with T={length}, "
                f"got {parts[0].shape} and {parts[1].shape}"
            )
        states = np.concatenate(parts, axis=1)
        if not np.isfinite(states).all():
            raise ValueError(f"{name}: the robot state contains NaN or inf")
        self._states[episode] = states
        return states

    def frames(self, episode: int, step: int) -> tuple[np.ndarray, np.ndarray]:
        import h5py

        self.episodes()
        path, demo = self._index[episode]
        # opened lazily in each DataLoader worker and kept: h5py's path lookups are a cost per sample
        cameras = self._cameras.get(episode)
        if cameras is None:
            handle = self._handles.get(path)
            if handle is None:
                handle = self._handles[path] = h5py.File(path, "r")
            obs = handle["data"][demo]["obs"]
            cameras = self._cameras[episode] = (obs[self.agentview_key], obs[self.wrist_key])
        try:
            agentview, wrist = cameras[0][step], cameras[1][step]
        except OSError as error:  # a damaged block inside a file whose index read fine
            where = f"{path} ({demo}, step {step})"
            raise UnreadableFileError(where, "HDF5 demonstration file", error, _HDF5_REMEDY) from None
        if self._flip[path]:
            return upright(agentview), upright(wrist)
        return agentview, wrist

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_handles"], state["_cameras"] = {}, {}
        return state
