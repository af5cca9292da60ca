"""Recording split between processes: each episode's DART noise comes from its own place in the init-state
list, so a demo (and the file's order) does not depend on which process records it (no simulator: the episode
itself is faked)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from clap_lightning.sim import record
from clap_lightning.sim.recording import DemoRecording
from clap_lightning.sim.rollout import EpisodeResult

RECORDING = DemoRecording(init_states=[10, 11, 12, 11], camera_size=64, max_steps=100, action_noise=0.3)


def _fake_episode(env, policy, episode, protocol, action_noise, rng, after_success, render, on_step):
    """An "episode" whose actions are its noise draws; init state 12 fails."""
    result = EpisodeResult("libero_spatial", 0, episode, success=episode != 12, steps=3)
    return result, {"actions": rng.normal(0.0, action_noise, (3, 7)), "success_step": 2}


def _run(positions):
    """The demos the recording's episode runner keeps of ``positions``, as one process would record them."""
    runner = record._EpisodeRecorder(RECORDING, render=True)
    env = SimpleNamespace(num_resets=0)
    results = [runner(env, ("libero_spatial", 0, p), RECORDING.protocol()) for p in positions]
    return [result.demo for result in results if result.success]


def test_noise_and_order_follow_the_init_state_list_not_the_split(monkeypatch):
    monkeypatch.setattr(record, "record_episode", _fake_episode)
    monkeypatch.setattr(record, "task_attrs", lambda env: {})
    whole = _run([0, 1, 2, 3])
    assert [(d["position"], d["init_state"]) for d in whole] == [(0, 10), (1, 11), (3, 11)]  # 12 is dropped
    halves = sorted(_run([0, 2]) + _run([1, 3]), key=lambda demo: demo["position"])
    assert [d["position"] for d in halves] == [d["position"] for d in whole]
    for one, other in zip(whole, halves, strict=True):
        np.testing.assert_array_equal(one["arrays"]["actions"], other["arrays"]["actions"])
    # an init state listed twice: two different noisy demos
    assert not np.allclose(whole[1]["arrays"]["actions"], whole[2]["arrays"]["actions"])
    # the seed is part of the draw
    expected = np.random.default_rng([7, 0, 3]).normal(0.0, 0.3, (3, 7))
    np.testing.assert_array_equal(whole[2]["arrays"]["actions"], expected)
