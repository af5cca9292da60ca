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
    main(["validate", "--config", str(config), f"--ckpt_path={checkpoint}"])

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


def test_unknown_command_names_the_known_ones():
    with pytest.raises(SystemExit, match="known commands: fit, validate"):
        main(["train"])


def test_replay_bins_that_differ_from_the_representation_fail_before_recording(tmp_path, monkeypatch):
    pytest.importorskip("libero.libero", reason="the source's check validates the suite with LIBERO")
    from clap_lightning.sim import record

    monkeypatch.setattr(record, "LiberoEnv", lambda *a, **k: pytest.fail("an env was built"))
    with pytest.raises(
        ValueError, match="data.source.replay_bins=1000 .* model.representation writes 256 bins"
    ):
        main(
            [
                "fit",
                "--config",
                str(Path(__file__).resolve().parents[1] / "configs" / "quickstart.yaml"),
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
            "--configs",
            f"[{config}]",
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
    with pytest.raises(FileNotFoundError, match="show-data --configs: .*nope.yaml"):
        main(["show-data", "--configs", f"[{tmp_path / 'nope.yaml'}]"])
