"""The CLI entry point end to end: a seeded short fit with exact losses, its checkpoint acting, early errors."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from clap_lightning.cli import main
from tests.conftest import random_episode, write_libero_hdf5

# Seeded run on CPU (torch 2.13, one thread, the default ``torch`` image backend): the first three training losses.
EXPECTED_LOSSES = [7.15297985, 6.3821106, 5.98218107]


def write_config(tmp_path: Path, files: str, representation: str = "ClapRepresentation") -> Path:
    config = tmp_path / "fit.yaml"
    config.write_text(
        f"""
seed_everything: 0
model:
  backbone:
    class_path: backbones.TinyBackbone
  representation:
    class_path: clap_lightning.representations.{representation}
  optimizer:
    class_path: torch.optim.AdamW
    init_args: {{lr: 0.001, weight_decay: 1.0e-10}}
  val_generate_batches: 1
data:
  source:
    class_path: clap_lightning.data.LiberoHdf5Source
    init_args:
      files: [{files}]
  val_episodes: 1
  batch_size: 2
  num_workers: 0
  val_max_samples: 2
trainer:
  accelerator: cpu
  max_epochs: 1
  limit_train_batches: 3
  log_every_n_steps: 1
  num_sanity_val_steps: 0
  enable_progress_bar: false
  default_root_dir: {tmp_path}/run
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args: {{save_dir: {tmp_path}/logs, name: fit}}
"""
    )
    return config


def read_metrics(tmp_path: Path) -> list[dict]:
    (path,) = (tmp_path / "logs").rglob("metrics.csv")
    with open(path) as handle:
        return list(csv.DictReader(handle))


def test_seeded_fit_logs_exact_losses_and_its_checkpoint_acts(tmp_path, capfd, recwarn):
    data = tmp_path / "data"
    data.mkdir()
    # named so that LIBERO's task.language (the default instruction convention) is the problem_info text
    write_libero_hdf5(
        data / "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5",
        [random_episode(6, s) for s in range(3)],
    )
    config = write_config(tmp_path, str(data))
    main(["fit", "--config", str(config)])
    printed = capfd.readouterr()
    for noise in ("litlogger", "Loading weights"):  # said by every fit before, useless here
        assert noise not in printed.out + printed.err, noise
    assert not [w for w in recwarn if "LeafSpec" in str(w.message)]
    rows = read_metrics(tmp_path)
    losses = [float(r["train/loss"]) for r in rows if r.get("train/loss")]
    assert len(losses) == 3
    np.testing.assert_allclose(losses, EXPECTED_LOSSES, rtol=1e-4)
    assert any(r.get("val/action_l1") for r in rows) and any(r.get("val/parse_failure_rate") for r in rows)
    assert any(r.get("val/vision_gap") for r in rows)  # logged at the validation epoch's end
    (checkpoint,) = tmp_path.rglob("*.ckpt")
    # `validate` on the checkpoint through the same CLI (statistics come back from the checkpoint).
    main(["validate", "--config", str(config), f"--checkpoint={checkpoint}"])  # Lightning's --ckpt_path

    from clap_lightning.observation import Observation
    from clap_lightning.policy import Policy

    policy = Policy.from_checkpoint(str(checkpoint))
    assert policy.metadata.stats.dim == 7 and policy.metadata.units.meters_per_unit == 0.05
    frame = np.zeros((32, 32, 3), np.uint8)
    chunk = policy.act(Observation(frame, frame, "put the bowl on the plate"))
    assert chunk.shape == (8, 7)
    low, high = np.array(policy.metadata.stats.min), np.array(policy.metadata.stats.max)
    assert ((chunk >= low - 1e-6) & (chunk <= high + 1e-6)).all()


def test_missing_data_file_fails_before_training(tmp_path):
    config = write_config(tmp_path, str(tmp_path / "missing.hdf5"))
    with pytest.raises(FileNotFoundError, match="missing.hdf5"):
        main(["fit", "--config", str(config)])
    assert not (tmp_path / "run").exists() or not list((tmp_path / "run").rglob("*.ckpt"))


def test_a_schedule_shorter_than_the_run_fails_before_the_first_step(tmp_path, libero_file):
    """OneCycleLR raises at its first step past ``total_steps``: refused before training, naming both keys."""
    config = write_config(tmp_path, libero_file)
    override = tmp_path / "schedule.yaml"
    override.write_text(
        "model:\n  lr_scheduler:\n    class_path: torch.optim.lr_scheduler.OneCycleLR\n"
        "    init_args: {max_lr: 0.001, total_steps: 2}\n"
    )
    with pytest.raises(
        ValueError, match=r"total_steps is 2, but the trainer will take 3 .*trainer.max_epochs 1"
    ):
        main(["fit", "--config", str(config), "--config", str(override)])
    assert not list(tmp_path.rglob("*.ckpt")) and not list(tmp_path.rglob("metrics.csv"))


def test_a_schedule_whose_length_is_left_out_spans_the_run(tmp_path, libero_file):
    """OneCycleLR without ``total_steps``: the trainer's optimizer steps (3 here), whatever the data gives."""
    import torch

    config = write_config(tmp_path, libero_file)
    override = tmp_path / "schedule.yaml"
    override.write_text(
        "model:\n  lr_scheduler:\n    class_path: torch.optim.lr_scheduler.OneCycleLR\n"
        "    init_args: {max_lr: 0.001}\n  val_generate_batches: 0\n"
    )
    main(["fit", "--config", str(config), "--config", str(override)])
    (checkpoint,) = tmp_path.rglob("*.ckpt")
    (scheduler,) = torch.load(checkpoint, weights_only=False)["lr_schedulers"]
    assert scheduler["total_steps"] == 3 and scheduler["last_epoch"] == 3


def test_unknown_command_names_the_known_ones():
    with pytest.raises(SystemExit, match="known commands: fit, validate, evaluate"):
        main(["train"])
    with pytest.raises(SystemExit, match="unknown command 'evalute'; did you mean 'evaluate'"):
        main(["evalute"])


@pytest.mark.parametrize("command", ["test", "predict"])
def test_lightnings_test_and_predict_are_not_offered(command):
    """The module has no test or predict step: the commands are not advertised, so they are not accepted."""
    with pytest.raises(SystemExit, match=f"unknown command {command!r}"):
        main([command])


@pytest.mark.parametrize("argv", [[], ["--help"], ["-h"]])
def test_top_level_help_lists_every_command_with_one_line(argv, capsys):
    from clap_lightning.cli import COMMANDS
    from clap_lightning.cli_parser import TRAINER_COMMANDS

    main(argv)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "usage: python -m clap_lightning COMMAND [options]"
    listed = [line.split()[0] for line in lines if line.startswith("  ")]
    assert listed == [*TRAINER_COMMANDS, *COMMANDS]
    assert len(listed) == 10 and "test" not in listed and "predict" not in listed
    assert "  show-data        training samples as the model sees them (HTML)" in lines


def test_a_misspelt_key_is_one_line_naming_the_key_meant(capsys, tmp_path):
    from clap_lightning.cli import console_main

    with pytest.raises(SystemExit) as exit_:
        console_main(["fit", "--data.batchsize=8"])
    assert exit_.value.code == 2
    assert capsys.readouterr().err == (
        "python -m clap_lightning fit: error: unrecognized arguments: --data.batchsize=8; did you mean "
        "--data.batch_size? (python -m clap_lightning fit --help lists the options)\n"
    )
    config = tmp_path / "misspelt.yaml"
    config.write_text("data:\n  batchsize: 2\n")
    with pytest.raises(SystemExit):
        console_main(["fit", "--config", str(config)])
    assert capsys.readouterr().err == (
        "python -m clap_lightning fit: error: Subcommand 'fit' does not accept option 'data.batchsize'; did you "
        "mean --data.batch_size? (python -m clap_lightning fit --help lists the options)\n"
    )
    with pytest.raises(SystemExit):
        console_main(["fit", "--help"])
    assert capsys.readouterr().out.startswith("usage: python -m clap_lightning fit [-c CONFIG]")
    with pytest.raises(SystemExit):
        console_main(["evaluate", "--episodes_per_taks", "3"])
    err = capsys.readouterr().err
    assert err.startswith("python -m clap_lightning evaluate: error: ") and err.count("\n") == 1
    assert "did you mean --episodes_per_task?" in err


def test_a_user_error_is_one_line_and_the_debug_variable_raises_it(tmp_path, capsys, monkeypatch):
    from clap_lightning.cli import console_main

    missing = tmp_path / "missing.ckpt"
    args = [
        "evaluate",
        "--ckpt_path",
        str(missing),
        "--suites",
        "[libero_spatial]",
        "--episodes_per_task",
        "1",
    ]
    monkeypatch.delenv("CLAP_LIGHTNING_DEBUG", raising=False)
    with pytest.raises(SystemExit) as exit_:
        console_main(args)  # --ckpt_path: Lightning's spelling of --checkpoint, accepted
    assert exit_.value.code == 1
    assert capsys.readouterr().err == (
        f"python -m clap_lightning evaluate: error: checkpoint {str(missing)!r} does not exist "
        "(CLAP_LIGHTNING_DEBUG=1 shows the traceback)\n"
    )
    monkeypatch.setenv("CLAP_LIGHTNING_DEBUG", "1")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        console_main(args)


def test_print_config_fails_on_missing_required_keys_as_fit_would(capsys, tmp_path):
    from clap_lightning.cli import console_main

    with pytest.raises(SystemExit) as exit_:
        console_main(["fit", "--print_config"])
    assert exit_.value.code == 2
    printed = capsys.readouterr()
    assert printed.out == ""
    assert (
        "the following arguments are required: fit.model.backbone, fit.model.representation, fit.data.source"
        in (printed.err)
    )
    with pytest.raises(SystemExit) as exit_:
        console_main(["serve", "--print_config"])  # the plain commands alike
    assert exit_.value.code == 2
    assert "the following arguments are required: checkpoint" in capsys.readouterr().err
    config = write_config(tmp_path, str(tmp_path / "demos"))
    with pytest.raises(SystemExit) as exit_:
        console_main(["fit", "--config", str(config), "--print_config"])
    assert exit_.value.code == 0 and "class_path: backbones.TinyBackbone" in capsys.readouterr().out


def test_one_spelling_per_option_across_commands(capsys):
    from clap_lightning.cli import command_arguments
    from clap_lightning.cli_parser import checkpoint_spelling

    assert command_arguments("serve", ["--ckpt_path", "a.ckpt", "--port", "1"]) == [
        "--checkpoint",
        "a.ckpt",
        "--port",
        "1",
    ]
    assert command_arguments("bench", ["--ckpt_path=a.ckpt"]) == ["--checkpoint=a.ckpt"]
    # evaluate's selection, nested or flat
    assert command_arguments("evaluate", ["--suites", "[libero_goal]", "--init_states=30:50"]) == [
        "--selection.suites",
        "[libero_goal]",
        "--selection.init_states=30:50",
    ]
    # and Lightning's commands take --checkpoint for their --ckpt_path
    assert checkpoint_spelling(["--config", "c.yaml", "--checkpoint=last"], "--ckpt_path") == [
        "--config",
        "c.yaml",
        "--ckpt_path=last",
    ]
    assert command_arguments("show-data", ["--config", "a.yaml", "--samples", "2", "--config=b.yaml"]) == [
        "--samples",
        "2",
        "--config=[a.yaml, b.yaml]",
    ]
    assert capsys.readouterr().err == ""
    assert command_arguments("show-data", ["--configs", "[a.yaml, b.yaml]"]) == ["--config=[a.yaml, b.yaml]"]
    assert capsys.readouterr().err == (
        "python -m clap_lightning show-data: --configs is deprecated; give each file as --config FILE, as for fit\n"
    )


def test_device_none_means_cuda_when_available_in_every_command(monkeypatch):
    import inspect

    import torch

    from clap_lightning.commands import bench, evaluate, serve
    from clap_lightning.policy import Policy

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert Policy.default_device(None) == "cpu" and Policy.default_device("cuda:1") == "cuda:1"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert Policy.default_device(None) == "cuda:0" and Policy.default_device(None, local_rank=3) == "cuda:3"
    for command in (bench.bench, serve.serve, evaluate.evaluate):
        assert "None: CUDA when available" in inspect.getdoc(command), command.__name__


def test_a_large_evaluation_says_how_many_episodes_before_it_starts(monkeypatch, capsys):
    from clap_lightning.commands.evaluate import evaluate
    from clap_lightning.results import evaluation
    from clap_lightning.sim.protocol import EpisodeSelection

    monkeypatch.setattr(evaluation, "run_evaluation", lambda *args: {"ran": len(args[1].keys())})
    assert evaluate(policy="expert", progress=False) == {"ran": 2000}
    assert capsys.readouterr().out == (
        "evaluate: 2000 episodes (4 suites, 50 init states per task) into eval_results.json; --suites, "
        "--task_ids and --episodes_per_task narrow it, a rerun resumes it\n"
    )
    assert evaluate(
        policy="expert", selection=EpisodeSelection(["libero_spatial"], episodes_per_task=20)
    ) == {"ran": 200}
    assert capsys.readouterr().out == ""


def test_an_unquoted_yaml_range_of_init_states_is_refused_with_the_fix(tmp_path):
    from clap_lightning.cli import command_parser

    config = tmp_path / "evaluate.yaml"
    config.write_text("selection:\n  init_states: 30:50\n")
    _, parser = command_parser("evaluate")
    parsed = parser.parse_args(["--config", str(config)])
    assert parsed.selection.init_states == 1850  # YAML 1.1's base-60 integer
    with pytest.raises(
        ValueError, match=r"init_states 1850 is one number.*quote the range \(init_states: '30:50'\)"
    ):
        parser.instantiate_classes(parsed)
    config.write_text("selection:\n  init_states: '30:50'\n")
    selection = parser.instantiate_classes(parser.parse_args(["--config", str(config)])).selection
    assert selection.selected_init_states() == list(range(30, 50))


def test_replay_bins_that_differ_from_the_representation_fail_before_recording(tmp_path, monkeypatch):
    pytest.importorskip("libero.libero", reason="the source's check validates the suite with LIBERO")
    from clap_lightning.recording import record

    monkeypatch.setattr(record, "LiberoEnv", lambda *a, **k: pytest.fail("an env was built"))
    with pytest.raises(
        ValueError, match="data.source.replay_bins=1000 .* model.representation writes 256 bins"
    ):
        main(
            [
                "fit",
                "--config",
                str(Path(__file__).resolve().parents[2] / "configs" / "quickstart.yaml"),
                f"--data.source.init_args.root={tmp_path}",
                "--model.representation.init_args.num_bins=256",
            ]
        )


def test_show_data_renders_samples_as_the_model_sees_them(tmp_path):
    import base64
    import io
    import re

    from PIL import Image

    path = write_libero_hdf5(tmp_path / "demo.hdf5", [random_episode(20, seed=s) for s in range(2)])
    config = write_config(tmp_path, str(path))
    output = tmp_path / "show.html"
    main(
        [
            "show-data",
            "--config",
            str(config),
            "--output",
            str(output),
            "--samples",
            "3",
            "--overrides",
            "[--model.representation.init_args.mask_p_max=0.9, --model.representation.init_args.unmasked_prob=0.0]",
        ]
    )
    page = output.read_text()
    images = re.findall(r"base64,([A-Za-z0-9+/=]+)'", page)
    assert len(images) == 3
    with Image.open(io.BytesIO(base64.b64decode(images[0]))) as image:
        assert image.size == (224, 224)  # the default squashed_halves tiling the processor receives
    assert page.count("<b>prompt</b>") == 3 and "&lt;|image_pad|&gt; × " in page
    assert page.count("&lt;/think&gt;") >= 6  # in every target and every masked input
    assert "class='masked'>?</b>" in page  # masking on: the model input shows the ? the loss does not see
    with pytest.raises(FileNotFoundError, match="show-data --config: .*nope.yaml"):
        main(["show-data", "--config", str(tmp_path / "nope.yaml")])
