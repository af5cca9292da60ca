"""Closed-loop evaluation in the real LIBERO simulator (few, short episodes): step counting, init states,
LIBERO-PRO instructions, resume, the scripted expert in the workers, and a killed worker. The reset is not their
subject: they take the fast one (same placements and first frames as the protocol's hard reset, see
``test_sim_protocol``)."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import time

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.sim
pytest.importorskip("libero.libero")

from clap_lightning.commands.evaluate import evaluate  # noqa: E402
from clap_lightning.policy.interface import ChunkPolicy  # noqa: E402
from clap_lightning.sim.protocol import EpisodeSelection, RolloutProtocol  # noqa: E402

torch.set_num_threads(1)
STILL = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)
LIMIT = 16


class StillPolicy(ChunkPolicy):
    """Never moves; remembers what it saw. ``kill_worker_at`` SIGKILLs the rollout worker on that call."""

    horizon = 8

    def __init__(self, kill_worker_at: int | None = None):
        self.observations = []
        self.kill_worker_at = kill_worker_at

    def act(self, observations):
        self.observations.extend(observations)
        if self.kill_worker_at == len(self.observations):
            for child in mp.active_children():
                if child.name == "libero-rollout-worker":
                    os.kill(child.pid, signal.SIGKILL)
        return np.tile(STILL, (len(observations), self.horizon, 1))


def test_still_policy_step_count_distinct_init_states_and_resume(tmp_path):
    output = tmp_path / "results.json"
    policy = StillPolicy()
    common = dict(
        output=str(output),
        protocol=RolloutProtocol(max_steps=LIMIT, camera_size=128, hard_reset=False),
        num_workers=0,  # in this process (the workers' runs are tested below)
        progress=False,
    )
    data = evaluate(
        policy_factory=lambda: policy,
        selection=EpisodeSelection(["libero_spatial"], [0], episodes_per_task=2),
        **common,
    )
    assert [(e["steps"], e["success"], e["error"]) for e in data["episodes"]] == [
        (LIMIT + 10, False, None)
    ] * 2
    assert len(policy.observations) == 2 * 2  # queries at steps 10 and 18 of each episode
    first_frames = [policy.observations[0].agentview, policy.observations[2].agentview]
    assert first_frames[0].shape == (128, 128, 3)
    assert not np.array_equal(*first_frames), "episodes 0 and 1 should start from different init states"
    # resume: only episode 2 runs
    resumed = StillPolicy()
    data = evaluate(
        policy_factory=lambda: resumed,
        selection=EpisodeSelection(["libero_spatial"], [0], episodes_per_task=3),
        **common,
    )
    assert [e["episode"] for e in data["episodes"]] == [0, 1, 2] and len(resumed.observations) == 2
    assert json.loads(output.read_text())["fingerprint"]["versions"]["mujoco"]
    # init state 1 chosen alone starts from the scene episode 1 of the sequential run started from
    alone = StillPolicy()
    data = evaluate(
        policy_factory=lambda: alone,
        selection=EpisodeSelection(["libero_spatial"], [0], init_states=[1]),
        **{**common, "output": str(tmp_path / "alone.json")},
    )
    assert [e["episode"] for e in data["episodes"]] == [1]
    assert data["fingerprint"]["selection"]["init_states"] == [1]
    np.testing.assert_array_equal(alone.observations[0].agentview, first_frames[1])


def test_pro_suite_uses_env_instruction(tmp_path):
    from libero.libero import benchmark

    policy = StillPolicy()
    data = evaluate(
        policy_factory=lambda: policy,
        output=str(tmp_path / "pro.json"),
        selection=EpisodeSelection(suites=["libero_goal_lan"], task_ids=[0], episodes_per_task=1),
        protocol=RolloutProtocol(max_steps=8, camera_size=128, hard_reset=False),
        num_workers=0,
        progress=False,
    )
    record = data["episodes"][0]
    assert record["error"] is None and record["steps"] == 18
    base_language = benchmark.get_benchmark_dict()["libero_goal_lan"]().get_task(0).language
    assert record["instruction"] == policy.observations[0].instruction
    assert record["instruction"] != base_language, (
        "PRO instructions come from the BDDL / env, not task.language"
    )
    assert list(data["pro_table"]) == ["libero_goal"] and list(data["pro_table"]["libero_goal"]) == ["lan"]
    assert data["pro_table"]["libero_goal"]["lan"]["success_rate"] == 0.0


def test_killed_worker_is_retried_and_the_run_finishes(tmp_path):
    policy = StillPolicy(kill_worker_at=1)
    start = time.monotonic()
    data = evaluate(
        policy_factory=lambda: policy,
        output=str(tmp_path / "killed.json"),
        selection=EpisodeSelection(suites=["libero_spatial"], task_ids=[1], episodes_per_task=1),
        protocol=RolloutProtocol(max_steps=LIMIT, camera_size=128, hard_reset=False),
        progress=False,
    )
    record = data["episodes"][0]
    assert (record["attempts"], record["steps"], record["error"]) == (2, LIMIT + 10, None)
    assert time.monotonic() - start < 150


def test_scripted_expert_runs_inside_the_workers(tmp_path):
    data = evaluate(
        policy="expert",
        output=str(tmp_path / "expert.json"),
        selection=EpisodeSelection(suites=["libero_spatial"], task_ids=[0], episodes_per_task=1),
        protocol=RolloutProtocol(camera_size=64, hard_reset=False),  # the expert renders nothing
        progress=False,
    )
    record = data["episodes"][0]
    assert record["error"] is None and 10 < record["steps"] <= 230
    assert record["success"], f"the scripted expert failed libero_spatial task 0 episode 0: {record}"
