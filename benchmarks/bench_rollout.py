"""Rollout throughput in the real simulator: 1 vs 2 workers, start included and excluded.

``python benchmarks/bench_rollout.py`` prints one table: 8 episodes of a never-moving policy on libero_spatial
task 0 (every episode runs the full ``max_steps + 10`` steps, 230 by default) per worker count, run twice on one
kept `WorkerPool`: cold (the processes' start and env builds timed) and warm (start excluded), and whether two
workers reach the 1.6× wall target with the start included. ``--renders '["at query", "every step"]'`` adds the
video case.

``--checkpoint <ckpt> --workers '[1, 2, 4, 8]'`` times a trained model instead (its queries from all workers
answered as one batch by this process, with ``--ensemble`` at every step): how many simulator processes an
evaluation of that policy should run on this machine. Its episodes end at a success, so compare the in-episode
steps/s and the wall time per executed step, not the wall time::

    python benchmarks/bench_rollout.py --checkpoint runs/quickstart/checkpoints/last.ckpt --workers '[1, 2, 4, 8]' \
      --episodes 8 --max_steps 40 --ensemble 0.5 --warm false
"""

from __future__ import annotations

import os
import time

import numpy as np

from clap_lightning.policy.interface import ChunkPolicy


class _StillPolicy(ChunkPolicy):
    horizon = 8

    def act(self, observations):
        return np.tile(np.array([0, 0, 0, 0, 0, 0, -1.0]), (len(observations), self.horizon, 1))


def bench_rollout(
    episodes: int = 8,
    max_steps: int = 220,
    camera_size: int = 256,
    workers: list[int] = [1, 2],  # noqa: B006
    renders: list[str] = ["at query"],  # noqa: B006
    suite: str = "libero_spatial",
    task_id: int = 0,
    target: float = 1.6,
    repeats: int = 1,
    checkpoint: str | None = None,
    ensemble: float | None = None,
    warm: bool = True,
) -> list[dict]:
    """Measure each worker count's wall time twice on one kept pool: cold (processes started and envs built
    inside the timing) and warm (the same episodes again on the live workers: start excluded).

    Args:
        episodes: episodes per configuration (init states 0..episodes-1).
        max_steps: policy step limit (10 wait steps are added); 220 is libero_spatial's published limit, what
            a still policy runs in every evaluation episode.
        camera_size: camera resolution.
        workers: worker counts to compare (the first is the baseline of the speed-ups).
        renders: ``"at query"`` (only the frames the policy reads) and / or ``"every step"`` (video).
        suite: LIBERO suite.
        task_id: task index.
        target: the wall speed-up, start included, the second worker count should reach.
        repeats: rounds over all worker counts, in turn (the first process of a run also pays cold file
            caches); each time is the fastest of its rounds.
        checkpoint: a trained checkpoint to run instead of the still policy (loaded once, on this process's
            device; it renders at the camera size of its demos and executes its whole chunk unless ensembled).
        ensemble: the model's temporal ensembling (``RolloutProtocol.ensemble``): queried at every step.
        warm: also time the same episodes again on the kept workers (start excluded); false times the cold run
            only (a model policy's episodes cost minutes).

    Returns:
        One row per configuration: cold and warm wall seconds, in-episode steps/s and speed-ups.
    """
    import torch

    from clap_lightning.sim.env import select_renderer
    from clap_lightning.sim.protocol import RolloutProtocol, episode_keys, settle_protocol
    from clap_lightning.sim.workers import THREAD_VARIABLES, WorkerPool, available_cores

    unknown = set(renders) - {"at query", "every step"}
    if unknown:
        raise ValueError(f"renders: unknown {sorted(unknown)}; use 'at query' and / or 'every step'")
    if checkpoint is None:
        torch.set_num_threads(1)  # the still policy computes nothing; a model's decoding keeps every core
    renderer = select_renderer()
    if checkpoint is None:
        # the still policy declares no instruction convention: the base suites' standard one
        protocol = RolloutProtocol(max_steps=max_steps, camera_size=camera_size, instruction="task_language")
        policy = _StillPolicy()
    else:
        from clap_lightning.policy import Policy

        policy = Policy.from_checkpoint(checkpoint)
        protocol = settle_protocol(RolloutProtocol(max_steps=max_steps, ensemble=ensemble), policy)
        camera_size = protocol.camera_size
    keys = episode_keys([suite], [task_id], list(range(episodes)))
    rows = []
    for render in renders:
        timed = {n: {"cold_s": [], "warm_s": [], "episode_s": [], "started": 0} for n in workers}
        for _ in range(repeats):
            for num_workers in workers:
                entry = timed[num_workers]
                pool = WorkerPool(
                    num_workers, protocol, record_video=render == "every step", keep_workers=True
                )
                with pool:
                    for phase in ("cold", "warm") if warm else ("cold",):
                        start = time.perf_counter()
                        results = pool.run(keys, policy)
                        entry[f"{phase}_s"].append(time.perf_counter() - start)
                        errors = [r.error for r in results if r.error]
                        if errors:
                            raise RuntimeError(f"benchmark episodes failed: {errors}")
                entry["started"] = pool.started
                entry["steps"] = sum(r.steps for r in results)
                entry["successes"] = sum(bool(r.success) for r in results)
                entry["episode_s"].append(sum(r.seconds for r in results) / min(num_workers, len(results)))
        for num_workers in workers:
            entry = timed[num_workers]
            row = {"workers": num_workers, "render": render, "episodes": len(keys), "steps": entry["steps"]}
            row |= {
                "cold_s": min(entry["cold_s"]),
                "warm_s": min(entry["warm_s"]) if warm else float("nan"),
                "started": entry["started"],
                "successes": entry["successes"],
                "wall_s_per_step": min(entry["cold_s"]) / entry["steps"],
            }
            row["episode_steps_per_s"] = entry["steps"] / min(entry["episode_s"])
            base = next(r for r in rows if r["render"] == render) if num_workers != workers[0] else row
            row["cold_speedup"] = base["cold_s"] / row["cold_s"]
            row["step_speedup"] = base["wall_s_per_step"] / row["wall_s_per_step"]
            row["warm_speedup"] = base["warm_s"] / row["warm_s"]
            row["episode_speedup"] = row["episode_steps_per_s"] / base["episode_steps_per_s"]
            rows.append(row)
    threads = ", ".join(f"{n}={os.environ[n]}" for n in THREAD_VARIABLES if n in os.environ)
    print(
        f"\npolicy={checkpoint or 'still'} ensemble={protocol.ensemble} renderer={renderer} camera={camera_size}px "
        f"suite={suite} task={task_id} episodes={len(keys)} "
        f"steps/episode={max_steps + 10} cores={available_cores()} native threads per worker: "
        f"{threads or 'cores / workers (Mesa: its default when rendering every step)'}"
    )
    print(
        f"{'workers':>7} {'render':>10} {'cold s':>7} {'warm s':>7} {'started':>7} {'cold ×':>7} {'warm ×':>7} "
        f"{'in-episode steps/s':>18} {'×':>5} {'steps':>6} {'succ.':>5} {'wall s/step':>11} {'×':>5}"
    )
    for r in rows:
        print(
            f"{r['workers']:>7} {r['render']:>10} {r['cold_s']:>7.1f} {r['warm_s']:>7.1f} {r['started']:>7} "
            f"{r['cold_speedup']:>7.2f} {r['warm_speedup']:>7.2f} {r['episode_steps_per_s']:>18.2f} "
            f"{r['episode_speedup']:>5.2f} {r['steps']:>6} {r['successes']:>5} {r['wall_s_per_step']:>11.3f} "
            f"{r['step_speedup']:>5.2f}"
        )
    print(
        f"cold: processes started and envs built inside the timing; warm: the same {len(keys)} episodes again on "
        f"the kept workers (start excluded); the fastest of {repeats} rounds; × against {workers[0]} worker(s); "
        f"wall s/step: the cold wall time over the episodes' executed steps (a model's episodes end at a success)"
    )
    if len(workers) > 1 and checkpoint is None:  # the still policy's target
        for render in renders:
            second = next(r for r in rows if r["render"] == render and r["workers"] == workers[1])
            verdict = "met" if second["cold_speedup"] >= target else "not met"
            print(
                f"target: {workers[1]} workers ≥ {target}× wall, start included ({render}): "
                f"{second['cold_speedup']:.2f}× — {verdict}"
            )
    return rows


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_rollout, as_positional=False)
