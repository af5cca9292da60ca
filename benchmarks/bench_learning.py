"""Learning benchmark: does a policy trained here generalise? Success on init states it never saw, against the
number of demonstrations and of training steps, on three disjoint init-state ranges.

For each N the scripted expert records N demos of one libero_spatial task from the first N init states of the
``--train`` range; the small tiny Qwen3.5 is trained from scratch with CLAP (``configs/quickstart.yaml`` +
``configs/examples/learning_benchmark.yaml``) into a fresh run folder, and each saved checkpoint (``--steps``) is
evaluated closed-loop through ``evaluate`` on the ``--validation`` init states (with VLA-0's temporal ensembling
unless ``--ensemble null``). The checkpoint with the best validation success is then evaluated once on the
``--test`` init states, which no choice ever saw. Open-loop, each checkpoint writes chunks of its own training
demos (``chunk_error``: ≈ 0 when it memorised them) and of ``--unseen`` expert demos recorded from the first
validation init states, beside the training demos' time-indexed mean on the same demos (``mean_chunk_error``).
Beside the test success, the blind baseline on the same test init states: the training demos' mean action
sequence replayed open-loop (``evaluate --policy replay``), how much success the task's init-state variation
leaves to a policy that sees nothing::

    python benchmarks/bench_learning.py --demos '[20]' --steps '[3000, 6000]' \
      --train 10:30 --validation 0:10 --test 30:50 --ensemble 0.5

prints one table per N (validation success of every checkpoint with its 95 % Wilson interval and chunk errors,
the chosen checkpoint's test success, the blind replay's on the test range) and writes them as JSON.
``benchmarks/bench_layouts.py`` reuses its pieces.
"""

from __future__ import annotations

import json
import sys
import time
from itertools import combinations
from math import gcd
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = [ROOT / "configs" / "quickstart.yaml", ROOT / "configs" / "examples" / "learning_benchmark.yaml"]
SUITE = "libero_spatial"


def bench_learning(
    demos: list[int] = [10, 20],  # noqa: B006 - shown by --help; never mutated
    steps: list[int] = [6000],  # noqa: B006
    train: list[int] | str = "10:30",
    validation: list[int] | str = "0:10",
    test: list[int] | str = "30:50",
    task_id: int = 0,
    output: str = "runs/bench_learning",
    camera_size: int = 128,
    replay_bins: int = 1000,
    action_noise: float = 0.0,
    num_workers: int = 2,
    unseen: int = 3,
    ensemble: float | None = 0.5,
    max_steps: int | None = None,
) -> list[dict]:
    """Train on N demos for each N, choose a checkpoint on the validation range, report it on the test range.

    Args:
        demos: numbers of training demos (the first N init states of ``train``).
        steps: training steps at which a checkpoint is saved and validated (the run trains to the largest).
        train: the training init states, a range ``start:stop`` or a list.
        validation: the init states that choose the checkpoint (and give the ``unseen`` demos).
        test: the init states the chosen checkpoint and the blind replay are reported on, once.
        task_id: libero_spatial task.
        output: folder of demos, runs (a fresh one per configuration and call) and ``results.json``.
        camera_size: camera resolution of the recordings and the rollouts.
        replay_bins: ``record``'s option: the demos are re-recorded executing their 1000-bin chunks (the
            observations a policy writing them meets); their rendering then runs in ``num_workers`` processes.
            0 stores the expert's own actions.
        action_noise: ``record``'s DART noise (std in action units on the executed translation; the stored
            actions are the expert's corrections); needs ``replay_bins`` 0 (a blind replay drops the noise).
        num_workers: simulator processes of the recording and of the evaluation.
        unseen: expert demos recorded from the first ``unseen`` validation init states for the open-loop error
            off the training demos, at every 8th step (0: none).
        ensemble: the rollouts' temporal ensembling (``RolloutProtocol.ensemble``, VLA-0: 0.5): the policy is
            queried at every step and acts on the weighted mean of the chunks covering it; None executes whole
            chunks. The blind replay always executes its actions as they are.
        max_steps: the rollouts' step limit (None: the suite's, 220); a smaller one only for a quick check.

    Returns:
        One entry per N: its checkpoints' validation rows, the chosen one's test result and the blind replay's.
    """
    from clap_lightning.commands.evaluate import evaluate
    from clap_lightning.data import LiberoHdf5Source
    from clap_lightning.policy import Policy
    from clap_lightning.recording.config import DemoRecording
    from clap_lightning.recording.record import record_demos
    from clap_lightning.sim.protocol import EpisodeSelection, RolloutProtocol
    from clap_lightning.tools.open_loop import chunk_error, mean_chunk_error

    split = splits({"train": train, "validation": validation, "test": test}, [SUITE], task_id)
    if not demos or not steps or min(demos) < 1 or max(demos) > len(split["train"]):
        raise ValueError(
            f"--demos {demos} must be 1 .. {len(split['train'])} (the --train range {train!r}) and --steps non-empty"
        )
    if not 0 <= unseen <= len(split["validation"]):
        raise ValueError(
            f"--unseen {unseen} must lie in 0 .. {len(split['validation'])} (the --validation range)"
        )
    if action_noise > 0 and replay_bins > 0:
        raise ValueError(
            f"action_noise {action_noise} needs replay_bins 0 (got {replay_bins}): a binned replay re-records "
            "each demo without its noise"
        )
    out = Path(output)
    # built before anything is recorded, so a bad ensemble weight or step limit fails at once
    policy_protocol = RolloutProtocol(camera_size=camera_size, ensemble=ensemble, max_steps=max_steps)
    blind_protocol = RolloutProtocol(camera_size=camera_size, max_steps=max_steps)

    def episodes(init_states: list[int], protocol: RolloutProtocol) -> dict:
        return {
            "selection": EpisodeSelection([SUITE], [task_id], init_states=init_states),
            "num_workers": num_workers,
            "protocol": protocol,
            "progress": False,
        }

    unseen_source, unseen_states = None, split["validation"][:unseen]
    if unseen:
        unseen_root = out / "unseen"
        record_demos(str(unseen_root), DemoRecording(
            SUITE, [task_id], unseen_states, camera_size=camera_size, replay_bins=replay_bins,
            num_workers=num_workers,
        ))  # fmt: skip
        unseen_source = LiberoHdf5Source([str(unseen_root)])
    unseen_episodes = list(range(len(unseen_states)))
    configurations = []
    for n in demos:
        init_states = split["train"][:n]
        root = out / f"demos_{n}"
        start = time.perf_counter()
        record_demos(str(root), DemoRecording(
            SUITE, [task_id], init_states, camera_size=camera_size, replay_bins=replay_bins,
            action_noise=action_noise, num_workers=num_workers,
        ))  # fmt: skip
        record_s = time.perf_counter() - start
        run = fresh_folder(out, f"run_{n}")
        blind = evaluate(
            policy="replay", demos=[str(root)], output=str(run / "replay_test.json"),
            **episodes(split["test"], blind_protocol),
        )  # fmt: skip
        train_source = LiberoHdf5Source([str(root)])
        mean_unseen = (
            mean_chunk_error(train_source, unseen_source, unseen_episodes, stride=8)["mean"]
            if unseen_source is not None
            else None
        )
        data_args = [
            f"--data.source.init_args.root={root}",
            f"--data.source.init_args.recording.task_ids=[{task_id}]",
            f"--data.source.init_args.recording.init_states={json.dumps(init_states)}",
            f"--data.source.init_args.recording.camera_size={camera_size}",
            f"--data.source.init_args.recording.replay_bins={replay_bins}",
            f"--data.source.init_args.recording.action_noise={action_noise}",
        ]
        train_s, gap = fit(run, steps, data_args)
        rows = []
        for s in sorted(steps):
            checkpoint = run / "checkpoints" / f"step={s}.ckpt"
            results = evaluate(
                checkpoint=str(checkpoint), output=str(run / f"validation_step{s}.json"),
                **episodes(split["validation"], policy_protocol),
            )  # fmt: skip
            policy = Policy.from_checkpoint(str(checkpoint))
            fitted = chunk_error(policy, train_source, list(range(min(n, 5))))
            off = chunk_error(policy, unseen_source, unseen_episodes, stride=8) if unseen_source else None
            rows.append(
                {
                    "steps": s,
                    "checkpoint": str(checkpoint),
                    "validation": rate(results),
                    "train_chunk_l1": round(fitted["mean"], 4),
                    "unseen_chunk_l1": None if off is None else round(off["mean"], 4),
                }
            )
        chosen = choose(rows)
        tested = evaluate(
            checkpoint=chosen["checkpoint"], output=str(run / "test.json"),
            **episodes(split["test"], policy_protocol),
        )  # fmt: skip
        configurations.append(
            {
                "demos": n,
                "train_init_states": init_states,
                "validation_init_states": split["validation"],
                "test_init_states": split["test"],
                "run": str(run),
                "checkpoints": rows,
                "chosen_steps": chosen["steps"],
                "test": rate(tested),
                "blind_replay_test": rate(blind),
                "mean_unseen_chunk_l1": None if mean_unseen is None else round(mean_unseen, 4),
                "val_vision_gap": None if gap is None else round(gap, 4),
                "train_minutes": round(train_s / 60, 1),
                "record_minutes": round(record_s / 60, 1),
                "ensemble": ensemble,
                "max_steps": max_steps,
            }
        )
        _print(configurations[-1])
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(configurations, indent=2))
    return configurations


def splits(ranges: dict[str, str | list[int]], suites: list[str], task_id: int) -> dict[str, list[int]]:
    """The named init-state ranges (``"10:30"`` or lists), each within every suite's init states, pairwise
    disjoint: a test range that shares an init state with training or with the choice would not be a test."""
    from clap_lightning.sim.protocol import select_init_states, validate_selection

    chosen = {}
    for name, spec in ranges.items():
        try:
            chosen[name] = select_init_states(spec)
            validate_selection(suites, [task_id], chosen[name])
        except ValueError as error:
            raise ValueError(f"--{name} {spec!r}: {error}") from None
    for (a, first), (b, second) in combinations(chosen.items(), 2):
        shared = sorted(set(first) & set(second))
        if shared:
            raise ValueError(f"--{a} and --{b} share init states {shared}; the ranges must be disjoint")
    return chosen


def fresh_folder(parent: Path, name: str) -> Path:
    """A new folder ``<parent>/<name>-<date>-<time>`` for one training run: a run never writes into an earlier
    one's, where Lightning would save ``step=N-v1.ckpt`` beside the old ``step=N.ckpt`` (and the old one would
    be evaluated), and an earlier run's results are never resumed."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for suffix in ("", *(f"-{i}" for i in range(1, 100))):
        folder = parent / f"{name}-{stamp}{suffix}"
        try:
            folder.mkdir(parents=True)
            return folder
        except FileExistsError:
            continue
    raise FileExistsError(f"no fresh run folder {name}-{stamp}-* under {parent}")


def fit(
    run: Path, steps: list[int], data_args: list[str], extra_args: list[str] = (), last_every: int = 500
) -> tuple[float, float | None]:
    """Train the benchmark's recipe (``CONFIGS``, with ``data_args`` and ``extra_args``) into ``run`` for
    ``max(steps)`` steps, saving ``checkpoints/step=<s>.ckpt`` at every ``s`` of ``steps``; returns the seconds
    and ``val/vision_gap``.

    The last logged metrics (the train loss and action-token accuracy at the end) go to ``fit_metrics.json``.
    ``checkpoints/last.ckpt`` is written every ``last_every`` steps, and an interrupted run's is resumed
    (weights, optimizer, schedule and data order): a call cut off after hours loses at most those steps."""
    every = 0
    for s in steps:
        every = gcd(every, s)
    args = ["fit", *(a for c in CONFIGS for a in ("--config", str(c)))]
    args += data_args
    args += [
        f"--trainer.max_steps={max(steps)}",
        f"--model.lr_scheduler.init_args.total_steps={max(steps)}",
        f"--trainer.default_root_dir={run}",
        "--trainer.enable_progress_bar=false",
        f"--trainer.callbacks.dirpath={run / 'checkpoints'}",
        f"--trainer.callbacks.every_n_train_steps={every}",
        # the step files above; last.ckpt (what a resumed call starts from) by a second callback, more often
        "--trainer.callbacks.save_last=false",
        "--trainer.callbacks+=lightning.pytorch.callbacks.ModelCheckpoint",
        f"--trainer.callbacks.dirpath={run / 'checkpoints'}",
        "--trainer.callbacks.save_top_k=0",
        "--trainer.callbacks.save_last=true",
        f"--trainer.callbacks.every_n_train_steps={min(last_every, every)}",
        *extra_args,
    ]
    last = run / "checkpoints" / "last.ckpt"
    if last.is_file():
        print(f"[bench] resuming the interrupted training from {last}", flush=True)
        args.append(f"--ckpt_path={last}")
    start = time.perf_counter()
    cli = project_cli(args)
    missing = [s for s in steps if not (run / "checkpoints" / f"step={s}.ckpt").is_file()]
    if missing:
        raise RuntimeError(f"training in {run} saved no checkpoint at steps {missing}")
    seconds = time.perf_counter() - start
    # the last logged metrics (train loss and action-token accuracy at the run's end): how well it fitted
    metrics = {k: round(float(v), 4) for k, v in cli.trainer.callback_metrics.items() if v.numel() == 1}
    (run / "fit_metrics.json").write_text(json.dumps({"global_step": cli.trainer.global_step, **metrics}))
    gap = metrics.get("val/vision_gap")
    return seconds, gap


def project_cli(args: list[str], run: bool = True):
    """The project's LightningCLI on ``args`` alone, called from a benchmark script: the script's own command line
    (already parsed) is hidden from it while it parses."""
    from clap_lightning.lightning_cli import build_cli

    argv, sys.argv = sys.argv, sys.argv[:1]
    try:
        return build_cli(args, run=run)
    finally:
        sys.argv = argv


def rate(results: dict, suite: str | None = None) -> dict:
    """Successes, episodes and the 95 % Wilson interval of an ``evaluate`` results file (one suite, or all)."""
    row = results["suites"][suite] if suite is not None else results["overall"]
    return {"successes": row["successes"], "episodes": row["episodes"], "ci95": row["ci95"]}


def choose(rows: list[dict]) -> dict:
    """The checkpoint with the most validation successes; ties go to the lower open-loop error on the unseen
    (validation) demos, then to the later checkpoint. Nothing of the test range enters the choice."""

    def key(row: dict) -> tuple:
        unseen = row.get("unseen_chunk_l1")
        return (row["validation"]["successes"], -unseen if unseen is not None else 0.0, row["steps"])

    return max(rows, key=key)


def fraction(entry: dict) -> str:
    """``6/10 [0.31, 0.83]``: successes of episodes and the 95 % Wilson interval."""
    low, high = entry["ci95"]
    return f"{entry['successes']}/{entry['episodes']} [{low:.2f}, {high:.2f}]"


def _print(configuration: dict) -> None:
    mean = configuration["mean_unseen_chunk_l1"]
    print(
        f"\n{configuration['demos']} demos (train init states {_span(configuration['train_init_states'])}), "
        f"validation {_span(configuration['validation_init_states'])}, test "
        f"{_span(configuration['test_init_states'])}; {configuration['train_minutes']} min of training"
    )
    print(f"{'steps':>6} {'validation (95% CI)':>22} {'train chunk L1':>15} {'unseen L1 (mean)':>17}")
    for row in configuration["checkpoints"]:
        off = "—" if row["unseen_chunk_l1"] is None else f"{row['unseen_chunk_l1']:.3f} ({mean:.3f})"
        mark = "  <- chosen" if row["steps"] == configuration["chosen_steps"] else ""
        print(
            f"{row['steps']:>6} {fraction(row['validation']):>22} {row['train_chunk_l1']:>15.3f} {off:>17}{mark}"
        )
    print(f"test, step {configuration['chosen_steps']}: {fraction(configuration['test'])}")
    print(
        f"test, blind replay of the demos' mean: {fraction(configuration['blind_replay_test'])}", flush=True
    )


def _span(states: list[int]) -> str:
    contiguous = states == list(range(states[0], states[0] + len(states)))
    return f"{states[0]}–{states[-1]}" if contiguous and len(states) > 1 else str(states)


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_learning, as_positional=False)
