"""Every shipped YAML is parsed and instantiated through the real CLI (tiny backbone for hub ids)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from clap_lightning.lightning_cli import build_cli, config_files
from tests.conftest import random_episode, write_libero_hdf5

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
TRAINING_CONFIGS = sorted(p for p in CONFIGS.glob("*.yaml"))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("libero")
    write_libero_hdf5(
        folder / "KITCHEN_SCENE1_put_the_bowl_demo.hdf5", [random_episode(10, s) for s in range(10)]
    )
    return folder


def config_text(config: Path) -> str:
    """The text of ``config`` and of the files it builds on (its ``config:`` key)."""
    return "\n".join(file.read_text() for file in config_files(config))


def overrides(config: Path, tiny_model_dir: str, data_dir: Path) -> list[str]:
    text = config_text(config)
    args = []
    if "backbones.Qwen3_5Backbone" in text:
        args += [f"--model.backbone.init_args.model_name_or_path={tiny_model_dir}"]
    if "LiberoHdf5Source" in text:
        args += [f"--data.source.init_args.files=[{data_dir}]"]
    return args


def test_there_are_configs_for_every_size_and_representation():
    names = {p.stem for p in TRAINING_CONFIGS}
    for size in ("0.8b", "2b", "4b"):
        for representation in ("vla0", "clap", "clap-masked"):
            assert f"qwen3_5-{size}-{representation}" in names
    assert "quickstart" in names


@pytest.mark.parametrize("config", TRAINING_CONFIGS, ids=lambda p: p.stem)
def test_config_parses_and_instantiates(config, tiny_model_dir, data_dir, tmp_path):
    args = [
        "--config",
        str(config),
        *overrides(config, tiny_model_dir, data_dir),
        f"--trainer.default_root_dir={tmp_path}",
    ]
    cli = build_cli(args, run=False)
    model, data = cli.model, cli.datamodule
    if "ClapRepresentation" in config_text(config) and "qwen3_5-" not in config.stem:
        assert type(model.representation).__name__ == "ClapRepresentation"
        assert model.representation.mask_p_max == 0.0
    if "qwen3_5-" in config.stem:
        representation = "Vla0Representation" if config.stem.endswith("vla0") else "ClapRepresentation"
        assert type(model.representation).__name__ == representation
        assert model.representation.mask_p_max == (0.4 if "masked" in config.stem else 0.0)
        assert data.batch_size == 16 and cli.trainer.max_steps == 17000
        assert cli.trainer.precision == "bf16-mixed"
        optimizer = model.configure_optimizers()
        assert optimizer.defaults["lr"] == 5e-6 and optimizer.defaults["weight_decay"] == 1e-10
        size = config.stem.split("-")[1].upper()
        assert model.backbone.init_args["size"] == size
        assert model.backbone.init_args["gradient_checkpointing"] == (size == "4B")


def test_unknown_config_key_is_rejected_with_its_name(tiny_model_dir, data_dir, capsys):
    config = CONFIGS / "qwen3_5-0.8b-clap.yaml"
    args = [
        "--config",
        str(config),
        *overrides(config, tiny_model_dir, data_dir),
        "--model.representation.init_args.horizn=8",
    ]
    with pytest.raises(SystemExit):
        build_cli(args, run=False)
    assert "horizn" in capsys.readouterr().err


def test_print_config_shows_the_resolved_plugins(tiny_model_dir, data_dir, capsys):
    config = CONFIGS / "qwen3_5-0.8b-vla0.yaml"
    with pytest.raises(SystemExit):
        build_cli(["--config", str(config), "--print_config"], run=False)
    out = capsys.readouterr().out
    assert "Vla0Representation" in out and "Qwen3_5Backbone" in out and "size: 0.8B" in out


def test_learning_benchmark_config_layers_on_the_quickstart(tmp_path):
    args = ["--config", str(CONFIGS / "quickstart.yaml")]
    args += ["--config", str(CONFIGS / "examples" / "learning_benchmark.yaml")]
    cli = build_cli([*args, f"--trainer.default_root_dir={tmp_path}"], run=False)
    data = cli.datamodule
    # every recorded step and images without crops or jitter; no robot state (the paper's inputs)
    assert data.train_stride == 1 and data.val_source is None
    assert data.image.crop_scale == 1.0 and data.image.brightness == 0.0 and data.image.image_size == 128
    assert data.source.recording.init_states == list(range(10, 20)) and data.source.replay_bins == 1000
    assert cli.trainer.max_steps == 6000
    assert (
        cli.model.scheduler_factory(torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=1.0)).total_steps
        == 6000
    )
    assert not data.state
    assert not any(type(c).__name__ == "LiberoRolloutCallback" for c in cli.trainer.callbacks)
    # CLAP with the integers zero-padded to 4 digits
    representation = cli.model.representation
    assert type(representation).__name__ == "ClapRepresentation" and representation.fixed_width
    assert representation.horizon == 8


def test_the_bench_checkpoints_configs_change_only_what_they_say(tmp_path):
    """configs/examples/quickstart_vla0.yaml (the quickstart as VLA-0) and quickstart_every_step.yaml (the learning
    benchmark's recipe on the quickstart's demos): the checkpoints docs/performance.md measures decoding on."""
    from clap_lightning.representations import Vla0Representation

    quickstart = ["--config", str(CONFIGS / "quickstart.yaml")]
    vla0 = build_cli([*quickstart, "--config", str(CONFIGS / "examples" / "quickstart_vla0.yaml")], run=False)
    assert type(vla0.model.representation) is Vla0Representation and vla0.model.representation.horizon == 8
    assert vla0.datamodule.train_stride == 8 and vla0.trainer.max_epochs == 60
    (checkpoints,) = [c for c in vla0.trainer.callbacks if type(c).__name__ == "ModelCheckpoint"]
    assert Path(checkpoints.dirpath).parts[-2:] == ("quickstart_vla0", "checkpoints")
    every = [*quickstart, "--config", str(CONFIGS / "examples" / "learning_benchmark.yaml")]
    every += ["--config", str(CONFIGS / "examples" / "quickstart_every_step.yaml")]
    cli = build_cli(every, run=False)
    data = cli.datamodule
    assert data.train_stride == 1 and not data.state and cli.trainer.max_steps == 3000
    assert Path(data.source.root).name == "simulator_demos" and data.source.recording.init_states == [
        0,
        1,
        2,
        3,
    ]
    assert cli.model.representation.fixed_width
    scheduler = cli.model.scheduler_factory(torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=1.0))
    assert scheduler.total_steps == 3000


@pytest.mark.parametrize("base", ["quickstart.yaml", "qwen3_5-0.8b-clap.yaml"])
def test_clap_suffix_example_swaps_only_the_representation(base, tiny_model_dir, data_dir, tmp_path):
    from clap_lightning.representations import ClapSuffixRepresentation

    config = CONFIGS / base
    args = ["--config", str(config), "--config", str(CONFIGS / "examples" / "clap_suffix.yaml")]
    cli = build_cli([*args, *overrides(config, tiny_model_dir, data_dir)], run=False)
    assert type(cli.model.representation) is ClapSuffixRepresentation
    assert cli.model.representation.horizon == 8 and not cli.model.representation.enable_thinking


def test_the_rollout_protocol_is_one_nested_option(tiny_model_dir, data_dir, tmp_path, capsys):
    from clap_lightning.cli import main

    cli = build_cli(["--config", str(CONFIGS / "quickstart.yaml")], run=False)
    (callback,) = [c for c in cli.trainer.callbacks if type(c).__name__ == "LiberoRolloutCallback"]
    protocol = callback.protocol
    assert (protocol.camera_size, protocol.hard_reset, protocol.seed) == (128, False, 7)
    with pytest.raises(SystemExit):
        main(["evaluate", "--protocol.camera_size", "64", "--protocol.ensemble", "0.5", "--print_config"])
    printed = capsys.readouterr().out
    assert "protocol:\n  seed: 7" in printed and "camera_size: 64" in printed and "ensemble: 0.5" in printed
