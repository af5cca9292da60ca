"""Exact resume: a run interrupted mid-epoch and resumed (``--ckpt_path last``, a checkpoint file, or a checkpoint
folder as FSDP writes them) equals an uninterrupted one; ``--ckpt_path`` is checked before the model is built."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.strategies import SingleDeviceStrategy

from clap_lightning.lightning_cli import build_cli
from clap_lightning.resume import check_ckpt_path
from tests.conftest import random_episode, tiny_paper_config, write_libero_hdf5

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


class LossTrace(Callback):
    """Records each optimizer step's loss; given on a command line, the test reads it from ``LossTrace.last``."""

    last: LossTrace | None = None

    def __init__(self) -> None:
        self.losses: dict[int, float] = {}
        LossTrace.last = self

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.losses[trainer.global_step] = float(outputs["loss"])


class InterruptAt(Callback):
    """Raises before step ``step + 1`` starts (after ``step``'s checkpoint was written), like a killed job."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step == self.step:
            raise _Interrupted()


class KillAt(Callback):
    """SIGKILLs its own process before step ``step + 1`` starts: no exception handler, no teardown runs."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGKILL)


class _Interrupted(Exception):
    pass


class FolderCheckpointStrategy(SingleDeviceStrategy):
    """One CPU device saving checkpoints as ``FSDPStrategy(state_dict_type="sharded")`` does on GPUs (which FSDP
    needs): a folder ``<name>.ckpt/`` of torch.distributed.checkpoint shards of the weights, the rest in
    ``meta.pt``; it loads them back the same way."""

    def __init__(self) -> None:
        super().__init__(device="cpu")

    def save_checkpoint(self, checkpoint: dict, filepath, storage_options=None) -> None:
        import torch.distributed.checkpoint as dcp

        path = Path(filepath)
        path.mkdir(parents=True, exist_ok=True)
        checkpoint = dict(checkpoint)
        dcp.save({"model": checkpoint.pop("state_dict")}, checkpoint_id=path)
        torch.save(checkpoint, path / "meta.pt")

    def load_checkpoint(self, checkpoint_path, weights_only=None) -> dict:
        import torch.distributed.checkpoint as dcp

        path = Path(checkpoint_path)
        assert path.is_dir(), path
        weights = {k: v.clone() for k, v in self.lightning_module.state_dict().items()}
        dcp.load({"model": weights}, checkpoint_id=path)
        return {**torch.load(path / "meta.pt", weights_only=False), "state_dict": weights}


def _args(data: str, root: str, steps: int, num_workers: int) -> list[str]:
    return [
        "--model.backbone=backbones.TinyBackbone",
        "--model.representation=clap_lightning.representations.ClapRepresentation",
        "--model.representation.init_args.max_think_tokens=8",
        "--model.representation.init_args.mask_p_max=0.4",  # masking randomness must resume too
        "--model.optimizer=torch.optim.AdamW",
        "--model.optimizer.init_args.lr=0.01",
        "--model.lr_scheduler=torch.optim.lr_scheduler.StepLR",
        "--model.lr_scheduler.init_args.step_size=2",
        "--model.lr_scheduler.init_args.gamma=0.5",
        "--model.val_generate_batches=0",
        "--data.source.class_path=clap_lightning.data.LiberoHdf5Source",
        f"--data.source.init_args.files=[{data}]",
        "--data.batch_size=2",
        f"--data.num_workers={num_workers}",
        "--data.image.image_size=32",
        "--trainer.accelerator=cpu",
        "--trainer.logger=false",
        "--trainer.enable_progress_bar=false",
        "--trainer.enable_model_summary=false",
        "--trainer.limit_val_batches=0",
        f"--trainer.max_steps={steps}",
        f"--trainer.default_root_dir={root}",
        "--trainer.callbacks+=lightning.pytorch.callbacks.ModelCheckpoint",
        f"--trainer.callbacks.dirpath={root}/checkpoints",
        "--trainer.callbacks.every_n_train_steps=1",
        "--trainer.callbacks.save_last=true",
        "--trainer.callbacks.save_top_k=1",
    ]


def _fit(args: list[str], callbacks: list[Callback], ckpt_path: str | None = None):
    cli = build_cli(args, run=False)
    cli.trainer.callbacks[:0] = callbacks
    try:
        cli.trainer.fit(cli.model, cli.datamodule, ckpt_path=ckpt_path)
    except _Interrupted:
        pass
    return cli


@pytest.mark.parametrize("num_workers", [0, 2])
def test_interrupted_run_resumes_mid_epoch_exactly(tmp_path, monkeypatch, num_workers):
    monkeypatch.setattr(sys, "argv", ["clap_lightning"])
    # 2 episodes × 5 steps = 10 samples = 5 batches per epoch: step 3 is mid-epoch, step 7 in the second.
    data = write_libero_hdf5(tmp_path / "demo.hdf5", [random_episode(5, seed=s) for s in range(2)], size=16)
    total, cut = 7, 3

    full = LossTrace()
    reference = _fit(_args(data, str(tmp_path / "full"), total, num_workers), [full])

    first = LossTrace()
    _fit(_args(data, str(tmp_path / "cut"), total, num_workers), [first, InterruptAt(cut)])
    assert sorted(first.losses) == list(range(1, cut + 1))
    second = LossTrace()
    resumed = _fit(_args(data, str(tmp_path / "cut"), total, num_workers), [second], ckpt_path="last")

    assert sorted(second.losses) == list(range(cut + 1, total + 1))
    assert {**first.losses, **second.losses} == full.losses  # bit-identical loss trace
    for (name, a), (_, b) in zip(
        reference.model.state_dict().items(), resumed.model.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name
    ref_opt = reference.trainer.optimizers[0].state_dict()["state"]
    res_opt = resumed.trainer.optimizers[0].state_dict()["state"]
    assert all(torch.equal(ref_opt[k]["exp_avg"], res_opt[k]["exp_avg"]) for k in ref_opt)
    assert reference.trainer.lr_scheduler_configs[0].scheduler.get_last_lr() == (
        resumed.trainer.lr_scheduler_configs[0].scheduler.get_last_lr()
    )


@pytest.mark.slow
def test_fit_interrupted_resumes_from_an_fsdp_shaped_checkpoint_folder(tmp_path, monkeypatch):
    """``fit`` dies after step 3 of 6 (mid-epoch) with its checkpoints saved as FSDP saves them, folders; the
    README's ``--ckpt_path <folder>`` continues with step 4 and ends where an uninterrupted run ends."""
    monkeypatch.setattr(sys, "argv", ["clap_lightning"])
    data = write_libero_hdf5(tmp_path / "demo.hdf5", [random_episode(5, seed=s) for s in range(2)], size=16)
    total, cut = 6, 3
    folders = '--trainer.strategy={"class_path": "tests.ops.test_ops_resume.FolderCheckpointStrategy"}'

    def fit(root: Path, *extra: str):
        args = ["fit", *_args(data, str(root), total, 0), folders]
        return build_cli([*args, "--trainer.callbacks+=tests.ops.test_ops_resume.LossTrace", *extra])

    reference, full = fit(tmp_path / "full"), LossTrace.last.losses
    with pytest.raises(_Interrupted):
        fit(
            tmp_path / "cut",
            "--trainer.callbacks+=tests.ops.test_ops_resume.InterruptAt",
            f"--trainer.callbacks.step={cut}",
        )
    first = LossTrace.last.losses
    last = tmp_path / "cut" / "checkpoints" / "last.ckpt"
    assert (last / "meta.pt").is_file() and (last / ".metadata").is_file()  # Lightning's and DCP's marks
    resumed = fit(tmp_path / "cut", f"--ckpt_path={last}")
    second = LossTrace.last.losses

    assert sorted(first) == list(range(1, cut + 1)) and sorted(second) == list(range(cut + 1, total + 1))
    assert {**first, **second} == full
    for (name, a), (_, b) in zip(
        reference.model.state_dict().items(), resumed.model.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name


@pytest.mark.slow
def test_fit_sigkilled_mid_epoch_resumes_with_the_same_command(tmp_path, monkeypatch):
    """``python -m clap_lightning fit ...`` SIGKILLed after step 3 of 6, then the same command with ``--ckpt_path
    last``: steps 4 to 6 follow, and the weights end as an uninterrupted run's."""
    monkeypatch.setattr(sys, "argv", ["clap_lightning"])
    data = write_libero_hdf5(tmp_path / "demo.hdf5", [random_episode(5, seed=s) for s in range(2)], size=16)
    total, cut = 6, 3
    reference = build_cli(["fit", *_args(data, str(tmp_path / "full"), total, 0)])
    command = [sys.executable, "-m", "clap_lightning", "fit", *_args(data, str(tmp_path / "cut"), total, 0)]
    kill = ["--trainer.callbacks+=tests.ops.test_ops_resume.KillAt", f"--trainer.callbacks.step={cut}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # the in-process runs use one thread (conftest)
    killed = subprocess.run([*command, *kill], cwd=CONFIGS.parent, env=env, capture_output=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr.decode()[-2000:]
    checkpoints = sorted(p.name for p in (tmp_path / "cut" / "checkpoints").iterdir())
    assert checkpoints == [f"epoch=0-step={cut}.ckpt", "last.ckpt"]
    resumed = build_cli(
        [*command[3:], "--trainer.callbacks+=tests.ops.test_ops_resume.LossTrace", "--ckpt_path=last"]
    )
    assert sorted(LossTrace.last.losses) == list(range(cut + 1, total + 1))
    for (name, a), (_, b) in zip(
        reference.model.state_dict().items(), resumed.model.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name


@pytest.mark.slow
def test_resumable_fit_on_a_paper_config_keeps_its_callbacks_and_resumes(
    tiny_model_dir, tmp_path, monkeypatch
):
    """README: ``fit --config configs/qwen3_5-0.8b-clap.yaml --config configs/examples/resumable_fit.yaml --ckpt_path
    last``, killed after step 2 of 4 and run again: it continues with step 3 and still runs the paper config's
    rollout, its checkpoints where the overlay's dirpath says (here set per job, as its comment advises)."""
    monkeypatch.setattr(sys, "argv", ["clap_lightning"])
    data = tmp_path / "libero"
    data.mkdir()
    write_libero_hdf5(
        data / "KITCHEN_SCENE1_put_the_bowl_demo.hdf5", [random_episode(6, s) for s in range(4)], size=16
    )
    job = tmp_path / "job" / "resumable"
    command = [
        "fit",
        *("--config", str(CONFIGS / "qwen3_5-0.8b-clap.yaml")),
        *tiny_paper_config(tiny_model_dir, data, tmp_path),  # a small test config over the paper config
        "--trainer.max_steps=4",
        *("--config", str(CONFIGS / "examples" / "resumable_fit.yaml")),
        f"--trainer.callbacks.init_args.dirpath={job}",
        "--trainer.callbacks.init_args.every_n_train_steps=1",
        "--ckpt_path=last",
    ]
    trace = "--trainer.callbacks+=tests.ops.test_ops_resume.LossTrace"
    with pytest.raises(_Interrupted):
        build_cli(
            [
                *command,
                trace,
                "--trainer.callbacks+=tests.ops.test_ops_resume.InterruptAt",
                "--trainer.callbacks.step=2",
            ]
        )
    assert sorted(LossTrace.last.losses) == [1, 2]
    assert sorted(p.name for p in job.iterdir()) == ["last.ckpt", "step=1.ckpt", "step=2.ckpt"]
    cli = build_cli([*command, trace])
    assert sorted(LossTrace.last.losses) == [3, 4] and cli.trainer.global_step == 4
    names = [type(c).__name__ for c in cli.trainer.callbacks]
    assert {"LearningRateMonitor", "LiberoRolloutCallback"} <= set(names) and names.count(
        "ModelCheckpoint"
    ) == 2
    assert "rollout/success" in cli.trainer.callback_metrics  # the base's rollout ran at the end
    assert sorted(p.name for p in job.iterdir()) == ["last.ckpt", "step=2.ckpt", "step=3.ckpt", "step=4.ckpt"]


def test_ckpt_path_is_checked_before_the_model_is_built(tmp_path):
    """A file or a checkpoint folder passes; a folder that holds checkpoints, or a missing path, names them."""
    torch.save({"state_dict": {}}, tmp_path / "step=3.ckpt")  # a readable file (a truncated one is refused)
    sharded = tmp_path / "last.ckpt"
    sharded.mkdir()
    (sharded / "meta.pt").write_bytes(b"")
    check_ckpt_path(str(tmp_path / "step=3.ckpt"))
    check_ckpt_path(str(sharded))  # FSDP's sharded layout (Lightning's meta.pt beside the shards)
    with pytest.raises(SystemExit) as folder:
        check_ckpt_path(str(tmp_path))
    assert str(folder.value) == (
        f"--ckpt_path {str(tmp_path)!r} is a folder but no checkpoint (none of meta.pt, .metadata, latest in it); "
        f"checkpoints found: {sharded}, {tmp_path / 'step=3.ckpt'} (or pass --ckpt_path last)"
    )
    with pytest.raises(
        SystemExit, match=r"'.*step=4.ckpt' does not exist; checkpoints found: .*last.ckpt, .*step=3.ckpt"
    ):
        check_ckpt_path(str(tmp_path / "step=4.ckpt"))
    empty = tmp_path / "empty.ckpt"
    empty.mkdir()
    with pytest.raises(SystemExit, match=r"is a folder but no checkpoint .*; no checkpoint in .*empty.ckpt"):
        check_ckpt_path(str(empty))
