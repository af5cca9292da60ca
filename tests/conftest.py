"""Shared fixtures: one CPU thread, the tiny offline model, small LIBERO-format files and in-memory episodes. Each
folder of tests mirrors a folder of the package (``tests/ops/``: the user journeys); one folder's own fixtures are
in its ``conftest.py``.

The suite runs on every core (pytest-xdist, `addopts` in pyproject.toml). Expensive artefacts (recorded demos, a
trained checkpoint) are built once per run for all workers: `shared_artifact` builds into a folder every worker
sees, under a file lock, and the others wait for it. Tests are dispatched longest first (`slow`, then `sim`), so
that the workers finish together.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("WANDB_MODE", "disabled")
torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    """Longest first: ``slow`` tests, then the simulator's, then the rest, each in collection order."""

    def rank(item) -> int:
        return 0 if item.get_closest_marker("slow") else 1 if item.get_closest_marker("sim") else 2

    items.sort(key=rank)  # stable; every worker collects the same order, as xdist requires


def shared_artifact(tmp_path_factory, name: str, build: Callable[[Path], object]) -> Path:
    """A folder ``name`` built once per test run by ``build(folder)``, whichever worker asks first.

    Under xdist each worker has its own base temp folder below one shared by the run; without it the base temp
    folder is the shared one. The lock serialises builders; a finished build is marked by a ``.done`` file, so a
    failed build is retried by the next caller instead of being read half-written.
    """
    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder = root / f"shared-{name}"
    with FileLock(str(folder) + ".lock"):
        if not (folder / ".done").is_file():
            folder.mkdir(parents=True, exist_ok=True)
            build(folder)
            (folder / ".done").touch()
    return folder


def write_libero_hdf5(
    path,
    episodes: list[np.ndarray],
    instruction: str = "put the black bowl on the plate",
    size: int = 32,
    seed: int = 0,
    problem_info: bool = True,
) -> str:
    """Write a small LIBERO-format demonstration file: data/demo_i/{actions, obs/agentview_rgb, obs/eye_in_hand_rgb}."""
    import h5py

    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as handle:
        data = handle.create_group("data")
        if problem_info:
            data.attrs["problem_info"] = json.dumps({"language_instruction": instruction})
        for i, actions in enumerate(episodes):
            group = data.create_group(f"demo_{i}")
            group["actions"] = np.asarray(actions, dtype=np.float32)
            steps = len(actions)
            group["obs/agentview_rgb"] = rng.integers(0, 255, (steps, size, size, 3), dtype=np.uint8)
            group["obs/eye_in_hand_rgb"] = rng.integers(0, 255, (steps, size, size, 3), dtype=np.uint8)
    return str(path)


def random_episode(steps: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.9, 0.9, (steps, 7)).astype(np.float32)
    actions[:, 6] = np.where(np.arange(steps) >= steps // 2, 1.0, -1.0)
    return actions


def tiny_paper_config(tiny_model_dir: str, data_dir: Path, root: Path) -> list[str]:
    """Overrides that shrink a paper config (``configs/qwen3_5-*.yaml``) to two CPU steps of the tiny model on
    ``data_dir``'s LIBERO files, validating at step 2, its epoch-end rollout one short episode in the fake env."""
    return [
        f"--model.backbone.init_args.model_name_or_path={tiny_model_dir}",
        f"--data.source.init_args.files=[{data_dir}]",
        "--data.batch_size=2",
        "--data.num_workers=0",
        "--data.image.image_size=32",
        "--trainer.accelerator=cpu",
        "--trainer.precision=32-true",
        "--trainer.max_steps=2",
        "--trainer.val_check_interval=2",
        "--trainer.num_sanity_val_steps=0",
        "--trainer.enable_progress_bar=false",
        "--trainer.enable_model_summary=false",
        f"--trainer.default_root_dir={root}",
        # the last callback of the list is the rollout: one short episode in the fake env, in this process
        "--trainer.callbacks.init_args.env_factory=tests.sim.fake_env.fake_libero_env",
        "--trainer.callbacks.init_args.selection.suites=[libero_spatial]",
        "--trainer.callbacks.init_args.selection.task_ids=[0]",
        "--trainer.callbacks.init_args.selection.episodes_per_task=1",
        "--trainer.callbacks.init_args.num_workers=0",
        "--trainer.callbacks.init_args.protocol.camera_size=16",
        "--trainer.callbacks.init_args.protocol.max_steps=8",
    ]


@pytest.fixture(scope="session")
def tiny_model_dir() -> str:
    from clap_lightning.tiny import tiny_model_path

    return tiny_model_path("qwen3_5")


@pytest.fixture(scope="session")
def tiny_backbone(tiny_model_dir):
    from backbones import TinyBackbone

    return TinyBackbone()


@pytest.fixture()
def libero_file(tmp_path) -> str:
    episodes = [random_episode(12, seed=s) for s in range(3)]
    return write_libero_hdf5(tmp_path / "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5", episodes)


@pytest.fixture(scope="session")
def clap_checkpoint(tmp_path_factory) -> str:
    """One small CLAP checkpoint trained on smooth demos (`inference_helpers.train_checkpoint`), built once per run
    for the bench, export and compile tests; its training data lies in ``data/`` beside it."""
    from tests.inference_helpers import train_checkpoint

    folder = shared_artifact(tmp_path_factory, "clap-checkpoint", lambda f: train_checkpoint(f, "clap"))
    return str(folder / "model.ckpt")
