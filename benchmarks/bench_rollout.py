"""Rollout throughput in the real simulator: 1 vs 2 workers × render-at-query vs render-every-step.

``python benchmarks/bench_rollout.py --episodes 2 --max_steps 16`` prints one table (short episodes of a
never-moving policy on libero_spatial task 0, so every episode runs the full ``max_steps + 10`` steps).
"""

from __future__ import annotations

import os
import time

import numpy as np


class _StillPolicy:
    horizon = 8

    def act(self, observations):
        return np.tile(np.array([0, 0, 0, 0, 0, 0, -1.0]), (len(observations), self.horizon, 1))


def bench_rollout(
    episodes: int = 2,
    max_steps: int = 16,
    camera_size: int = 256,
    workers: list[int] = [1, 2],  # noqa: B006
    suite: str = "libero_spatial",
    task_id: int = 0,
) -> list[dict]:
    """Measure env steps per second for each worker count with rendering at queries only and every step.

    Args:
        episodes: episodes per configuration (init states 0..episodes-1).
        max_steps: policy step limit (10 wait steps are added).
        camera_size: camera resolution.
        workers: worker counts to compare.
        suite: LIBERO suite.
        task_id: task index.

    Returns:
        One row per configuration: wall-clock and in-episode steps/s.
    """
    import torch

    from clap_lightning.sim.env import select_renderer
    from clap_lightning.sim.protocol import RolloutProtocol, episode_keys
    from clap_lightning.sim.workers import run_episodes

    torch.set_num_threads(1)
    renderer = select_renderer()
    # the still policy declares no instruction convention: the base suites' standard one
    protocol = RolloutProtocol(max_steps=max_steps, camera_size=camera_size, instruction="task_language")
    keys = episode_keys([suite], [task_id], list(range(episodes)))
    rows = []
    for render_every_step in (False, True):
        for num_workers in workers:
            start = time.perf_counter()
            results = run_episodes(
                keys, protocol, policy=_StillPolicy(), num_workers=num_workers, record_video=render_every_step
            )
            wall = time.perf_counter() - start
            errors = [r.error for r in results if r.error]
            if errors:
                raise RuntimeError(f"benchmark episodes failed: {errors}")
            steps = sum(r.steps for r in results)
            episode_time = sum(r.seconds for r in results) / min(num_workers, len(results))
            rows.append(
                {
                    "workers": num_workers,
                    "render": "every step" if render_every_step else "at query",
                    "episodes": len(results),
                    "steps": steps,
                    "wall_s": wall,
                    "wall_steps_per_s": steps / wall,
                    "episode_steps_per_s": steps / episode_time,
                }
            )
    threads = os.environ.get("LP_NUM_THREADS", "unset (one per core)")
    print(
        f"\nrenderer={renderer} camera={camera_size}px suite={suite} task={task_id} steps/episode={max_steps + 10} "
        f"LP_NUM_THREADS={threads}"
    )
    print(
        f"{'workers':>7} {'render':>11} {'episodes':>8} {'steps':>6} {'wall s':>7} {'steps/s wall':>12} {'steps/s in-episode':>18}"
    )
    for r in rows:
        print(
            f"{r['workers']:>7} {r['render']:>11} {r['episodes']:>8} {r['steps']:>6} {r['wall_s']:>7.1f} "
            f"{r['wall_steps_per_s']:>12.2f} {r['episode_steps_per_s']:>18.2f}"
        )
    print(
        "wall includes worker start and env construction; in-episode = steps / (episode seconds per worker)"
    )
    return rows


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_rollout, as_positional=False)
