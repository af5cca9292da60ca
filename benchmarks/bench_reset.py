"""What a LIBERO env build and each reset cost: robosuite's hard reset (the simulation rebuilt from the scene's
XML), the hard reset of ``clap_lightning.sim.hard_reset`` (the scene compiled once per process, its render
context kept, no frames rendered for the sensors it replaces) and the fast reset, side by side in one run, and
whether the two hard resets give the same scenes (poses, joint state, velocities and frames, bit for bit)::

    python benchmarks/bench_reset.py --suite libero_spatial --task_id 0 --resets 3

Each mode runs in a fresh process (no scene compiled beforehand): build the env, then ``--resets`` resets of
episodes 0, 1, ... (each renders the episode's first frames at 64 px), close it and build a second env of the
scene in the same process; the seconds of each are printed.
"""

from __future__ import annotations

import json
import subprocess
import sys

_CHILD = r"""
import json, sys, time
import numpy as np
from clap_lightning.sim import hard_reset
from clap_lightning.sim.env import LiberoEnv
from clap_lightning.sim.protocol import RolloutProtocol

suite, task_id, resets, mode = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
hard_reset.ENABLED = mode != "robosuite"
start = time.perf_counter()
env = LiberoEnv(suite, task_id, RolloutProtocol(camera_size=64, hard_reset=mode != "fast"))
seconds = {"build": time.perf_counter() - start, "resets": []}
frames = []
for episode in range(resets):
    start = time.perf_counter()
    raw = env.reset(episode)
    seconds["resets"].append(time.perf_counter() - start)
    sim = env.robosuite_env.sim
    frames.append(np.concatenate([raw["agentview_image"].ravel(), sim.data.qpos, sim.data.qvel,
                                  sim.model.body_pos.ravel()]).tobytes().hex())
env.close()
start = time.perf_counter()  # a second env of the scene in this process (evaluate's next task, a callback's)
LiberoEnv(suite, task_id, RolloutProtocol(camera_size=64, hard_reset=mode != "fast")).close()
seconds["second_build"] = time.perf_counter() - start
print("RESULT " + json.dumps({"seconds": seconds, "scenes": frames}))
"""


def _run(suite: str, task_id: int, resets: int, mode: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, suite, str(task_id), str(resets), mode],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    line = next(x for x in out.stdout.splitlines() if x.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


MODES = {
    "robosuite": "robosuite's hard reset",
    "kept": "hard reset, scene kept",
    "fast": "fast reset (hard_reset false)",
}


def bench_reset(suite: str = "libero_spatial", task_id: int = 0, resets: int = 3) -> dict:
    """Build one env and reset it ``resets`` times: robosuite's hard reset, the hard reset that keeps the scene,
    and the fast reset, each in a fresh process.

    Args:
        suite: the LIBERO suite.
        task_id: the task.
        resets: resets after the build (episodes 0, 1, ...).
    """
    if resets < 1:
        raise ValueError(f"--resets {resets} must be at least 1")
    runs = {mode: _run(suite, task_id, resets, mode) for mode in MODES}
    print(f"{suite} task {task_id}: build, then {resets} resets (seconds)")
    for mode, run in runs.items():
        s = run["seconds"]
        times = " ".join(f"{r:6.2f}" for r in s["resets"])
        print(
            f"  {MODES[mode]:30} build {s['build']:6.2f}   resets {times}   a second build {s['second_build']:6.2f}"
        )
    mean = {mode: sum(run["seconds"]["resets"]) / resets for mode, run in runs.items()}
    same = runs["robosuite"]["scenes"] == runs["kept"]["scenes"]
    print(
        f"  a hard reset: {mean['kept']:.2f} s against {mean['robosuite']:.2f} s "
        f"({mean['kept'] / mean['robosuite']:.2f}x; the fast reset {mean['fast']:.2f} s); "
        f"the same scenes and frames bit for bit: {same}"
    )
    return {mode: run["seconds"] for mode, run in runs.items()} | {"same": same}


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_reset, as_positional=False)
