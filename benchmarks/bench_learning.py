"""Learning benchmark: does a policy trained here generalise? Success on init states it never saw, against the
number of demonstrations and of training steps.

For each N the scripted expert records N demos of one libero_spatial task from init states ``held_out`` ..
``held_out + N - 1``; the small tiny Qwen3.5 is trained from scratch with CLAP
(``configs/quickstart.yaml`` + ``configs/examples/learning_benchmark.yaml``) and each saved checkpoint is
evaluated closed-loop through ``evaluate`` on the held-out init states ``0 .. held_out - 1`` (with VLA-0's
temporal ensembling unless ``--ensemble null``), and open-loop on its own training demos (``chunk_error``: ≈ 0
when it memorised them, as large as on unseen demos when it underfits) and on ``unseen`` expert demos recorded
from the first held-out init states, against the training demos' time-indexed mean on the same demos
(``mean_chunk_error``: a model that writes unseen chunks worse than that mean learned less than the mean holds).
Beside it, the blind baseline: the training demos' mean action sequence replayed open-loop from the same
held-out init states (``evaluate --policy replay``): how much success the task's init-state variation leaves
to a policy that sees nothing::

    python benchmarks/bench_learning.py --demos '[20]' --steps '[6000]' --held_out 10 --ensemble 0.5

prints one table (success with its 95 % Wilson interval, the chunk errors on the training and the unseen demos
with the mean's, training minutes, the blind replay's successes) and writes it as JSON.
"""

from __future__ import annotations

import json
import sys
import time
from math import gcd
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = [ROOT / "configs" / "quickstart.yaml", ROOT / "configs" / "examples" / "learning_benchmark.yaml"]


def bench_learning(
    demos: list[int] = [10, 20],  # noqa: B006 - shown by --help; never mutated
    steps: list[int] = [6000],  # noqa: B006
    held_out: int = 10,
    task_id: int = 0,
    output: str = "runs/bench_learning",
    camera_size: int = 128,
    replay_bins: int = 1000,
    action_noise: float = 0.0,
    num_workers: int = 2,
    unseen: int = 3,
    ensemble: float | None = 0.5,
) -> list[dict]:
    """Train on N demos for each N, evaluate every ``steps`` checkpoint on held-out init states.

    Args:
        demos: numbers of training demos (init states ``held_out`` .. ``held_out + N - 1``).
        steps: training steps at which the model is evaluated (the run trains to the largest).
        held_out: evaluation episodes: init states ``0 .. held_out - 1``, never trained on.
        task_id: libero_spatial task.
        output: folder of demos, runs and the results JSON.
        camera_size: camera resolution of the recordings and the rollouts.
        replay_bins: ``record``'s option: the demos are re-recorded executing their 1000-bin chunks (the
            observations a policy writing them meets); their rendering then runs in ``num_workers`` processes.
            0 stores the expert's own actions.
        action_noise: ``record``'s DART noise (std in action units on the executed translation; the stored
            actions are the expert's corrections); needs ``replay_bins`` 0 (a blind replay drops the noise).
        num_workers: simulator processes of the recording and of the evaluation.
        unseen: expert demos recorded from the held-out init states ``0 .. unseen - 1`` (binned replays as
            ``replay_bins`` says, no action noise) for the open-loop error off the training demos, at every 8th
            step (0: none).
        ensemble: the held-out rollouts' temporal ensembling (``RolloutProtocol.ensemble``, VLA-0: 0.5): the
            policy is queried at every step and acts on the weighted mean of the chunks covering it; None executes
            whole chunks. The blind replay always executes its actions as they are.

    Returns:
        One row per (demos, steps).
    """
    from clap_lightning.commands.evaluate import evaluate
    from clap_lightning.data import LiberoHdf5Source
    from clap_lightning.inference.open_loop import chunk_error, mean_chunk_error
    from clap_lightning.lightning_cli import build_cli
    from clap_lightning.policy import Policy
    from clap_lightning.sim.protocol import RolloutProtocol
    from clap_lightning.sim.record import record_demos
    from clap_lightning.sim.recording import DemoRecording
    from clap_lightning.sim.summary import wilson_interval

    if not demos or not steps or held_out < 1:
        raise ValueError("demos and steps need at least one entry each and held_out must be >= 1")
    if not 0 <= unseen <= held_out:
        raise ValueError(
            f"unseen={unseen} must lie in 0 .. held_out ({held_out}): its demos are held-out ones"
        )
    if action_noise > 0 and replay_bins > 0:
        raise ValueError(
            f"action_noise {action_noise} needs replay_bins 0 (got {replay_bins}): a binned replay re-records "
            "each demo without its noise"
        )
    out = Path(output)
    every = 0
    for s in steps:
        every = gcd(every, s)
    held_out_episodes = {
        "suites": ["libero_spatial"],
        "task_ids": [task_id],
        "episodes_per_task": held_out,
        "num_workers": num_workers,
        "protocol": RolloutProtocol(camera_size=camera_size),
        "progress": False,
    }
    # the checkpoints' rollouts; built before anything is recorded, so a bad ensemble weight fails at once
    policy_episodes = {
        **held_out_episodes,
        "protocol": RolloutProtocol(camera_size=camera_size, ensemble=ensemble),
    }
    unseen_source = None
    if unseen:
        unseen_root = out / f"unseen_{unseen}"
        record_demos(str(unseen_root), DemoRecording(
            "libero_spatial", [task_id], list(range(unseen)), camera_size=camera_size,
            replay_bins=replay_bins, num_workers=num_workers,
        ))  # fmt: skip
        unseen_source = LiberoHdf5Source([str(unseen_root)])
    unseen_episodes = list(range(unseen))
    rows = []
    for n in demos:
        init_states = list(range(held_out, held_out + n))
        root = out / f"demos_{n}"
        start = time.perf_counter()
        record_demos(str(root), DemoRecording(
            "libero_spatial", [task_id], init_states, camera_size=camera_size,
            replay_bins=replay_bins, action_noise=action_noise, num_workers=num_workers,
        ))  # fmt: skip
        record_s = time.perf_counter() - start
        blind = evaluate(
            policy="replay", demos=[str(root)], output=str(out / f"replay_{n}.json"), **held_out_episodes
        )
        blind_successes = sum(e["success"] for e in blind["episodes"])
        train_source = LiberoHdf5Source([str(root)])
        mean_unseen = (
            mean_chunk_error(train_source, unseen_source, unseen_episodes, stride=8)["mean"]
            if unseen_source is not None
            else None
        )
        run = out / f"run_{n}"
        args = ["fit", *(a for c in CONFIGS for a in ("--config", str(c)))]
        args += [
            f"--data.source.init_args.root={root}",
            f"--data.source.init_args.recording.task_ids=[{task_id}]",
            f"--data.source.init_args.recording.init_states={json.dumps(init_states)}",
            f"--data.source.init_args.recording.camera_size={camera_size}",
            f"--data.source.init_args.recording.replay_bins={replay_bins}",
            f"--data.source.init_args.recording.action_noise={action_noise}",
            f"--trainer.max_steps={max(steps)}",
            f"--model.lr_scheduler.init_args.total_steps={max(steps)}",
            f"--trainer.default_root_dir={run}",
            "--trainer.enable_progress_bar=false",
            f"--trainer.callbacks.dirpath={run / 'checkpoints'}",
            f"--trainer.callbacks.every_n_train_steps={every}",
        ]
        start = time.perf_counter()
        sys.argv = sys.argv[:1]  # this script's own options are parsed: LightningCLI gets `args` only
        cli = build_cli(args)
        train_s = time.perf_counter() - start
        gap = cli.trainer.callback_metrics.get("val/vision_gap")
        for s in sorted(steps):
            checkpoint = run / "checkpoints" / f"step={s}.ckpt"
            results = evaluate(
                checkpoint=str(checkpoint), output=str(run / f"eval_step{s}.json"), **policy_episodes
            )
            successes = sum(e["success"] for e in results["episodes"])
            policy = Policy.from_checkpoint(str(checkpoint))
            fit = chunk_error(policy, train_source, list(range(min(n, 5))))
            off = chunk_error(policy, unseen_source, unseen_episodes, stride=8) if unseen_source else None
            low, high = wilson_interval(successes, held_out)
            rows.append(
                {
                    "demos": n,
                    "steps": s,
                    "success": successes / held_out,
                    "successes": successes,
                    "episodes": held_out,
                    "ci95": [round(low, 3), round(high, 3)],
                    "train_minutes_total": round(train_s / 60, 1),
                    "record_minutes": round(record_s / 60, 1),
                    "val_vision_gap": None if gap is None else round(float(gap), 4),
                    "train_chunk_l1": round(fit["mean"], 4),
                    "unseen_chunk_l1": None if off is None else round(off["mean"], 4),
                    "mean_unseen_chunk_l1": None if mean_unseen is None else round(mean_unseen, 4),
                    "blind_replay_successes": blind_successes,
                }
            )
            _print(rows)
    (out / "results.json").write_text(json.dumps(rows, indent=2))
    return rows


def _print(rows: list[dict]) -> None:
    print(
        f"{'demos':>5} {'steps':>6} {'success':>8} {'95% CI':>14} {'train chunk L1':>15} "
        f"{'unseen L1 (mean)':>17} {'train min (run)':>16} {'blind replay':>13}"
    )
    for r in rows:
        ci = f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]"
        off = (
            "—"
            if r["unseen_chunk_l1"] is None
            else f"{r['unseen_chunk_l1']:.3f} ({r['mean_unseen_chunk_l1']:.3f})"
        )
        print(
            f"{r['demos']:>5} {r['steps']:>6} {r['successes']:>3}/{r['episodes']:<4} {ci:>14} "
            f"{r['train_chunk_l1']:>15.3f} {off:>17} {r['train_minutes_total']:>16} "
            f"{r['blind_replay_successes']:>6}/{r['episodes']:<6}",
            flush=True,
        )


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_learning, as_positional=False)
