"""The paper configs follow the standard protocol (all demonstrations, a rollout callback, task.language
prompts) and a mistyped data folder fails before any backbone is built or downloaded."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest

from clap_lightning.lightning_cli import build_cli
from tests.conftest import random_episode, write_libero_hdf5

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PAPER_CONFIGS = sorted(CONFIGS.glob("qwen3_5-*.yaml"))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("libero")
    write_libero_hdf5(
        folder / "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5",
        [random_episode(6, s) for s in range(3)],
    )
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
    assert data.val_episodes == 0 and data.val_source is None
    assert data.splits() == ([0, 1, 2], [])  # every demonstration trains
    assert data.metadata().instruction == "task_language"
    (rollout,) = [c for c in cli.trainer.callbacks if type(c).__name__ == "LiberoRolloutCallback"]
    assert rollout.suites == ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    assert 0 < len(rollout.task_ids) <= 3 and rollout.every_n_epochs == 1
    assert rollout.protocol.instruction == "task_language" and rollout.protocol.seed == 7
    assert rollout.protocol.hard_reset is True  # the paper configs roll out under the standard reset


def test_every_paper_config_declares_the_protocol_fields():
    for config in PAPER_CONFIGS:
        text = config.read_text()
        assert "val_episodes: 0" in text and "callbacks.LiberoRolloutCallback" in text, config.name
        assert "instruction: task_language" in text, config.name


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
