"""The paper configs follow the standard protocol (a rollout callback, task.language prompts), validate on the
last demonstrations of every task, and a mistyped data folder fails before any backbone is built or downloaded."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest

from clap_lightning.lightning_cli import build_cli
from tests.conftest import random_episode, tiny_paper_config, write_libero_hdf5

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PAPER_CONFIGS = sorted(CONFIGS.glob("qwen3_5-*.yaml"))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """Two tasks of three demonstrations each (LIBERO: one task per file)."""
    folder = tmp_path_factory.mktemp("libero")
    for seed, task in enumerate(("put_the_black_bowl_on_the_plate", "open_the_top_drawer")):
        episodes = [random_episode(6, 3 * seed + s) for s in range(3)]
        write_libero_hdf5(folder / f"KITCHEN_SCENE{seed + 1}_{task}_demo.hdf5", episodes, size=16, seed=seed)
    return folder


def test_there_are_nine_paper_configs():
    assert len(PAPER_CONFIGS) == 9


@pytest.mark.parametrize("config", PAPER_CONFIGS[:1] + PAPER_CONFIGS[-1:], ids=lambda p: p.stem)
def test_paper_configs_train_on_all_demos_and_roll_out_at_epoch_ends(
    config, tiny_model_dir, data_dir, tmp_path
):
    cli = build_cli(
        [
            "--config",
            str(config),
            f"--model.backbone.init_args.model_name_or_path={tiny_model_dir}",
            f"--data.source.init_args.files=[{data_dir}]",
            f"--trainer.default_root_dir={tmp_path}",
        ],
        run=False,
    )
    data = cli.datamodule
    assert (data.val_episodes, data.val_per_task, data.val_source) == (2, True, None)
    assert data.splits() == ([0, 3], [1, 2, 4, 5])  # the last 2 demonstrations of each task validate
    assert data.metadata().instruction == "task_language"
    (rollout,) = [c for c in cli.trainer.callbacks if type(c).__name__ == "LiberoRolloutCallback"]
    assert rollout.selection.suites == ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    assert 0 < len(rollout.selection.task_ids) <= 3 and rollout.every_n_epochs == 1
    assert rollout.protocol.instruction == "task_language" and rollout.protocol.seed == 7
    assert rollout.protocol.hard_reset is True  # the paper configs roll out under the standard reset


def test_every_paper_config_declares_the_protocol_fields():
    for config in PAPER_CONFIGS:
        text = config.read_text()
        assert "val_episodes: 2\n  val_per_task: true" in text, config.name
        assert "callbacks.LiberoRolloutCallback" in text, config.name
        assert "instruction: task_language" in text, config.name


def test_fit_then_validate_as_the_readme_says_reports_the_validation_metrics(
    tiny_model_dir, data_dir, tmp_path, monkeypatch
):
    """README: ``fit --config configs/qwen3_5-0.8b-clap.yaml``, then ``validate`` the same config with
    ``--ckpt_path .../last.ckpt``: both see the held-out demonstrations, ``validate`` reports their metrics."""
    import sys

    monkeypatch.setattr(sys, "argv", ["clap_lightning"])
    config = ["--config", str(CONFIGS / "qwen3_5-0.8b-clap.yaml")]
    fit = build_cli(["fit", *config, *tiny_paper_config(tiny_model_dir, data_dir, tmp_path)])
    assert fit.trainer.global_step == 2
    assert {"val/loss", "val/action_l1", "rollout/success"} <= set(fit.trainer.callback_metrics)
    (last,) = tmp_path.glob("lightning_logs/version_0/checkpoints/last.ckpt")
    validate = build_cli(
        ["validate", *config, *tiny_paper_config(tiny_model_dir, data_dir, tmp_path), f"--ckpt_path={last}"]
    )
    metrics = validate.trainer.callback_metrics
    assert {"val/loss", "val/action_token_acc", "val/action_l1", "val/parse_failure_rate"} <= set(metrics)
    assert float(metrics["val/loss"]) == pytest.approx(float(fit.trainer.callback_metrics["val/loss"]))


def test_validate_without_validation_data_says_so(tiny_model_dir, data_dir, tmp_path, monkeypatch):
    import sys

    monkeypatch.setattr(sys, "argv", ["clap_lightning"])
    args = [
        "validate",
        "--config",
        str(CONFIGS / "qwen3_5-0.8b-clap.yaml"),
        *tiny_paper_config(tiny_model_dir, data_dir, tmp_path),
    ]
    with pytest.raises(
        ValueError, match=r"validate: the validation set is empty \(data.val_episodes=0 holds out no "
    ):
        build_cli([*args, "--data.val_episodes=0"])
    with pytest.warns(
        UserWarning, match=r"no validation data \(data.val_episodes=0 .*\): no val/\* metric is logged"
    ):
        build_cli(["fit", *args[1:], "--data.val_episodes=0", "--trainer.max_steps=1"])


@pytest.fixture()
def refuse_backbone(monkeypatch):
    """Building the hub backbone (and fetching its weights) fails the test: the data must be checked first."""
    import backbones

    @functools.wraps(backbones.Qwen3_5Backbone.__init__)
    def refuse(self, *args, **kwargs):
        raise AssertionError("the backbone was built (and its weights fetched) before the data was checked")

    monkeypatch.setattr(backbones.Qwen3_5Backbone, "__init__", refuse)


def test_mistyped_data_folder_fails_before_the_backbone_is_built(refuse_backbone, tmp_path):
    missing = tmp_path / "data" / "libero" / "libero_spatail"
    with pytest.raises(FileNotFoundError, match="libero_spatail"):
        build_cli(
            [
                "--config",
                str(CONFIGS / "qwen3_5-0.8b-clap.yaml"),
                f"--data.source.init_args.files=[{missing}]",
                f"--trainer.default_root_dir={tmp_path}",
            ],
            run=False,
        )


def test_missing_keys_fail_before_the_backbone_is_built(refuse_backbone, tmp_path):
    import h5py
    import numpy as np

    path = tmp_path / "bad_demo.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("data/demo_0")["actions"] = np.zeros((3, 7), np.float32)
    with pytest.raises(ValueError, match=r"bad_demo.hdf5:demo_0: missing dataset 'obs/agentview_rgb'"):
        build_cli(
            [
                "--config",
                str(CONFIGS / "qwen3_5-2b-vla0.yaml"),
                f"--data.source.init_args.files=[{path}]",
                f"--trainer.default_root_dir={tmp_path}",
            ],
            run=False,
        )
