"""Faults survived, on the real process: ``python -m clap_lightning fit`` killed (SIGKILL) or stopped (SIGTERM)
mid-epoch and resumed with the README's command reaches the uninterrupted run's weights; an ``evaluate`` killed
mid-run leaves a results file that resumes to the uninterrupted run's episodes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from tests.conftest import random_episode, write_libero_hdf5

ROOT = Path(__file__).resolve().parents[2]
TOTAL, CUT = 7, 3  # 5 batches per epoch: the faults land in the first epoch, the run ends in the second


def _env() -> dict:
    # the subprocess imports this checkout (and `tests.ops.fault_callbacks`) whatever its working folder
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def _resumable_config(folder: Path, every_n_train_steps: int) -> str:
    """configs/examples/resumable_fit.yaml with its checkpoint interval shortened for a 7-step run."""
    config = yaml.safe_load((ROOT / "configs/examples/resumable_fit.yaml").read_text())
    config["trainer"]["callbacks+"][0]["init_args"]["every_n_train_steps"] = (
        every_n_train_steps  # appended to the base's
    )
    path = folder / "resumable_fit.yaml"
    path.write_text(yaml.safe_dump(config))
    return str(path)


def _fit(folder: Path, data: str, every: int, fault: str | None = None) -> subprocess.CompletedProcess:
    """``fit --config ... --config resumable_fit.yaml --ckpt_path last`` in ``folder`` (its checkpoints go to
    ``folder/runs/resumable/checkpoints``); ``fault`` sends that signal to the process before step CUT + 1."""
    folder.mkdir(exist_ok=True)
    args = [
        sys.executable,
        "-m",
        "clap_lightning",
        "fit",
        "--config",
        _resumable_config(folder, every),
        "--model.backbone=backbones.TinyBackbone",
        "--model.representation=clap_lightning.representations.Vla0Representation",
        "--model.optimizer=torch.optim.AdamW",
        "--model.optimizer.init_args.lr=0.01",
        "--model.val_generate_batches=0",
        "--data.source.class_path=clap_lightning.data.LiberoHdf5Source",
        f"--data.source.init_args.files=[{data}]",
        "--data.batch_size=2",
        "--data.image.image_size=32",
        "--trainer.accelerator=cpu",
        "--trainer.logger=lightning.pytorch.loggers.CSVLogger",
        "--trainer.logger.save_dir=logs",
        "--trainer.enable_model_summary=false",
        "--trainer.limit_val_batches=0",
        f"--trainer.max_steps={TOTAL}",
        "--ckpt_path=last",
    ]
    if fault is not None:
        args += ["--trainer.callbacks+=tests.ops.fault_callbacks.SignalAt", f"--trainer.callbacks.step={CUT}"]
        args += [f"--trainer.callbacks.signal={fault}"]
    return subprocess.run(args, cwd=folder, env=_env(), capture_output=True, text=True, timeout=600)


def _weights(folder: Path) -> dict[str, torch.Tensor]:
    checkpoint = torch.load(
        folder / "runs/resumable/checkpoints/last.ckpt", map_location="cpu", weights_only=False
    )
    assert checkpoint["global_step"] == TOTAL
    return checkpoint["state_dict"]


@pytest.mark.slow
def test_fit_terminated_saves_a_checkpoint_and_resumes_to_the_same_weights(tmp_path):
    """SIGTERM (a preemption notice); SIGKILL and the README's resume command are
    ``test_ops_resume.py::test_fit_sigkilled_mid_epoch_resumes_with_the_same_command``."""
    data = write_libero_hdf5(tmp_path / "demo.hdf5", [random_episode(5, seed=s) for s in range(2)], size=16)
    full = _fit(tmp_path / "full", data, every=1)
    assert full.returncode == 0, full.stderr[-3000:]
    reference = _weights(tmp_path / "full")

    # SIGTERM before step 4, no periodic checkpoint (every 200 steps): Lightning finishes step 4, then the
    # ModelCheckpoint's save_on_exception writes it; the process exits with 143
    stopped = _fit(tmp_path / "stopped", data, every=200, fault="SIGTERM")
    assert stopped.returncode == 128 + signal.SIGTERM, stopped.stderr[-3000:]
    assert "stopped by SIGTERM" in stopped.stderr
    saved = tmp_path / "stopped/runs/resumable/checkpoints"
    assert torch.load(saved / "last.ckpt", weights_only=False)["global_step"] == CUT + 1
    assert (saved / f"step={CUT + 1}.ckpt").is_file()

    resumed = _fit(tmp_path / "stopped", data, every=200)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    weights = _weights(tmp_path / "stopped")
    assert weights.keys() == reference.keys()
    for key, value in reference.items():
        assert torch.equal(weights[key], value), key


EVALUATE = """
import sys
from tests.ops.test_ops_faults import run_fake_evaluation

run_fake_evaluation(sys.argv[1], num_workers=2, step_delay=float(sys.argv[2]))
"""
EPISODE_FIELDS = ("suite", "task_id", "episode", "success", "steps", "queries", "error")


def run_fake_evaluation(output: str, num_workers: int, step_delay: float = 0.0) -> dict:
    """``evaluate`` of 8 episodes (libero_goal tasks 0, 1; init states 0..3) with the fake env and chunk policy."""
    from clap_lightning.commands.evaluate import evaluate
    from clap_lightning.sim.protocol import EpisodeSelection
    from tests.sim.fake_env import FakeChunkPolicy, fake_env_factory

    return evaluate(
        output=output,
        selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0, 1], episodes_per_task=4),
        num_workers=num_workers,
        env_factory=fake_env_factory(step_delay=step_delay),
        policy_factory=FakeChunkPolicy,
        progress=False,
    )


@pytest.fixture(scope="module")
def reference_episodes(tmp_path_factory) -> list[tuple]:
    """The uninterrupted run's episodes (in this process: where it runs changes nothing)."""
    path = tmp_path_factory.mktemp("reference") / "reference.json"
    run_fake_evaluation(str(path), num_workers=0)
    return _episodes(path)


def _evaluate(output: Path, step_delay: float) -> subprocess.Popen:
    """The evaluation library under ``evaluate`` with the fake env and 2 spawned workers, in its own process."""
    command = [sys.executable, "-c", EVALUATE, str(output), str(step_delay)]
    return subprocess.Popen(command, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _episodes(path: Path) -> list[tuple]:
    return [tuple(e[k] for k in EPISODE_FIELDS) for e in json.loads(path.read_text())["episodes"]]


@pytest.mark.parametrize("fault", ["SIGKILL", pytest.param("SIGTERM", marks=pytest.mark.slow)])
def test_evaluate_killed_mid_run_resumes_to_the_same_episodes(tmp_path, fault, reference_episodes):
    import psutil

    assert len(reference_episodes) == 8

    output = tmp_path / "cut.json"
    process = _evaluate(output, 0.1)  # about 1.4 s per episode: the signal lands with episodes running
    deadline = time.monotonic() + 240
    while not (output.is_file() and 2 <= len(json.loads(output.read_text())["episodes"]) < 8):
        assert process.poll() is None and time.monotonic() < deadline, process.stderr.read().decode()[-3000:]
        time.sleep(0.05)  # the file is replaced atomically: every read sees a whole one
    workers = psutil.Process(process.pid).children(recursive=True)
    assert len(workers) >= 2
    process.send_signal(getattr(signal, fault))
    assert process.wait(timeout=60) == -getattr(signal, fault)
    _, alive = psutil.wait_procs(workers, timeout=30)  # orphaned workers notice their parent is gone
    assert not alive

    cut = json.loads(output.read_text())  # a whole JSON file, resumable
    assert cut["complete"] is False and 2 <= len(cut["episodes"]) < 8
    assert set(_episodes(output)) <= set(reference_episodes)
    resumed = run_fake_evaluation(str(output), num_workers=0)
    assert resumed["complete"] is True and _episodes(output) == reference_episodes
    kept = {(e["task_id"], e["episode"]): e for e in cut["episodes"]}
    assert all(
        kept[(e["task_id"], e["episode"])] == e
        for e in resumed["episodes"]
        if (e["task_id"], e["episode"]) in kept
    )  # not run again


def _truncate(path: Path, keep: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


def _one_line_error(argv: list[str]) -> str:
    from clap_lightning.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    message = str(exit_info.value.code)
    assert "\n" not in message and "Traceback" not in message
    return message


def test_a_truncated_checkpoint_is_one_error_naming_it(tmp_path):
    from clap_lightning.resume import check_ckpt_path
    from clap_lightning.unreadable import UnreadableFileError

    path = tmp_path / "cut.ckpt"
    torch.save({"clap_lightning": "{}", "state_dict": {"w": torch.zeros(1000)}}, path)
    _truncate(path)
    message = _one_line_error(["evaluate", "--checkpoint", str(path), "--output", str(tmp_path / "r.json")])
    assert message.startswith(
        f"clap_lightning evaluate: error: checkpoint {str(path)!r} cannot be read, it is "
    )
    assert "truncated or corrupt" in message and "use another checkpoint" in message
    with pytest.raises(UnreadableFileError, match="cut.ckpt"):  # fit / validate --ckpt_path, before any model
        check_ckpt_path(str(path))


def test_a_truncated_results_file_is_one_error_naming_it(tmp_path):
    from clap_lightning.results.file import ResultsFile
    from clap_lightning.unreadable import UnreadableFileError

    path = tmp_path / "run.json"
    run_fake_evaluation(str(path), num_workers=0)
    header = {key: json.loads(path.read_text())[key] for key in ("policy", "fingerprint")}
    _truncate(path)
    with pytest.raises(UnreadableFileError) as error:
        ResultsFile(path, header)
    assert str(error.value).startswith(
        f"results file {str(path)!r} cannot be read, it is truncated or corrupt ("
    )
    assert str(error.value).endswith("pass --overwrite true to start over, or use another --output")
    assert ResultsFile(path, header, overwrite=True).episodes == {}


def test_a_corrupt_demo_file_is_one_error_naming_it(tmp_path):
    from clap_lightning.data import LiberoHdf5Source
    from clap_lightning.unreadable import UnreadableFileError

    data = write_libero_hdf5(tmp_path / "demo.hdf5", [random_episode(5, seed=0)], size=16)
    _truncate(Path(data))
    with pytest.raises(UnreadableFileError) as error:  # fit checks its sources before building any model
        LiberoHdf5Source(files=[data]).check()
    message = str(error.value)
    assert message.startswith(
        f"HDF5 demonstration file {data!r} cannot be read, it is truncated or corrupt ("
    )
    assert message.endswith("record or copy it again, or leave it out of data.source.init_args.files")
