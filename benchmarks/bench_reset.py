"""What an env build and each hard reset cost with one MuJoCo compilation per scene and process
its render context kept and no frames rendered for the sensors it replaces (``clap_lightning.sim.hard_reset``)
against robosuite's own hard reset, which rebuilds all of it, side by side in one run,
and whether the two give the same scene (poses, joint state and frames, bit for bit)::

    python benchmarks/bench_reset.py --suite libero_spatial --task_id 0 --resets 3

Each mode runs in a fresh process (no scene compiled beforehand): build the env, then ``--resets`` hard resets
(the protocol's default) of episodes 0, 1, ...; the seconds of the build and of each reset are printed.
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

suite, task_id, resets, cached = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
hard_reset.ENABLED = cached
start = time.perf_counter()
env = LiberoEnv(suite, task_id, RolloutProtocol(camera_size=64, hard_reset=True))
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
print("RESULT " + json.dumps({"seconds": seconds, "scenes": frames}))
"""


def _run(suite: str, task_id: int, resets: int, cached: bool) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, suite, str(task_id), str(resets), "1" if cached else "0"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    line = next(x for x in out.stdout.splitlines() if x.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def bench_reset(suite: str = "libero_spatial", task_id: int = 0, resets: int = 3) -> dict:
    """Build one env and hard-reset it ``resets`` times, compiling each scene once and compiling every time.

    Args:
        suite: the LIBERO suite.
        task_id: the task.
        resets: hard resets after the build (episodes 0, 1, ...).
    """
    if resets < 1:
        raise ValueError(f"--resets {resets} must be at least 1")
    every = _run(suite, task_id, resets, cached=False)
    once = _run(suite, task_id, resets, cached=True)
    same = every["scenes"] == once["scenes"]
    print(f"{suite} task {task_id}: build, then {resets} hard resets (seconds)")
    for name, run in (("robosuite's hard reset", every), ("the same scene kept", once)):
        s = run["seconds"]
        print(f"  {name:28} build {s['build']:6.2f}   resets " + " ".join(f"{r:6.2f}" for r in s["resets"]))
    total = {name: run["seconds"]["build"] + sum(run["seconds"]["resets"]) for name, run in
             (("every", every), ("once", once))}  # fmt: skip
    print(
        f"  total {total['once']:.1f} s against {total['every']:.1f} s: {total['once'] / total['every']:.2f}x; "
        f"the same scenes bit for bit: {same}"
    )
    return {"every": every["seconds"], "once": once["seconds"], "same": same}


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_reset, as_positional=False)
