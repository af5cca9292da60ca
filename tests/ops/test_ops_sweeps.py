"""Experiment-operations configs: loggers (W&B offline, CSV, TensorBoard), strategies, examples and W&B sweeps,
each parsed by the real CLI (tiny backbone substituted for hub ids)."""

from __future__ import annotations

import itertools
import json
import sys
import time
from pathlib import Path

import pytest
import yaml

from clap_lightning.lightning_cli import build_cli
from tests.conftest import random_episode, tiny_paper_config, write_libero_hdf5
from tests.ops.test_ops_lerobot import write_lerobot

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SWEEPS = sorted((CONFIGS / "sweeps").glob("*.yaml"))


@pytest.fixture(autouse=True)
def _argv(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["clap_lightning"])


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("libero")
    write_libero_hdf5(
        folder / "KITCHEN_SCENE1_put_the_bowl_demo.hdf5", [random_episode(6, s) for s in range(10)], size=16
    )
    return folder


def _tiny(tiny_model_dir: str, data_dir: Path) -> list[str]:
    return [
        f"--model.backbone.init_args.model_name_or_path={tiny_model_dir}",
        f"--data.source.init_args.files=[{data_dir}]",
    ]


def agent_runs(sweep: dict, limit: int = 4) -> list[list[str]]:
    """Argument lists as ``wandb agent`` renders ``${args}`` (``--key=value``): grid points, or range ends."""
    axes = []
    for key, spec in sweep["parameters"].items():
        values = spec["values"] if "values" in spec else [spec["min"], spec["max"]]
        axes.append([f"--{key}={value}" for value in values])
    combos = list(itertools.product(*axes))
    picks = [combos[round(i * (len(combos) - 1) / max(limit - 1, 1))] for i in range(min(limit, len(combos)))]
    return [list(c) for c in picks]


def command_args(sweep: dict, rendered: list[str]) -> list[str]:
    command = sweep["command"]
    assert command[:5] == ["${env}", "python", "-m", "clap_lightning", "fit"], command
    args = [a for a in command[5:] if a != "${args}"]
    assert command[-1] == "${args}"
    return [str(CONFIGS.parent / a) if a.startswith("configs/") else a for a in args] + rendered


@pytest.mark.parametrize("sweep_file", SWEEPS, ids=lambda p: p.stem)
def test_sweep_runs_parse_through_the_cli(sweep_file, tiny_model_dir, data_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")
    sweep = yaml.safe_load(sweep_file.read_text())
    assert sweep["metric"] == {"name": "rollout/success", "goal": "maximize"}
    for rendered in agent_runs(sweep):
        args = [
            *command_args(sweep, rendered),
            *_tiny(tiny_model_dir, data_dir),
            f"--trainer.default_root_dir={tmp_path}",
        ]
        cli = build_cli(args, run=False)
        swept = dict(a[2:].split("=", 1) for a in rendered)
        model = cli.model
        if "model.representation" in swept:
            assert f"{type(model.representation).__module__}.{type(model.representation).__name__}".endswith(
                swept["model.representation"].rsplit(".", 1)[-1]
            )
        if "model.representation.init_args.mask_p_max" in swept:
            assert model.representation.mask_p_max == float(
                swept["model.representation.init_args.mask_p_max"]
            )
        if "model.optimizer.init_args.lr" in swept:
            optimizer = model.optimizer_factory([p for p in model.parameters()][:1])
            assert optimizer.defaults["lr"] == pytest.approx(float(swept["model.optimizer.init_args.lr"]))
        if "model.backbone.init_args.size" in swept:
            assert model.backbone.init_args["size"] == swept["model.backbone.init_args.size"]
        assert type(cli.trainer.logger).__name__ == "WandbLogger"


def agent_command(sweep: dict, values: dict, before_args: list[str]) -> list[str]:
    """The command line ``wandb agent`` runs for a draw of ``values``, rendered by wandb's own code (its sweep
    utilities, as ``wandb_agent.Agent._command_run`` uses them), with ``before_args`` placed before ``${args}``."""
    from wandb.sdk.launch.sweeps.utils import create_sweep_command, create_sweep_command_args

    variables = create_sweep_command_args({"args": {key: {"value": v} for key, v in values.items()}})
    variables |= {"env": ["/usr/bin/env"], "interpreter": ["python"], "program": [sweep["program"]]}
    command = []
    for chunk in create_sweep_command(list(sweep["command"])):
        if chunk == "${args}":
            command += before_args
        command += variables[chunk[2:-1]] if chunk.startswith("${") else [chunk]
    return command


def offline_history(run: Path, until: str, timeout_s: float = 60.0) -> list[dict]:
    """The history rows of an offline W&B run (its ``run-*.wandb`` file: wandb's record log, 32 KiB blocks of
    ``(crc32, length, kind)``-framed protobuf records), read again until a row holds ``until``: wandb's service
    process may still be writing it after ``wandb.finish()``."""
    import struct

    from wandb.proto import wandb_internal_pb2

    (file,) = run.glob("run-*.wandb")
    deadline = time.monotonic() + timeout_s
    while True:
        data, rows, position, pieces = file.read_bytes(), [], 7, b""
        assert data[:4] == b":W&B", data[:7]
        while position + 7 <= len(data):
            if (left := 32768 - position % 32768) < 7:  # a block's tail too short for a header is padding
                position += left
                continue
            _, length, kind = struct.unpack("<IHB", data[position : position + 7])
            pieces += data[position + 7 : position + 7 + length]
            position += 7 + length
            if kind in (1, 4):  # a whole record, or the last piece of one
                record = wandb_internal_pb2.Record()
                record.ParseFromString(pieces)
                pieces = b""
                if record.WhichOneof("record_type") == "history":
                    items = record.history.item  # a key with "/" is stored split, in nested_key
                    rows.append(
                        {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in items}
                    )
        if any(until in row for row in rows) or time.monotonic() > deadline:
            return rows
        time.sleep(0.5)


# each parameter's last value or its range's top, by name as W&B's sweep engine hands them to the agent
AGENT_ARGS = {
    "backbone_size": ["--model.backbone.init_args.size=4B", "--model.optimizer.init_args.lr=2e-05"],
    "representation_masking_lr": [
        "--model.optimizer.init_args.lr=1e-05",
        "--model.representation=clap_lightning.representations.Vla0Representation",
        "--model.representation.init_args.mask_p_max=0.4",
    ],
}


@pytest.mark.parametrize("sweep_file", SWEEPS, ids=lambda p: p.stem)
def test_a_sweep_run_logs_the_sweep_metric_to_its_wandb_run(
    sweep_file, tiny_model_dir, data_dir, tmp_path, monkeypatch
):
    """One run of each sweep as its agent would start it, shrunk to two steps of the tiny model: its offline W&B
    run holds the metric the sweep optimises."""
    from clap_lightning.cli import main

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    monkeypatch.chdir(tmp_path)  # configs/loggers/wandb.yaml writes under ./runs
    sweep = yaml.safe_load(sweep_file.read_text())
    parameters = sorted(sweep["parameters"].items())
    values = {key: spec["values"][-1] if "values" in spec else spec["max"] for key, spec in parameters}
    command = agent_command(sweep, values, tiny_paper_config(tiny_model_dir, data_dir, tmp_path))
    assert command[:5] == ["/usr/bin/env", "python", "-m", "clap_lightning", "fit"]
    rendered = AGENT_ARGS[sweep_file.stem]
    assert command[-len(rendered) :] == rendered  # --key=value, last: they override everything before
    main([str(CONFIGS.parent / a) if a.startswith("configs/") else a for a in command[4:]])
    import wandb

    wandb.finish()
    wandb.teardown()  # the next run in this process reads its environment (WANDB_DIR) afresh
    (run,) = (tmp_path / "runs" / "wandb").glob("offline-run-*")
    metric = sweep["metric"]["name"]
    history = offline_history(run, until=metric)
    assert [row[metric] for row in history if metric in row] == [0]  # two steps: the fake env's episode fails
    assert any("val/action_l1" in row for row in history), history


@pytest.mark.parametrize("logger", ["wandb", "csv", "tensorboard"])
def test_logger_configs_log_config_and_losses_offline(
    logger, tiny_model_dir, data_dir, tmp_path, monkeypatch
):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    monkeypatch.chdir(tmp_path)  # the logger configs write under ./runs
    args = [
        "fit",
        "--config",
        str(CONFIGS / "qwen3_5-0.8b-clap.yaml"),
        "--config",
        str(CONFIGS / "loggers" / f"{logger}.yaml"),
        *_tiny(tiny_model_dir, data_dir),
        "--model.representation.init_args.max_think_tokens=8",
        "--model.val_generate_batches=0",
        "--data.batch_size=2",
        "--data.num_workers=0",
        "--data.val_episodes=1",
        "--data.val_max_samples=2",
        "--data.image.image_size=32",
        "--trainer.accelerator=cpu",
        "--trainer.precision=32-true",
        "--trainer.max_steps=2",
        "--trainer.log_every_n_steps=1",
        "--trainer.val_check_interval=2",
        "--trainer.enable_progress_bar=false",
        "--trainer.callbacks=[]",
        "--trainer.enable_checkpointing=false",
        f"--trainer.default_root_dir={tmp_path}",
    ]
    cli = build_cli(args)
    runs = tmp_path / "runs"
    if logger == "wandb":
        import wandb

        run_config = dict(cli.trainer.logger.experiment.config)
        assert run_config["model"]["backbone"]["class_path"] == "backbones.Qwen3_5Backbone"
        wandb.finish()  # flushes the offline run file
        offline = list(runs.glob("wandb/offline-run-*"))
        assert len(offline) == 1, list(runs.rglob("*"))[:20]
        file = next(offline[0].glob("run-*.wandb"))  # protobuf records: names stored verbatim
        # wandb's service process writes the file: after finish() it can still hold only its header for a moment
        deadline = time.monotonic() + 60
        while b"val/loss" not in (record := file.read_bytes()) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert b"train/loss" in record and b"val/loss" in record and b"mask_p_max" in record
    elif logger == "csv":
        version = next(runs.glob("csv/*/version_*"))
        metrics = (version / "metrics.csv").read_text()
        assert "train/loss" in metrics and "val/loss" in metrics
        assert "Qwen3_5Backbone" in (version / "hparams.yaml").read_text()
    else:
        assert list(runs.glob("tensorboard/**/events.out.tfevents.*"))
    assert cli.trainer.global_step == 2


def test_strategy_configs_build_their_strategies():
    """DDP / FSDP YAMLs type-check against Lightning's strategy signatures (FSDP needs GPUs to run)."""
    from jsonargparse import ArgumentParser
    from lightning.pytorch.strategies import DDPStrategy, FSDPStrategy, Strategy
    from transformers.models.qwen3_5.modeling_qwen3_5 import Qwen3_5DecoderLayer, Qwen3_5VisionBlock

    built = {}
    for name in ("ddp", "fsdp"):
        config = yaml.safe_load((CONFIGS / "strategies" / f"{name}.yaml").read_text())
        assert config["trainer"]["devices"] == 8
        parser = ArgumentParser()
        parser.add_argument("--strategy", type=Strategy)
        built[name] = parser.instantiate_classes(
            parser.parse_object({"strategy": config["trainer"]["strategy"]})
        ).strategy
    assert (
        isinstance(built["ddp"], DDPStrategy) and built["ddp"]._ddp_kwargs["find_unused_parameters"] is False
    )
    assert isinstance(built["fsdp"], FSDPStrategy)
    policy = built["fsdp"].kwargs["auto_wrap_policy"]
    assert set(policy._module_classes) == {Qwen3_5DecoderLayer, Qwen3_5VisionBlock}


def test_example_configs_instantiate(tiny_model_dir, tmp_path):
    root = write_lerobot(tmp_path / "lerobot", "v3.0", [random_episode(9, s) for s in range(10)])
    cli = build_cli(
        [
            "--config",
            str(CONFIGS / "examples" / "lerobot_libero.yaml"),
            f"--model.backbone.init_args.model_name_or_path={tiny_model_dir}",
            f"--data.source.init_args.root={root}",
            f"--trainer.default_root_dir={tmp_path}",
            "--trainer.accelerator=cpu",
        ],
        run=False,
    )
    assert cli.datamodule.source.rotate_180 is False  # LeRobot LIBERO copies are stored upright already
    assert len(cli.datamodule.source.episodes()) == 10
    assert any(type(c).__name__ == "RichProgressBar" for c in cli.trainer.callbacks)
    data_dir = tmp_path / "h5"
    data_dir.mkdir()
    write_libero_hdf5(
        data_dir / "KITCHEN_SCENE1_x_demo.hdf5", [random_episode(6, s) for s in range(10)], size=16
    )
    cli = build_cli(
        [
            "--config",
            str(CONFIGS / "qwen3_5-0.8b-clap.yaml"),
            "--config",
            str(CONFIGS / "examples" / "resumable_fit.yaml"),
            *_tiny(tiny_model_dir, data_dir),
            f"--trainer.default_root_dir={tmp_path}",
            "--trainer.accelerator=cpu",
            "--trainer.precision=32-true",
        ],
        run=False,
    )
    # the base's callbacks stay; the overlay's ModelCheckpoint comes after them, in the folder its comment states
    names = [type(c).__name__ for c in cli.trainer.callbacks]
    assert {"LearningRateMonitor", "LiberoRolloutCallback"} <= set(names)
    assert names.count("ModelCheckpoint") == 2
    base, resumable = cli.trainer.checkpoint_callbacks
    assert base._every_n_train_steps == 1000 and base.dirpath is None
    assert resumable.save_last and resumable._every_n_train_steps == 200
    assert Path(resumable.dirpath) == Path("runs/resumable/checkpoints").resolve()
