"""The paper configs are one base plus size and representation overlays, follow the standard protocol (a rollout
callback, task.language prompts), validate on the last demonstrations of every task, and a mistyped data folder
fails before any backbone is built or downloaded."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest
import yaml

from clap_lightning.lightning_cli import build_cli, config_files
from tests.conftest import random_episode, tiny_paper_config, write_libero_hdf5

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
PAPER_CONFIGS = sorted(CONFIGS.glob("qwen3_5-*.yaml"))
BASE = CONFIGS / "paper" / "base.yaml"


def overlays(config: Path) -> list[Path]:
    """The overlays a paper config's name says it layers on the base: its size (0.8B is the base's), then its
    representation (CLAP is the base's)."""
    _, size, representation = config.stem.split("-", 2)
    names = [n for n, base in ((size, "0.8b"), (representation, "clap")) if n != base]
    return [CONFIGS / "paper" / f"{name}.yaml" for name in names]


def print_config(args: list[str], capsys) -> dict:
    with pytest.raises(SystemExit):
        build_cli([*args, "--print_config"], run=False)
    return yaml.safe_load(capsys.readouterr().out)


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


def test_every_paper_config_is_the_base_with_its_overlays_and_its_own_run_folder():
    for config in PAPER_CONFIGS:
        assert config_files(config) == [BASE, *overlays(config), config], config.name
        own = yaml.safe_load(config.read_text())
        assert own.pop("trainer") == {"default_root_dir": f"runs/{config.stem}"}, config.name
        assert set(own) == {"config"}, config.name
    for overlay in {o for config in PAPER_CONFIGS for o in overlays(config)}:
        assert set(yaml.safe_load(overlay.read_text())) == {"model"}, (
            overlay.name
        )  # data, protocol: the base's


@pytest.mark.parametrize("config", ["qwen3_5-0.8b-clap", "qwen3_5-2b-clap-masked", "qwen3_5-4b-vla0"])
def test_a_paper_config_resolves_as_its_files_layered_by_hand(config, capsys):
    config = CONFIGS / f"{config}.yaml"
    by_hand = [a for file in (BASE, *overlays(config)) for a in ("--config", str(file))]
    by_hand.append(f"--trainer.default_root_dir=runs/{config.stem}")
    assert print_config(["--config", str(config)], capsys) == print_config(by_hand, capsys)


def test_the_base_declares_the_protocol_fields(capsys):
    resolved = print_config(["--config", str(BASE)], capsys)
    data = resolved["data"]
    assert (data["val_episodes"], data["val_per_task"]) == (2, True)
    assert data["source"]["init_args"]["instruction"] == "task_language"
    (rollout,) = [
        c for c in resolved["trainer"]["callbacks"] if c["class_path"] == "callbacks.LiberoRolloutCallback"
    ]
    assert rollout["init_args"]["protocol"]["hard_reset"] is True


def test_a_config_file_builds_on_others_key_by_key(tmp_path, capsys):
    """``config:`` in a file applies the files it names first, as ``--config`` would: a section the file writes
    overrides theirs key by key (with jsonargparse alone it would replace the whole section), and a file missing
    or a circle is said in one line."""
    mine = tmp_path / "mine.yaml"
    mine.write_text(f"config: {CONFIGS / 'qwen3_5-4b-vla0.yaml'}\ntrainer:\n  max_steps: 100\n")
    resolved = print_config(["--config", str(mine)], capsys)
    expected = print_config(
        ["--config", str(CONFIGS / "qwen3_5-4b-vla0.yaml"), "--trainer.max_steps=100"], capsys
    )
    assert resolved == expected and resolved["trainer"]["precision"] == "bf16-mixed"
    (tmp_path / "missing.yaml").write_text("config: [nothere.yaml]\n")
    (tmp_path / "a.yaml").write_text("config: b.yaml\n")
    (tmp_path / "b.yaml").write_text("config: [a.yaml]\n")
    for name, message in (("missing", "config: 'nothere.yaml' does not exist"), ("a", "in a circle")):
        with pytest.raises(SystemExit):
            build_cli(["--config", str(tmp_path / f"{name}.yaml")], run=False)
        assert message in capsys.readouterr().err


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
