"""Drive a robot from a policy server: two cameras + the instruction → an action chunk → executed at the control
rate, with the latency budget printed.

Start a server, then the client::

    python -m clap_lightning serve --checkpoint runs/quickstart/checkpoints/last.ckpt --port 8000
    python examples/robot_client.py --url http://127.0.0.1:8000 --instruction "pick up the black bowl ..."

``Robot`` is the part to write for real hardware: ``observe()`` returns the two upright H×W×3 uint8 camera
frames and the robot state (the 8 numbers the policy was trained with: eef position, eef axis-angle, the two
finger positions; ``None`` when it was trained without it), ``apply(action)`` sends one 7-D delta action
(LIBERO's OSC_POSE convention: translation, rotation, gripper −1 open / +1 close). The stand-in here is a
LIBERO task in the simulator (``--suite``, ``--task_id``), so the script runs end to end without hardware.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import numpy as np


class Robot:
    """What the control loop needs from a robot."""

    def observe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(agentview, wrist, state) now."""
        raise NotImplementedError

    def apply(self, action: np.ndarray) -> bool:
        """Send one action; True once the task is done (a real robot: return False, stop by hand)."""
        raise NotImplementedError


class SimulatedRobot(Robot):
    """A LIBERO task standing in for hardware (an env with ``LiberoEnv``'s interface)."""

    def __init__(self, env, episode: int = 0) -> None:
        self.env = env
        self.raw = env.reset(episode)
        for _ in range(10):  # the protocol's wait steps: objects settle
            self.raw, _, _, _ = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]), render=False)
        self.raw = {**self.raw, **env.render_observation()}

    def observe(self):
        observation = self.env.to_observation(self.raw)
        return observation.agentview, observation.wrist, observation.state

    def apply(self, action):
        self.raw, _, done, _ = self.env.step(action, render=True)
        return bool(done)


@dataclass
class LatencyLog:
    """Per-query latency against the time one chunk takes to execute."""

    chunk_seconds: float
    queries: list[float] = field(default_factory=list)
    late_steps: int = 0

    def report(self) -> str:
        q = np.array(self.queries) * 1000
        budget = self.chunk_seconds * 1000
        return (
            f"{len(q)} queries: latency mean {q.mean():.0f} ms, p95 {np.percentile(q, 95):.0f} ms, max {q.max():.0f} ms; "
            f"one chunk lasts {budget:.0f} ms at the control rate, so a query {'fits' if q.mean() < budget else 'does not fit'} "
            f"in it ({100 * q.mean() / budget:.0f} % of the budget); the robot waited {q.sum() / 1000:.1f} s for the "
            f"policy in all; {self.late_steps} control steps missed their deadline"
        )


def run(
    client, robot: Robot, instruction: str, control_hz: float = 20.0, max_steps: int = 220, stream="robot"
):
    """Query, execute the chunk at ``control_hz``, repeat until done or ``max_steps``; returns (done, steps, log)."""
    period = 1.0 / control_hz
    log, steps, done = None, 0, False
    while steps < max_steps and not done:
        agentview, wrist, state = robot.observe()
        start = time.perf_counter()
        answer = client.act_with_details(agentview, wrist, instruction, state=state, stream=stream)
        latency = time.perf_counter() - start
        chunk = np.asarray(answer["actions"], dtype=np.float64)
        if log is None:
            log = LatencyLog(chunk_seconds=len(chunk) * period)
        log.queries.append(latency)
        text = " ".join(answer["text"].split())[:80]
        print(f"step {steps:4d}  query {1000 * latency:6.0f} ms  {answer['status']:8s}  {text}", flush=True)
        deadline = time.perf_counter()
        for action in chunk:
            done = robot.apply(action)
            steps += 1
            deadline += period
            pause = deadline - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            else:
                log.late_steps += 1
            if done or steps >= max_steps:
                break
    return done, steps, log


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--token", default=None, help="the server's bearer token")
    parser.add_argument("--instruction", default=None, help="default: the simulated task's own")
    parser.add_argument("--control_hz", type=float, default=20.0, help="LIBERO's control rate is 20 Hz")
    parser.add_argument("--max_steps", type=int, default=220)
    parser.add_argument("--suite", default="libero_spatial", help="the simulated stand-in robot's suite")
    parser.add_argument("--task_id", type=int, default=0)
    parser.add_argument("--episode", type=int, default=0, help="init state of the stand-in")
    parser.add_argument("--camera_size", type=int, default=128)
    return parser


def main(argv: list[str] | None = None) -> tuple[bool, int]:
    args = build_parser().parse_args(argv)

    from clap_lightning.serving.client import PolicyClient
    from clap_lightning.sim.env import LiberoEnv
    from clap_lightning.sim.protocol import RolloutProtocol

    # the fast reset: one episode per run, so only its placement matters (the same as the hard reset's)
    env = LiberoEnv(args.suite, args.task_id, RolloutProtocol(camera_size=args.camera_size, hard_reset=False))
    try:
        robot = SimulatedRobot(env, args.episode)
        instruction = args.instruction or env.instruction
        with PolicyClient(args.url, token=args.token) as client:
            print(f"server: {client.info()['representation']['class_path']}; instruction: {instruction!r}")
            done, steps, log = run(client, robot, instruction, args.control_hz, args.max_steps)
    finally:
        env.close()
    print(f"{'success' if done else 'not done'} after {steps} steps")
    print(log.report())
    print(
        "(the simulated stand-in renders both cameras at every step, slower than the control rate on a CPU)"
    )
    return done, steps


if __name__ == "__main__":
    main()
