"""Guards: non-finite losses are skipped and counted; bad config values and missing checkpoints fail clearly."""

from __future__ import annotations

import sys

import lightning as L
import pytest
import torch

from clap_lightning.lightning_cli import build_cli
from tests.conftest import random_episode, write_libero_hdf5
from tests.ops.test_ops_resume import _args


@pytest.fixture()
def data(tmp_path):
    return write_libero_hdf5(tmp_path / "demo.hdf5", [random_episode(4, seed=s) for s in range(2)], size=16)


@pytest.fixture(autouse=True)
def _argv(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["clap_lightning"])


class WeightWatch(L.Callback):
    """Records, per step, whether the weights changed."""

    def __init__(self) -> None:
        self.changed: list[bool] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.before = [p.detach().clone() for p in pl_module.parameters()]

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.changed.append(
            any(not torch.equal(a, p) for a, p in zip(self.before, pl_module.parameters(), strict=True))
        )


def _poison(module, bad_batches: set[int]) -> None:
    """Make the loss NaN on the given batch indices (a stand-in for an overflow)."""
    original, calls = module.forward_loss, {"n": 0}

    def forward_loss(batch):
        loss, correct, is_action = original(batch)
        calls["n"] += 1
        return (loss * float("nan") if calls["n"] - 1 in bad_batches else loss), correct, is_action

    module.forward_loss = forward_loss


def test_nonfinite_loss_skips_the_step_and_is_counted(tmp_path, data):
    cli = build_cli([*_args(data, str(tmp_path), 4, 0), "--model.max_nonfinite_steps=2"], run=False)
    _poison(cli.model, {1, 2})
    watch = WeightWatch()
    cli.trainer.callbacks.append(watch)
    with pytest.warns(UserWarning, match="non-finite loss"):
        cli.trainer.fit(cli.model, cli.datamodule)
    assert cli.model.nonfinite_steps == 2
    assert watch.changed == [True, False, False, True]  # skipped steps leave the weights untouched
    assert all(torch.isfinite(p).all() for p in cli.model.parameters())
    last = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False)
    assert last["clap_lightning_nonfinite_steps"] == 2


def test_too_many_nonfinite_losses_stop_the_run_naming_the_option(tmp_path, data):
    cli = build_cli([*_args(data, str(tmp_path), 4, 0), "--model.max_nonfinite_steps=1"], run=False)
    _poison(cli.model, {0, 1, 2, 3})
    with pytest.raises(FloatingPointError, match="model.max_nonfinite_steps=1"):
        with pytest.warns(UserWarning):
            cli.trainer.fit(cli.model, cli.datamodule)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("--data.batch_size=sixteen", "data.batch_size"),
        ("--model.representation.init_args.mask_p_max=lots", "mask_p_max"),
        ("--model.optimizer.init_args.lr=fast", "lr"),
        ("--trainer.max_steps=1.5", "trainer.max_steps"),
    ],
)
def test_wrong_config_type_names_the_key(tmp_path, data, capsys, override, key):
    with pytest.raises(SystemExit):
        build_cli([*_args(data, str(tmp_path), 1, 0), override], run=False)
    assert key in capsys.readouterr().err


def test_missing_checkpoint_fails_before_training_with_the_path(tmp_path, data):
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "step=5.ckpt").write_bytes(b"")
    missing = str(tmp_path / "checkpoints" / "step=50.ckpt")
    with pytest.raises(
        SystemExit, match=r"--ckpt_path .*step=50\.ckpt' does not exist; checkpoints found: .*step=5\.ckpt"
    ):
        build_cli(["fit", *_args(data, str(tmp_path), 1, 0), f"--ckpt_path={missing}"])
    assert not (tmp_path / "checkpoints" / "last.ckpt").exists()  # nothing trained
