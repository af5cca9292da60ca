"""Recording without the simulator (the episode itself is faked): split between processes, each episode's DART
noise comes from its own place in the init-state list, so a demo (and the file's order) does not depend on which
process records it; a crashed episode runs once more (at most twice in all), one without success fails the
recording at once (the seeded episode would repeat it)."""

from __future__ import annotations

from collections import Counter
from types import SimpleNamespace

import numpy as np
import pytest

from clap_lightning.recording import record
from clap_lightning.recording.config import DemoRecording
from clap_lightning.sim import workers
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


def _flaky_recording(monkeypatch, plan: dict[int, list[str]]):
    """``record_demos`` over fakes: init state ``i``'s tries go as ``plan[i]`` says (``fail``, ``crash``), then
    succeed. Returns the tries per init state and the init states of each written file."""
    tries, written = Counter(), {}
    passes = []  # the pool options of each run_episodes pass
    original = workers.run_episodes

    def run_episodes(*args, **kwargs):
        passes.append({k: kwargs[k] for k in ("num_workers", "max_attempts")})
        return original(*args, **kwargs)

    def episode(env, policy, init_state, protocol, action_noise, rng, after_success, render, on_step):
        tries[init_state] += 1
        steps = plan.get(init_state, [])
        what = steps[tries[init_state] - 1] if tries[init_state] <= len(steps) else "ok"
        result = EpisodeResult(env.suite, env.task_id, init_state, success=what == "ok", steps=13, queries=3)
        if what == "crash":
            result.error = "RuntimeError: injected"
        return result, {"actions": np.zeros((3, 7)), "success_step": 2} if what == "ok" else None

    def env(suite, task_id, protocol):
        return SimpleNamespace(suite=suite, task_id=task_id, num_resets=0, close=lambda: None)

    monkeypatch.setattr(record, "record_episode", episode)
    monkeypatch.setattr(record, "LiberoEnv", env)
    monkeypatch.setattr(record, "task_attrs", lambda env: {})
    monkeypatch.setattr(record, "cached_config", lambda path: None)
    monkeypatch.setattr(
        DemoRecording, "check", lambda self: {(self.suite, self.task_ids[0]): SimpleNamespace(name="task_a")}
    )

    def write(path, task, demos, config):
        written[path.rsplit("/", 1)[-1]] = [d["init_state"] for d in demos]

    monkeypatch.setattr(record, "write_demo_file", write)
    monkeypatch.setattr(workers, "run_episodes", run_episodes)
    return tries, written, passes


def test_a_crashed_episode_runs_once_more_in_a_new_pass(monkeypatch, tmp_path):
    tries, written, passes = _flaky_recording(monkeypatch, {13: ["crash"]})
    recording = DemoRecording(init_states=[10, 11, 12, 13], camera_size=64)
    record.record_demos(str(tmp_path), recording, progress=False)
    assert written == {"task_a_demo.hdf5": [10, 11, 12, 13]}
    assert tries == {10: 1, 11: 1, 12: 1, 13: 2}
    # the pool retries nothing: with workers a crash costs one more run, in the second pass's new process
    assert passes == [{"num_workers": 0, "max_attempts": 1}] * 2


def test_an_episode_without_success_fails_the_recording_at_once(monkeypatch, tmp_path):
    tries, written, passes = _flaky_recording(monkeypatch, {12: ["fail"], 13: ["crash", "crash"]})
    recording = DemoRecording(init_states=[10, 12, 13], camera_size=64)
    with pytest.raises(RuntimeError, match="2 episode.s. failed under the scripted expert") as error:
        record.record_demos(str(tmp_path), recording, progress=False)
    message = str(error.value)
    assert "one without success repeats it, so it is not retried; a crash is, once" in message
    assert "'libero_spatial' task 0 (task_a), init state 12: no success in 3 steps" in message
    assert "'libero_spatial' task 0 (task_a), init state 13: crashed once, RuntimeError: injected" in message
    assert (
        written == {} and tries == {10: 1, 12: 1, 13: 1} and len(passes) == 1
    )  # never a file with fewer demos


def test_an_episode_crashing_twice_fails_the_recording_naming_suite_task_and_init_state(
    monkeypatch, tmp_path
):
    tries, written, passes = _flaky_recording(monkeypatch, {13: ["crash", "crash"]})
    recording = DemoRecording(init_states=[10, 13], camera_size=64)
    with pytest.raises(RuntimeError, match="1 episode.s. failed under the scripted expert") as error:
        record.record_demos(str(tmp_path), recording, progress=False)
    assert "'libero_spatial' task 0 (task_a), init state 13: crashed twice, RuntimeError: injected" in str(
        error.value
    )
    assert written == {} and tries == {10: 1, 13: 2} and len(passes) == 2


def test_a_pool_of_one_attempt_runs_a_killed_episode_once(tmp_path):
    """What ``record`` asks of the pool: a worker killed mid-episode is replaced but its episode is not rerun."""
    from clap_lightning.sim.protocol import RolloutProtocol
    from tests.sim.fake_env import FakeExpert, fake_env_factory

    factory = fake_env_factory(faults={("libero_spatial", 0, 1): (2, "kill")})
    keys = [("libero_spatial", 0, 0), ("libero_spatial", 0, 1), ("libero_spatial", 0, 2)]
    results = workers.run_episodes(
        keys,
        RolloutProtocol(),
        step_policy_factory=FakeExpert,
        num_workers=1,
        env_factory=factory,
        max_attempts=1,
    )
    by_key = {r.key: r for r in results}
    assert [by_key[k].success for k in keys] == [True, False, True]
    assert by_key[keys[1]].attempts == 1 and by_key[keys[1]].error.startswith("worker died (exit code -9)")
