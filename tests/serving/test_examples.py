"""The robot client example's control loop against a real policy server (tiny policy, fake robot)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from tests.serving.conftest import TOKEN

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "robot_client.py"


def _example():
    spec = importlib.util.spec_from_file_location("robot_client", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules["robot_client"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_robot_client_executes_whole_chunks_at_the_control_rate_and_reports_latency(server):
    from clap_lightning.serving.client import PolicyClient
    from tests.sim.fake_env import FakeLiberoEnv

    example = _example()

    class Recording(example.SimulatedRobot):
        def apply(self, action):
            self.applied = [*getattr(self, "applied", []), np.asarray(action)]
            return super().apply(action)

    robot = Recording(FakeLiberoEnv("libero_spatial", 0, camera_size=32), episode=0)
    agentview, wrist, state = robot.observe()
    assert agentview.shape == wrist.shape == (32, 32, 3) and state.shape == (8,)
    with PolicyClient(server, token=TOKEN) as client:
        done, steps, log = example.run(
            client, robot, "put the bowl on the plate", control_hz=200.0, max_steps=20
        )
    assert steps == len(robot.applied) and len(log.queries) == 3  # chunks of 8: 8 + 8 + 4 steps
    assert steps == 20 or done
    assert log.chunk_seconds == 8 / 200.0
    report = log.report()
    assert "3 queries" in report and "one chunk lasts 40 ms" in report
