"""A paper config at its real size through ``fit``: the recipe of ``configs/qwen3_5-<size>-<recipe>.yaml`` with
its backbone swapped for the same architecture at the same size with random weights (built offline: the hub
weights cannot be downloaded everywhere), on demos the scripted expert records in the simulator::

    python benchmarks/bench_paper_configs.py --config configs/qwen3_5-0.8b-clap.yaml

It runs ``fit`` through the project's CLI with the config's model, representation, optimizer, data pipeline
and trainer settings, overriding only what a CPU-sized check needs: the data (two recorded demos), the batch
size, the number of optimizer steps, the precision where the CPU has no bf16 arithmetic, and the callbacks (a
one-episode rollout through ``LiberoRolloutCallback``, short, and no checkpoint file of several GB). The epoch
is ``--steps`` batches long, so at its end Lightning's validation loop runs the module's ``validation_step``
on the held-out demo (teacher-forced loss, generated chunks, vision gap) and then the callback rolls the policy
out in the simulator. Printed: seconds per optimizer step (the first one apart: it includes the allocator's and
the optimizer state's first touch), the validation and the rollout wall time, and the process's peak resident
memory after each phase.
"""

from __future__ import annotations

import json
import re
import resource
import time
from pathlib import Path

import lightning.pytorch as pl

ROOT = Path(__file__).resolve().parents[1]


def bench_paper_configs(
    config: str = "configs/qwen3_5-0.8b-clap.yaml",
    steps: int = 2,
    batch_size: int = 1,
    precision: str | None = None,
    rollout_steps: int = 8,
    demos_root: str = "data/real_size_demos",
    camera_size: int = 128,
    output: str | None = "runs/bench_paper_configs",
) -> dict:
    """Train a paper config's recipe at its real size for ``steps`` optimizer steps, then validate and roll out.

    Args:
        config: a paper config, ``configs/qwen3_5-<size>-<recipe>.yaml``; its backbone's ``size`` is built as a
            random-weight model of the same architecture (``backbones.TinyBackbone``) with the config's dtype,
            attention and gradient-checkpointing settings.
        steps: optimizer steps (one epoch of that many batches).
        batch_size: samples per step (the config's is for a GPU; a CPU step at 16 takes minutes at 0.8B).
        precision: Lightning precision; None takes the config's where this device supports it (bf16 on a CPU
            needs AVX512-BF16 or AMX), else ``32-true``.
        rollout_steps: the callback's one episode, in policy steps (one chunk of 8 is one generated query).
        demos_root: where the two demos (libero_spatial task 0, init states 0 and 1; the second is the
            validation demo) are recorded on first use.
        camera_size: the demos' and the rollout's camera resolution.
        output: folder of the run's logs and ``results.json``; None writes nothing.

    Returns:
        The measurements (also written to ``<output>/results.json``).
    """
    from benchmarks.bench_learning import project_cli

    path = ROOT / config if not Path(config).is_absolute() and not Path(config).is_file() else Path(config)
    if not path.is_file():
        raise FileNotFoundError(f"--config {config!r} does not exist")
    match = re.fullmatch(r"qwen3_5-([0-9.]+b)-.+\.yaml", path.name)
    if match is None:
        raise ValueError(f"--config {config!r} is not a paper config (configs/qwen3_5-<size>-<recipe>.yaml)")
    size = match.group(1).replace("b", "B")
    if steps < 1 or batch_size < 1 or rollout_steps < 1:
        raise ValueError(
            f"--steps {steps}, --batch_size {batch_size}, --rollout_steps {rollout_steps} must be >= 1"
        )
    chosen = precision or _supported_precision(_config_precision(path))
    run = Path(output) if output is not None else Path("runs/bench_paper_configs")
    rollout = {
        "class_path": "callbacks.LiberoRolloutCallback",
        "init_args": {
            "selection": {"suites": ["libero_spatial"], "task_ids": [0], "episodes_per_task": 1},
            "num_workers": 0,
            "protocol": {"camera_size": camera_size, "max_steps": rollout_steps},
        },
    }
    source = {
        "class_path": "clap_lightning.data.SimulatorDemoSource",
        "init_args": {
            "root": demos_root,
            "recording": {"suite": "libero_spatial", "task_ids": [0], "init_states": [0, 1],
                          "camera_size": camera_size},
        },
    }  # fmt: skip
    args = [  # the fit subcommand's options (built with run=False, the CLI has no subcommands)
        f"--config={path}",
        "--model.backbone=backbones.TinyBackbone",
        "--model.backbone.init_args.architecture=qwen3_5",
        f"--model.backbone.init_args.size={size}",
        f"--data.source={json.dumps(source)}",
        "--data.val_source=null",
        "--data.val_episodes=1",
        f"--data.batch_size={batch_size}",
        "--data.num_workers=0",
        f"--data.val_max_samples={batch_size}",
        "--trainer.accelerator=auto",
        "--trainer.devices=1",
        "--trainer.strategy=auto",
        f"--trainer.precision={chosen}",
        f"--trainer.max_steps={steps}",
        "--trainer.max_epochs=1",
        f"--trainer.limit_train_batches={steps}",
        "--trainer.limit_val_batches=1",
        "--trainer.val_check_interval=null",
        "--trainer.check_val_every_n_epoch=1",
        "--trainer.num_sanity_val_steps=0",
        "--trainer.enable_checkpointing=false",
        "--trainer.enable_progress_bar=false",
        f"--trainer.default_root_dir={run}",
        f"--trainer.callbacks=[{json.dumps(rollout)}]",
    ]
    # the backbone's dtype, attention and checkpointing stay the config's (TinyBackbone takes the same keys)
    backbone = _config_backbone(path)
    for key in ("dtype", "gradient_checkpointing"):
        if key in backbone:
            value = backbone[key]
            args.append(
                f"--model.backbone.init_args.{key}={str(value).lower() if isinstance(value, bool) else value}"
            )

    marks: dict[str, float] = {}
    start = time.perf_counter()
    cli = project_cli(args, run=False)
    marks["build_s"] = time.perf_counter() - start
    marks["build_peak_gb"] = _peak_gb()
    timer = _PhaseTimer()
    cli.trainer.callbacks.insert(0, timer)
    cli.trainer.fit(cli.model, cli.datamodule)
    if cli.trainer.global_step != steps:
        raise RuntimeError(f"fit ran {cli.trainer.global_step} optimizer steps, not {steps}")
    rollout_cb = next(c for c in cli.trainer.callbacks if type(c).__name__ == "LiberoRolloutCallback")
    if not rollout_cb.last_results:
        raise RuntimeError("the rollout callback ran no episode")
    params = sum(p.numel() for p in cli.model.parameters())
    metrics = {
        k: float(v) for k, v in cli.trainer.callback_metrics.items() if k.startswith(("val/", "rollout"))
    }
    results = {
        "config": str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path),
        "size": size,
        "parameters": params,
        "device": _device_name(),
        "precision": chosen,
        "batch_size": batch_size,
        "steps": steps,
        **{k: round(v, 2) for k, v in marks.items()},
        **timer.summary(),
        "rollout_episode_steps": rollout_cb.last_results[0].steps,
        "metrics": metrics,
    }
    _print(results)
    if output is not None:
        run.mkdir(parents=True, exist_ok=True)
        (run / "results.json").write_text(json.dumps(results, indent=2))
    return results


class _PhaseTimer(pl.Callback):
    """Seconds of each optimizer step, of the validation loop and of the callbacks after it (the rollout), with
    the peak resident memory after each."""

    def __init__(self) -> None:
        self.step_s: list[float] = []
        self.peak: dict[str, float] = {}
        self._t = 0.0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._t = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.step_s.append(time.perf_counter() - self._t)
        self.peak["train_peak_gb"] = _peak_gb()

    def on_validation_start(self, trainer, pl_module) -> None:
        self._v = time.perf_counter()

    def on_validation_end(self, trainer, pl_module) -> None:
        self.validation_s = time.perf_counter() - self._v
        self.peak["validation_peak_gb"] = _peak_gb()

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        # the first callback: runs before the rollout callback's epoch end; the rollout ends at on_fit_end
        self._r = time.perf_counter()

    def on_fit_end(self, trainer, pl_module) -> None:
        self.rollout_s = time.perf_counter() - self._r
        self.peak["rollout_peak_gb"] = _peak_gb()

    def summary(self) -> dict:
        later = self.step_s[1:]
        return {
            "first_step_s": round(self.step_s[0], 2),
            "s_per_step": round(sum(later) / len(later), 2) if later else None,
            "validation_s": round(getattr(self, "validation_s", float("nan")), 2),
            "rollout_s": round(getattr(self, "rollout_s", float("nan")), 2),
            **{k: round(v, 2) for k, v in self.peak.items()},
        }


def _peak_gb() -> float:
    """The process's peak resident memory so far, GiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _load(path: Path) -> list[dict]:
    """The config's files as ``--config`` applies them: those it builds on (its ``config:``), then itself."""
    import yaml

    from clap_lightning.lightning_cli import config_files

    return [yaml.safe_load(file.read_text()) or {} for file in config_files(path)]


def _config_precision(path: Path) -> str:
    precisions = [str(c["trainer"]["precision"]) for c in _load(path) if "precision" in c.get("trainer", {})]
    return precisions[-1] if precisions else "32-true"


def _config_backbone(path: Path) -> dict:
    """The backbone's ``init_args`` the config's files set, a later file's key over an earlier one's."""
    return {
        k: v
        for c in _load(path)
        for k, v in c.get("model", {}).get("backbone", {}).get("init_args", {}).items()
    }


def _supported_precision(wanted: str) -> str:
    """``wanted`` where this device computes in it; bf16 on a CPU without bf16 arithmetic falls back to 32."""
    import torch

    if "bf16" not in wanted or torch.cuda.is_available():
        return wanted
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
    return wanted if ("avx512_bf16" in flags or "amx_bf16" in flags) else "32-true"


def _device_name() -> str:
    import platform

    import torch

    if torch.cuda.is_available():
        return torch.cuda.get_device_name(0)
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def _print(results: dict) -> None:
    print(
        f"\n{results['config']} at its real size ({results['parameters'] / 1e6:.0f} M parameters, random weights) "
        f"on {results['device']}, {results['precision']}, batch {results['batch_size']}"
    )
    rows = [
        ("build the model", f"{results['build_s']:.1f} s", results["build_peak_gb"]),
        ("first optimizer step", f"{results['first_step_s']:.1f} s", None),
        (f"optimizer steps 2..{results['steps']}",
         "—" if results["s_per_step"] is None else f"{results['s_per_step']:.1f} s/step", results["train_peak_gb"]),
        ("validation (1 batch)", f"{results['validation_s']:.1f} s", results["validation_peak_gb"]),
        (f"rollout (1 episode, {results['rollout_episode_steps']} steps)", f"{results['rollout_s']:.1f} s",
         results["rollout_peak_gb"]),
    ]  # fmt: skip
    print(f"{'phase':40} {'time':>14} {'peak RSS GiB':>13}")
    for name, took, peak in rows:
        print(f"{name:40} {took:>14} {'' if peak is None else f'{peak:.1f}':>13}")
    for key, value in sorted(results["metrics"].items()):
        print(f"  {key} = {value:.4f}")
    print(flush=True)


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_paper_configs, as_positional=False)
