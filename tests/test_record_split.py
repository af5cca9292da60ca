"""Recording split between processes: each episode's DART noise comes from its own place in the init-state
list, so a demo (and the file's order) does not depend on which process records it (no simulator: the episode
itself is faked)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from clap_lightning.sim import record


def _fake_episode(env, expert, episode, max_steps, action_noise, rng, after_success, render):
    """An "episode" whose actions are its noise draws; init state 12 fails."""
    return {"actions": rng.normal(0.0, action_noise, (3, 7)), "success_step": 2}, episode != 12


def _run(episodes):
    settings = record._Settings("libero_spatial", 0, 64, 7, 100, 0, 0.3)
    env = SimpleNamespace(num_resets=0)
    return record._run_episodes(env, lambda _: None, settings, episodes, render=True, say=lambda _: None)


def test_noise_and_order_follow_the_init_state_list_not_the_split(monkeypatch):
    monkeypatch.setattr(record, "record_episode", _fake_episode)
    episodes = list(enumerate([10, 11, 12, 11]))
    whole = _run(episodes)
    assert [demo[:2] for demo in whole] == [(0, 10), (1, 11), (3, 11)]  # the failure (12) is dropped
    halves = sorted(_run(episodes[0::2]) + _run(episodes[1::2]), key=lambda demo: demo[0])
    assert [demo[:2] for demo in halves] == [demo[:2] for demo in whole]
    for one, other in zip(whole, halves, strict=True):
        np.testing.assert_array_equal(one[3]["actions"], other[3]["actions"])
    # an init state listed twice: two different noisy demos
    assert not np.allclose(whole[1][3]["actions"], whole[2][3]["actions"])
    # the seed is part of the draw
    expected = np.random.default_rng([7, 0, 3]).normal(0.0, 0.3, (3, 7))
    np.testing.assert_array_equal(whole[2][3]["actions"], expected)
