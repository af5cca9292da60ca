"""2-process DDP on CPU (gloo) through the real command line: a fit, with the resumable sampler sharding by rank,
and a validation whose ranks take whole batches of the episode-mixing order (``val/vision_gap``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch

from tests.conftest import random_episode, write_libero_hdf5

REPO = Path(__file__).resolve().parents[2]


class ShardRecorder(L.Callback):
    """Writes each rank's share of the epoch-0 training order (used by the subprocess run below)."""

    def __init__(self, out: str) -> None:
        self.out = out

    def on_train_start(self, trainer, pl_module) -> None:
        sampler = trainer.train_dataloader.sampler
        record = {
            "rank": trainer.global_rank,
            "world": trainer.world_size,
            "indices": sampler.indices(),
            "len": len(sampler),
        }
        Path(self.out, f"rank{trainer.global_rank}.json").write_text(json.dumps(record))


class MetricsRecorder(L.Callback):
    """Writes each rank's logged metrics at the end of validation (used by the subprocess runs below)."""

    def __init__(self, out: str) -> None:
        self.out = out

    def on_validation_end(self, trainer, pl_module) -> None:
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
        name = f"devices{trainer.world_size}_rank{trainer.global_rank}.json"
        Path(self.out, name).write_text(json.dumps(metrics))


def _one_picture_per_file(path, episodes: list, value: int) -> str:
    """A LIBERO file whose every frame is one picture (``value`` everywhere): its rows tell layouts apart only."""
    import h5py

    write_libero_hdf5(path, episodes, size=16)
    with h5py.File(path, "r+") as handle:
        for demo in handle["data"].values():
            for camera in ("agentview_rgb", "eye_in_hand_rgb"):
                demo["obs"][camera][...] = value
    return str(path)


@pytest.mark.slow
def test_ddp_validation_ranks_keep_the_mixing_order_and_get_one_process_vision_gap(tmp_path):
    # validation order (episodes, then files, in turn): A0 B0 C0 A1 B1, with A, C from one file (one picture) and B
    # from another; batches of 2: [A0 B0] (two pictures), [C0 A1] (one picture: no gap), [B1] (one row: no gap).
    # Rank 0 takes batches 0 and 2, rank 1 batch 1 alone: it has no usable batch and must not hang the sync.
    # (Every 2nd row, as Lightning's DistributedSampler deals them, gives rank 0 A0 C0 B1 and rank 1 B0 A1 A0.)
    first = _one_picture_per_file(tmp_path / "a.hdf5", [random_episode(2, 0), random_episode(1, 1)], 40)
    second = _one_picture_per_file(tmp_path / "b.hdf5", [random_episode(2, 2)], 200)
    files = f"[{first}, {second}]"
    runs = {}
    for devices in (1, 2):
        args = [
            sys.executable, "-m", "clap_lightning", "validate", "--seed_everything=0",
            "--model.backbone=backbones.TinyBackbone",
            "--model.representation=clap_lightning.representations.Vla0Representation",
            "--model.val_generate_batches=0",
            "--data.source.class_path=clap_lightning.data.LiberoHdf5Source", f"--data.source.init_args.files={files}",
            "--data.val_source.class_path=clap_lightning.data.LiberoHdf5Source",
            f"--data.val_source.init_args.files={files}",
            "--data.batch_size=2", "--data.num_workers=0", "--data.image.image_size=32",
            "--trainer.accelerator=cpu", f"--trainer.devices={devices}", "--trainer.strategy=ddp",
            "--trainer.logger=false", "--trainer.enable_progress_bar=false", "--trainer.enable_model_summary=false",
            f"--trainer.default_root_dir={tmp_path}",
            "--trainer.callbacks+=tests.ops.test_ops_ddp.MetricsRecorder", f"--trainer.callbacks.out={tmp_path}",
        ]  # fmt: skip
        env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled", "PYTHONPATH": str(REPO)}
        result = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
        assert result.returncode == 0, result.stderr[-3000:]
        runs[devices] = [
            json.loads((tmp_path / f"devices{devices}_rank{r}.json").read_text()) for r in range(devices)
        ]
    alone = runs[1][0]
    assert alone["val/vision_gap"] != 0
    for rank in runs[2]:  # every rank logs the one-process values: the gap of [A0 B0], the loss of all 5 rows
        assert rank["val/vision_gap"] == pytest.approx(alone["val/vision_gap"], rel=1e-5, abs=1e-6)
        assert rank["val/loss"] == pytest.approx(alone["val/loss"], rel=1e-5)


@pytest.mark.slow
def test_ddp_two_processes_on_cpu_through_the_cli(tmp_path):
    data = write_libero_hdf5(tmp_path / "demo.hdf5", [random_episode(5, seed=s) for s in range(2)], size=16)
    args = [
        sys.executable, "-m", "clap_lightning", "fit",
        "--model.backbone=backbones.TinyBackbone",
        "--model.representation=clap_lightning.representations.ClapRepresentation",
        "--model.representation.init_args.max_think_tokens=8",
        "--model.val_generate_batches=0",
        "--data.source.class_path=clap_lightning.data.LiberoHdf5Source",
        f"--data.source.init_args.files=[{data}]",
        "--data.batch_size=2", "--data.num_workers=0", "--data.image.image_size=32",
        "--trainer.accelerator=cpu", "--trainer.devices=2", "--trainer.strategy=ddp",
        "--trainer.max_steps=2", "--trainer.limit_val_batches=0",
        "--trainer.logger=false", "--trainer.enable_progress_bar=false", "--trainer.enable_model_summary=false",
        f"--trainer.default_root_dir={tmp_path}",
        "--trainer.callbacks+=lightning.pytorch.callbacks.ModelCheckpoint",
        f"--trainer.callbacks.dirpath={tmp_path}/checkpoints", "--trainer.callbacks.save_last=true",
        "--trainer.callbacks+=tests.ops.test_ops_ddp.ShardRecorder", f"--trainer.callbacks.out={tmp_path}",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled", "PYTHONPATH": str(REPO)}
    result = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    shards = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert all(s["world"] == 2 for s in shards)
    # 10 samples: 5 per rank, disjoint, together the whole dataset (each rank 3 batches of <= 2).
    assert sorted(shards[0]["indices"] + shards[1]["indices"]) == list(range(10))
    assert shards[0]["len"] == shards[1]["len"] == 5
    checkpoint = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False)
    assert checkpoint["global_step"] == 2
    loader_state = checkpoint["loops"]["fit_loop"]["state_dict"]["combined_loader"][0]
    assert loader_state["num_replicas"] == 2 and loader_state["batches"] == 2
