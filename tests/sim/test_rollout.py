"""Fast tests of the rollout bookkeeping with the fake env: step counting, results / CI math, resume,
sharding, batching across workers, and worker crash → retry → failure without hanging."""

from __future__ import annotations

import functools
import json
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from callbacks import LiberoRolloutCallback
from clap_lightning.commands.evaluate import evaluate
from clap_lightning.policy.interface import ChunkPolicy
from clap_lightning.results.summary import summarize, wilson_interval
from clap_lightning.sim.protocol import (
    EpisodeSelection,
    RolloutProtocol,
    episode_keys,
    select_init_states,
    settle_protocol,
    shard,
    validate_selection,
)
from clap_lightning.sim.rollout import run_episode
from clap_lightning.sim.shards import Shards
from clap_lightning.sim.suites import Suite
from clap_lightning.sim.workers import WorkerPool, run_episodes
from tests.sim.fake_env import FakeChunkPolicy, FakeExpert, FakeLiberoEnv, fake_env_factory

torch.set_num_threads(1)
STILL = [0, 0, 0, 0, 0, 0, -1]


def test_never_moving_policy_runs_limit_plus_wait_steps_and_renders_only_at_queries():
    env = FakeLiberoEnv("libero_spatial", 0)
    protocol = RolloutProtocol(max_steps=20)
    result = run_episode(env, 0, protocol, policy=FakeChunkPolicy(STILL))
    assert (result.success, result.steps, result.queries, result.error) == (False, 30, 3, None)
    assert env.renders == 3  # reset not rendered (wait steps follow), one frame per query
    assert protocol.step_limit("libero_10_swap") == 20


def test_success_ends_episode_at_once_and_replan_steps():
    env = FakeLiberoEnv("libero_goal", 1)
    result = run_episode(env, 3, RolloutProtocol(), policy=FakeChunkPolicy())
    assert result.success and result.steps == 10 + 13  # goal 0.65 at 0.05 per step
    result = run_episode(env, 0, RolloutProtocol(max_steps=20, replan_steps=5), policy=FakeChunkPolicy(STILL))
    assert (result.steps, result.queries) == (30, 4)


def test_after_success_goes_on_that_many_steps_and_says_so():
    """``record`` keeps the expert's release and retreat: the loop runs ``after_success`` more steps (one query
    each at ``action_horizon`` 1), its queries flagged ``succeeded``, and every step's frames are rendered."""
    from clap_lightning.sim.rollout import drive, episode_loop

    env = FakeLiberoEnv("libero_goal", 1)
    flags = []

    def act(query):
        flags.append((query.step, query.succeeded))
        return np.array([[1.0, 0, 0, 0, 0, 0, -1]])

    protocol = RolloutProtocol(action_horizon=1)
    result = drive(episode_loop(env, 3, protocol, needs_images=True, after_success=4), act)
    assert result.success and result.steps == 10 + 13 + 4  # success at the 13th policy step (goal 0.65)
    assert [step for step, succeeded in flags if succeeded] == [23, 24, 25, 26]
    assert len(flags) == 13 + 4 and env.renders == 13 + 4
    result = drive(episode_loop(env, 3, protocol, needs_images=True), act)
    assert result.steps == 10 + 13  # without after_success the episode ends at its success


class CountingChunkPolicy(ChunkPolicy):
    """The k-th query's chunk moves by k at every step of the chunk (horizon 3)."""

    horizon = 3

    def __init__(self):
        self.calls = 0

    def act(self, observations):
        self.calls += 1
        return np.tile([float(self.calls), 0, 0, 0, 0, 0, -1], (len(observations), self.horizon, 1))


def test_temporal_ensembling_queries_every_step_and_weights_newest_one_older_half():
    env = FakeLiberoEnv("libero_spatial", 0)
    protocol = RolloutProtocol(max_steps=4, num_wait_steps=0, ensemble=0.5)
    policy = CountingChunkPolicy()
    result = run_episode(env, 0, protocol, policy=policy)
    assert (result.steps, result.queries, protocol.steps_per_query) == (4, 4, 1)
    executed = [
        1.0,
        (2 + 0.5 * 1) / 1.5,
        (3 + 0.5 * 2 + 0.5 * 1) / 2,
        (4 + 0.5 * 3 + 0.5 * 2) / 2,
    ]  # 1st expired
    assert env.position == pytest.approx(0.05 * sum(executed))
    policy.calls = 0
    run_episode(env, 1, RolloutProtocol(max_steps=1, num_wait_steps=0, ensemble=0.5), policy=policy)
    assert env.position == pytest.approx(0.05 * 1.0)  # a new episode starts without the old chunks
    with pytest.raises(ValueError, match="ensemble .* must be >= 0"):
        RolloutProtocol(ensemble=-0.5)


def test_ensembled_gripper_is_snapped_to_open_or_close_as_vla0_does():
    class Flipping(ChunkPolicy):
        """Chunks of 3 steps whose gripper command is, per query, close, open, open, close, ..."""

        horizon, calls = 3, 0

        def act(self, observations):
            gripper = [1.0, -1.0, -1.0, 1.0][self.calls % 4]
            self.calls += 1
            return np.tile([0, 0, 0, 0, 0, 0, gripper], (len(observations), self.horizon, 1))

    def executed_grippers(protocol, policy):
        env, grippers = FakeLiberoEnv("libero_spatial", 0), []
        step = env.step
        env.step = lambda action, render=True: grippers.append(action[6]) or step(action, render)
        run_episode(env, 0, protocol, policy=policy)
        return grippers

    ensembled = dict(max_steps=4, num_wait_steps=0, ensemble=0.5)
    # the weighted means 1, (0.5 - 1) / 1.5, (0.5 - 0.5 - 1) / 2 and (-0.5 - 0.5 + 1) / 2 (the first chunk expired)
    unsnapped = executed_grippers(RolloutProtocol(**ensembled, snap_gripper=False), Flipping())
    assert unsnapped == pytest.approx([1.0, -1 / 3, -0.5, 0.0])
    assert executed_grippers(RolloutProtocol(**ensembled), Flipping()) == [1.0, -1.0, -1.0, -1.0]  # 0 opens
    # without ensembling the chunks run as written; the field is in every results file's fingerprint
    half = FakeChunkPolicy([0, 0, 0, 0, 0, 0, 0.25], horizon=3)
    assert executed_grippers(RolloutProtocol(max_steps=2, num_wait_steps=0), half) == [0.25, 0.25]
    assert RolloutProtocol().to_dict()["snap_gripper"] is True


def test_published_step_limits():
    protocol = RolloutProtocol()
    limits = {
        s: protocol.step_limit(s) for s in ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    }
    assert limits == {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}
    assert protocol.step_limit("libero_90") == 400
    assert protocol.step_limit("libero_object_lan") == 280 and Suite.of("libero_10_task").base == "libero_10"


def test_episode_exceptions_and_bad_chunks_are_failures():
    env = FakeLiberoEnv("libero_spatial", 0, faults={("libero_spatial", 0, 1): (12, "raise")})
    result = run_episode(env, 1, RolloutProtocol(), policy=FakeChunkPolicy())
    assert not result.success and "injected fault" in result.error and result.steps == 12
    result = run_episode(env, 0, RolloutProtocol(), policy=FakeChunkPolicy(horizon=8, action=[1, 2, 3]))
    assert not result.success and "shape" in result.error
    result = run_episode(env, 0, RolloutProtocol(), policy=FakeChunkPolicy(fail=True))
    assert result.error == "RuntimeError: fake policy failure"


def test_expert_step_policy_and_video():
    env = FakeLiberoEnv("libero_spatial", 0)
    result = run_episode(env, 0, RolloutProtocol(), step_policy=FakeExpert(), record_video=True)
    # agentview beside the wrist camera, every step (the reset frame included)
    assert result.success and result.queries == 10 and result.video.shape == (21, 16, 32, 3)
    assert [n["step"] for n in result.notes] == list(range(10, 20)) and len(result.notes[0]["chunk"]) == 1


def test_wilson_interval_and_summary():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    np.testing.assert_allclose(wilson_interval(5, 10), (0.2366, 0.7634), atol=1e-4)
    np.testing.assert_allclose(wilson_interval(10, 10), (0.7225, 1.0), atol=1e-4)
    np.testing.assert_allclose(wilson_interval(0, 50), (0.0, 0.0713), atol=1e-4)
    records = [
        {"suite": s, "task_id": t, "episode": e, "success": ok, "error": None}
        for s, t, e, ok in [
            ("libero_goal", 0, 0, True),
            ("libero_goal", 0, 1, False),
            ("libero_goal_lan", 0, 0, False),
        ]
    ]
    summary = summarize(records)
    assert summary["suites"]["libero_goal"]["success_rate"] == 0.5
    table = summary["pro_table"]
    assert {base: {c: cell["success_rate"] for c, cell in row.items()} for base, row in table.items()} == {
        "libero_goal": {"original": 0.5, "lan": 0.0}
    }
    assert table["libero_goal"]["original"]["ci95"] == [0.0945, 0.9055]
    assert (
        table["libero_goal"]["lan"]["suite"] == "libero_goal_lan"
        and "expert" not in table["libero_goal"]["lan"]
    )
    assert summary["overall"]["episodes"] == 3


def test_selection_is_validated():
    with pytest.raises(ValueError, match="'libero_foo' is not a supported suite"):
        validate_selection(["libero_foo"], None, [0, 1])
    with pytest.raises(ValueError, match="task id 10 is out of range for suite 'libero_goal'"):
        validate_selection(["libero_goal"], [10], [0, 1])
    validate_selection(["libero_90"], [89], list(range(50)))
    with pytest.raises(
        ValueError, match=r"init states \[50\] are out of range for suite 'libero_goal' \(init states 0..49\)"
    ):
        validate_selection(["libero_goal"], None, select_init_states(episodes_per_task=51))


def test_init_state_selection_lists_ranges_and_the_episodes_per_task_default():
    assert select_init_states() == list(range(50))
    assert select_init_states(episodes_per_task=3) == [0, 1, 2]
    assert select_init_states("30:33") == [30, 31, 32] and select_init_states([31, 30]) == [31, 30]
    for bad, match in (("30-50", "not a range"), ("5:5", "selects no init state"), ([3, 3], "duplicates")):
        with pytest.raises(ValueError, match=match):
            select_init_states(bad)
    with pytest.raises(ValueError, match="not both"):
        select_init_states([1], episodes_per_task=2)
    assert [k[2] for k in episode_keys(["libero_goal"], [0], select_init_states("30:32"))] == [30, 31]


def test_sharding_covers_every_episode_once():
    keys = episode_keys(["libero_spatial", "libero_goal_swap"], [0, 3], list(range(5)))
    shards = [shard(keys, r, 3) for r in range(3)]
    assert sorted(k for s in shards for k in s) == sorted(keys) and len(keys) == 20
    assert shards[1] == keys[1::3]


def _never_built(suite, task_id, protocol):
    raise AssertionError("an env was built")


def test_bad_input_fails_before_any_env(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ckpt"):
        evaluate(
            checkpoint=str(tmp_path / "nope.ckpt"),
            selection=EpisodeSelection(suites=["libero_goal"]),
            env_factory=_never_built,
        )
    with pytest.raises(ValueError, match="not a supported suite"):
        evaluate(
            policy="expert", selection=EpisodeSelection(suites=["libero_nope"]), env_factory=_never_built
        )
    with pytest.raises(ValueError, match="out of range"):
        evaluate(
            policy="expert",
            selection=EpisodeSelection(suites=["libero_goal"], task_ids=[12]),
            env_factory=_never_built,
        )


def test_evaluate_writes_results_and_resumes(tmp_path):
    output = tmp_path / "results.json"
    calls = []

    def policy_factory():
        policy = FakeChunkPolicy()
        calls.append(policy)
        return policy

    common = dict(num_workers=0, progress=False)

    def selection(**count) -> EpisodeSelection:
        return EpisodeSelection(["libero_goal", "libero_goal_lan"], [0, 1], **count)

    data = evaluate(
        output=str(output),
        selection=selection(episodes_per_task=2),
        env_factory=fake_env_factory(),
        policy_factory=policy_factory,
        **common,
    )
    assert data["complete"] and len(data["episodes"]) == 8 and data["overall"]["success_rate"] == 1.0
    on_disk = json.loads(output.read_text())
    assert (
        on_disk["fingerprint"]["protocol"]["seed"] == 7
        and on_disk["fingerprint"]["step_limits"]["libero_goal"] == 300
    )
    assert (
        on_disk["tasks"][0]["ci95"] == [0.3424, 1.0]
        and on_disk["pro_table"]["libero_goal"]["lan"]["success_rate"] == 1.0
    )
    assert {"suite", "task_id", "episode", "success", "steps", "error", "instruction"} <= set(
        on_disk["episodes"][0]
    )
    # resume: only the new episodes run
    data = evaluate(
        output=str(output),
        selection=selection(episodes_per_task=3),
        env_factory=fake_env_factory(),
        policy_factory=policy_factory,
        **common,
    )
    assert (
        len(data["episodes"]) == 12 and len(calls[-1].batch_sizes) == 4 * 2
    )  # 4 new episodes, 2 queries each
    # everything done: no policy is even built
    evaluate(
        output=str(output),
        selection=selection(episodes_per_task=3),
        env_factory=fake_env_factory(),
        policy_factory=policy_factory,
        **common,
    )
    assert len(calls) == 2
    with pytest.raises(ValueError, match="different protocol"):
        evaluate(
            output=str(output),
            selection=selection(),
            protocol=RolloutProtocol(seed=8),
            env_factory=fake_env_factory(),
            policy_factory=policy_factory,
            **common,
        )
    data = evaluate(
        output=str(output),
        protocol=RolloutProtocol(seed=8),
        overwrite=True,
        selection=selection(episodes_per_task=1),
        env_factory=fake_env_factory(),
        policy_factory=policy_factory,
        **common,
    )
    assert len(data["episodes"]) == 4


def test_workers_batch_queries_into_one_call_and_match_in_process(tmp_path):
    keys = episode_keys(["libero_spatial"], [0, 1], [0, 1])
    protocol = RolloutProtocol(max_steps=24)
    policy = FakeChunkPolicy(STILL)
    # both workers' first envs are built together, however unevenly the two processes start
    env_factory = fake_env_factory(step_delay=0.005, start_barrier=(str(tmp_path), 2))
    pool = WorkerPool(2, protocol, env_factory=env_factory, worker_timeout_s=30)
    results = pool.run(keys, policy)
    assert sorted(r.key for r in results) == keys
    assert all(r.steps == 34 and r.queries == 3 and r.error is None for r in results)
    assert max(policy.batch_sizes) == 2 and sum(policy.batch_sizes) == 12
    expert = run_episodes(
        keys, protocol, step_policy_factory=FakeExpert, num_workers=2, env_factory=fake_env_factory()
    )
    assert sorted((r.key, r.success, r.steps) for r in expert) == [(k, True, 10 + 10 + k[2]) for k in keys]


def test_kept_workers_and_their_envs_serve_the_next_run_and_a_dead_one_is_replaced(tmp_path):
    builds = tmp_path / "builds"  # each env build leaves one file here
    builds.mkdir()
    keys = episode_keys(["libero_spatial"], [0], [0, 1, 2, 3])  # one task: each worker builds one env
    protocol = RolloutProtocol(max_steps=8)
    factory = fake_env_factory(start_barrier=(str(builds), 1))
    with WorkerPool(2, protocol, env_factory=factory, worker_timeout_s=30, keep_workers=True) as pool:
        first = pool.run(keys, FakeChunkPolicy(STILL))
        assert pool.started == 2 and pool.live_workers == 2 and len(list(builds.iterdir())) == 2
        second = pool.run(keys, FakeChunkPolicy(STILL))  # no process started, no env built
        assert pool.started == 2 and len(list(builds.iterdir())) == 2
        assert sorted((r.key, r.steps) for r in first) == sorted((r.key, r.steps) for r in second)
        pool._kept[0].process.kill()  # dies while idle
        pool._kept[0].process.join(5)
        third = pool.run(keys[:2], FakeChunkPolicy(STILL))
        assert pool.started == 3 and sorted(r.key for r in third) == keys[:2]
        assert all(r.error is None for r in first + second + third)
    assert pool.live_workers == 0
    once = WorkerPool(1, protocol, env_factory=fake_env_factory())  # the default: stopped after each run
    once.run(keys[:1], FakeChunkPolicy(STILL))
    once.run(keys[:1], FakeChunkPolicy(STILL))
    assert once.started == 2 and once.live_workers == 0


def _env_noting_threads(suite, task_id, protocol, folder):
    """An env factory that notes the worker's thread-pool variables (a file per variable) before building."""
    from clap_lightning.sim.workers import THREAD_VARIABLES

    for name in THREAD_VARIABLES:
        (Path(folder) / name).write_text(os.environ.get(name, "unset"))
    return FakeLiberoEnv(suite, task_id, camera_size=settle_protocol(protocol).camera_size)


def test_workers_thread_pools_get_their_share_of_the_cores_unless_the_user_set_them(tmp_path, monkeypatch):
    from clap_lightning.sim.workers import THREAD_VARIABLES

    for name in THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")  # the user's choice wins
    factory = functools.partial(_env_noting_threads, folder=str(tmp_path))
    keys = episode_keys(["libero_spatial"], [0], [0])
    pool = WorkerPool(1, RolloutProtocol(max_steps=8), env_factory=factory, threads_per_worker=2)
    assert all(r.error is None for r in pool.run(keys, FakeChunkPolicy(STILL)))
    seen = {name: (tmp_path / name).read_text() for name in THREAD_VARIABLES}
    assert seen == {
        "OMP_NUM_THREADS": "2",
        "OPENBLAS_NUM_THREADS": "2",
        "MKL_NUM_THREADS": "3",
        "LP_NUM_THREADS": "2",
    }
    assert "OMP_NUM_THREADS" not in os.environ  # the parent's environment is restored
    # workers that render every step keep Mesa's default (a thread per core renders faster even when shared)
    video = WorkerPool(
        1, RolloutProtocol(max_steps=8), env_factory=factory, threads_per_worker=2, record_video=True
    )
    assert all(r.error is None for r in video.run(keys, FakeChunkPolicy(STILL)))
    assert (tmp_path / "LP_NUM_THREADS").read_text() == "unset"
    assert (tmp_path / "OPENBLAS_NUM_THREADS").read_text() == "2"
    assert WorkerPool(64, RolloutProtocol()).threads_per_worker == 1  # never below one
    with pytest.raises(ValueError, match="threads_per_worker must be >= 1"):
        WorkerPool(1, RolloutProtocol(), threads_per_worker=0)


def test_callback_keeps_its_workers_across_rollouts_until_teardown(monkeypatch):
    from types import SimpleNamespace

    callback = LiberoRolloutCallback(
        selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0], episodes_per_task=2),
        num_workers=1,
        env_factory=fake_env_factory(),
    )
    monkeypatch.setattr(LiberoRolloutCallback, "_log", lambda *args: None)
    trainer = SimpleNamespace(sanity_checking=False, current_epoch=0, global_rank=0, world_size=1)
    module = SimpleNamespace(
        training=True, eval=lambda: None, train=lambda mode: None, as_policy=FakeChunkPolicy
    )
    callback.on_train_epoch_end(trainer, module)
    pool = callback.workers.pool
    trainer.current_epoch = 1
    callback.on_train_epoch_end(trainer, module)
    assert callback.workers.pool is pool and pool.started == 1 and pool.live_workers == 1
    assert len(callback.last_results) == 2 and all(r.error is None for r in callback.last_results)
    callback.teardown(trainer, module, "fit")
    assert callback.workers.pool is None and pool.live_workers == 0


def test_killed_worker_is_retried_then_counted_failed_without_hanging(tmp_path):
    keys = episode_keys(["libero_spatial"], [0], [0, 1, 2])
    faults = {("libero_spatial", 0, 0): (15, "kill"), ("libero_spatial", 0, 2): (5, "kill")}
    once = tmp_path / "once"
    once.mkdir()
    # episode 0 dies once (retry succeeds); episode 2 dies every time (retried once, then failed)
    factory = fake_env_factory(faults={**faults, ("libero_spatial", 0, 1): (3, "hang")}, fault_once_dir=None)
    start = time.monotonic()
    results = run_episodes(
        keys,
        RolloutProtocol(max_steps=16),
        step_policy_factory=FakeExpert,
        num_workers=2,
        env_factory=factory,
        worker_timeout_s=4,
    )
    assert time.monotonic() - start < 90
    by_episode = {r.episode: r for r in results}
    assert sorted(by_episode) == [0, 1, 2]
    assert all(not r.success and r.attempts == 2 for r in results)
    assert "died" in by_episode[2].error and "no progress" in by_episode[1].error
    retried = run_episodes(
        keys[:1],
        RolloutProtocol(max_steps=16),
        step_policy_factory=FakeExpert,
        num_workers=1,
        env_factory=fake_env_factory(faults=faults, fault_once_dir=str(once)),
    )
    assert retried[0].success and retried[0].attempts == 2 and retried[0].error is None


def test_callback_logs_success_and_restores_train_mode(tmp_path):
    import lightning.pytorch as pl

    class Module(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.layer = torch.nn.Linear(2, 1)
            self.modes = []

        def training_step(self, batch, batch_idx):
            return self.layer(batch[0]).sum()

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

        def train_dataloader(self):
            return torch.utils.data.DataLoader(
                torch.utils.data.TensorDataset(torch.zeros(2, 2)), batch_size=2
            )

        def as_policy(self):
            self.modes.append(self.training)
            return FakeChunkPolicy()

    callback = LiberoRolloutCallback(
        selection=EpisodeSelection(
            suites=["libero_spatial", "libero_spatial_object"], task_ids=[0, 1], episodes_per_task=2
        ),
        num_workers=0,
        every_n_epochs=2,
        env_factory=fake_env_factory(),
    )
    module = Module()
    trainer = pl.Trainer(
        max_epochs=2,
        callbacks=[callback],
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        default_root_dir=tmp_path,
        accelerator="cpu",
    )
    trainer.fit(module)
    assert (
        module.modes == [False] and module.training
    )  # ran once (epoch 2), in eval mode, train mode restored
    assert callback.last_metrics["rollout/success"] == 1.0
    assert callback.last_metrics["rollout/success/libero_spatial_object/task_1"] == 1.0
    assert trainer.callback_metrics["rollout/success/libero_spatial"] == 1.0


def test_callback_shards_by_rank(monkeypatch):
    from types import SimpleNamespace

    callback = LiberoRolloutCallback(
        selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0, 1], episodes_per_task=3),
        num_workers=0,
        env_factory=fake_env_factory(),
    )
    seen = {}

    def fake_run(keys, protocol, **kwargs):
        seen["keys"] = keys
        return []

    monkeypatch.setattr("clap_lightning.sim.workers.run_episodes", fake_run)
    monkeypatch.setattr(LiberoRolloutCallback, "_log", lambda *args: None)
    monkeypatch.setattr(Shards, "gather", lambda self, items: items)  # no process group: one rank's alone
    trainer = SimpleNamespace(sanity_checking=False, current_epoch=0, global_rank=1, world_size=2)
    module = SimpleNamespace(
        training=True, eval=lambda: None, train=lambda mode: None, as_policy=FakeChunkPolicy
    )
    callback.on_train_epoch_end(trainer, module)
    assert seen["keys"] == [("libero_goal", 0, 1), ("libero_goal", 1, 0), ("libero_goal", 1, 2)]
    callback = LiberoRolloutCallback(
        selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0], init_states="30:33"), num_workers=0
    )
    trainer.global_rank = 0
    callback.on_train_epoch_end(trainer, module)
    assert seen["keys"] == [("libero_goal", 0, 30), ("libero_goal", 0, 32)]
    with pytest.raises(ValueError, match=r"init states \[50\] are out of range for suite 'libero_goal'"):
        LiberoRolloutCallback(
            selection=EpisodeSelection(suites=["libero_goal"], init_states=[49, 50]), env_factory=_never_built
        )


def test_evaluate_on_chosen_init_states_keys_results_and_resume_on_them(tmp_path):
    output = tmp_path / "results.json"
    common = dict(
        num_workers=0, progress=False, output=str(output), env_factory=fake_env_factory(),
        policy_factory=FakeChunkPolicy,
    )  # fmt: skip
    data = evaluate(selection=EpisodeSelection(["libero_goal"], [0], init_states="31:33"), **common)
    # episode i is init state i: the fake goal depends on it (0.5 + 0.05 * (i % 5)), so the step counts do too
    assert [(e["episode"], e["steps"]) for e in data["episodes"]] == [(31, 10 + 11), (32, 10 + 12)]
    assert data["fingerprint"]["selection"]["init_states"] == [31, 32] and data["complete"]
    with pytest.raises(
        ValueError, match=r"init states \[31, 32\] that this run does not select \(init states 0..1\)"
    ):
        evaluate(
            selection=EpisodeSelection(["libero_goal"], [0], episodes_per_task=2), **common
        )  # 0 .. 1: not 31 .. 32
    # a selection holding the file's episodes resumes it
    data = evaluate(selection=EpisodeSelection(["libero_goal"], [0], init_states=[30, 31, 32]), **common)
    assert [e["episode"] for e in data["episodes"]] == [30, 31, 32] and data["overall"]["episodes"] == 3
    with pytest.raises(
        ValueError,
        match=r"init states \[50, 51\] are out of range for suite 'libero_goal' \(init states 0..49\)",
    ):
        evaluate(
            policy="expert",
            selection=EpisodeSelection(suites=["libero_goal"], init_states="48:52"),
            env_factory=_never_built,
        )
    with pytest.raises(ValueError, match="not both"):
        evaluate(
            policy="expert",
            selection=EpisodeSelection(suites=["libero_goal"], init_states=[1], episodes_per_task=2),
            env_factory=_never_built,
        )


def test_a_results_file_resumes_only_under_a_selection_naming_all_its_episodes(tmp_path):
    output = tmp_path / "results.json"
    common = dict(
        num_workers=0, progress=False, output=str(output), env_factory=fake_env_factory(),
        policy_factory=FakeChunkPolicy,
    )  # fmt: skip
    data = evaluate(
        selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0, 1], episodes_per_task=2), **common
    )
    assert data["fingerprint"]["selection"] == {
        "suites": ["libero_goal"],
        "task_ids": {"libero_goal": [0, 1]},
        "init_states": [0, 1],
        "episodes_per_task": 2,
    }
    written = output.read_text()
    file = re.escape(str(output))
    refused = [  # each selection misses episodes of the file; the error names the file and the key
        (dict(task_ids=[0], episodes_per_task=2), r"task ids \[1\] of libero_goal .* \(--task_ids \[0\]\)"),
        (dict(task_ids=[0, 1], episodes_per_task=1), r"init states \[1\] .* \(init states 0\)"),
    ]
    for selection, message in refused:
        with pytest.raises(ValueError, match=f"{file} holds episodes from {message}"):
            evaluate(selection=EpisodeSelection(["libero_goal"], **selection), **common)
        assert output.read_text() == written  # refused before anything is rewritten
    with pytest.raises(ValueError, match=r"suites \['libero_goal'\] .* \(--suites \['libero_spatial'\]\)"):
        evaluate(
            selection=EpisodeSelection(suites=["libero_spatial"], task_ids=[0, 1], episodes_per_task=2),
            **common,
        )
    # a selection naming every episode of the file resumes it: only task 2 runs, and the summary is the selection's
    data = evaluate(
        selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0, 1, 2], episodes_per_task=2), **common
    )
    assert [t["task_id"] for t in data["tasks"]] == [0, 1, 2] and data["overall"]["episodes"] == 6
    assert data["complete"] and data["fingerprint"]["selection"]["task_ids"] == {"libero_goal": [0, 1, 2]}
    assert data["episodes"][:4] == json.loads(written)["episodes"]  # the file's episodes, not run again
    # the same selection resumes with nothing to run
    assert (
        evaluate(
            selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0, 1, 2], episodes_per_task=2),
            **common,
        )["episodes"]
        == data["episodes"]
    )


def test_evaluate_refuses_a_checkpoint_trained_on_another_instruction_convention(tmp_path):
    from types import SimpleNamespace

    def trained_with(convention):
        def factory():
            policy = FakeChunkPolicy()
            policy.metadata = SimpleNamespace(instruction=convention, camera_size=None)
            return policy

        return factory

    common = dict(
        selection=EpisodeSelection(["libero_goal"], [0], episodes_per_task=1), num_workers=0, progress=False
    )
    with pytest.raises(
        ValueError,
        match="trained on instructions following the 'bddl' convention but the "
        "evaluation prompts with 'task_language'; pass --protocol.instruction bddl",
    ):
        evaluate(
            output=str(tmp_path / "a.json"),
            env_factory=fake_env_factory(),
            policy_factory=trained_with("bddl"),
            **common,
        )
    data = evaluate(
        output=str(tmp_path / "b.json"),
        protocol=RolloutProtocol(instruction="bddl"),
        env_factory=fake_env_factory(),
        policy_factory=trained_with("bddl"),
        **common,
    )
    fingerprint = data["fingerprint"]
    assert fingerprint["instruction"] == "bddl" and fingerprint["protocol"]["instruction"] == "bddl"
    assert fingerprint["frames"].startswith("upright") and "rotate_180" not in fingerprint["protocol"]
    with pytest.raises(ValueError, match="different protocol"):  # a file is resumed only under its convention
        evaluate(
            output=str(tmp_path / "b.json"),
            env_factory=fake_env_factory(),
            policy_factory=trained_with("task_language"),
            **common,
        )
    with pytest.raises(ValueError, match="protocol.instruction='BDDL' is not an instruction convention"):
        RolloutProtocol(instruction="BDDL")


def test_callback_prompts_with_the_training_datas_convention(monkeypatch):
    from types import SimpleNamespace

    policy = FakeChunkPolicy()
    policy.metadata = SimpleNamespace(instruction="bddl", camera_size=None)
    prompted = []

    def fake_run(keys, protocol, **kwargs):
        prompted.append(protocol.instruction)
        return []

    monkeypatch.setattr("clap_lightning.sim.workers.run_episodes", fake_run)
    monkeypatch.setattr(LiberoRolloutCallback, "_log", lambda *args: None)
    trainer = SimpleNamespace(sanity_checking=False, current_epoch=0, global_rank=0, world_size=1)
    module = SimpleNamespace(
        training=True, eval=lambda: None, train=lambda mode: None, as_policy=lambda: policy
    )
    selection = EpisodeSelection(["libero_goal"], [0], episodes_per_task=1)
    callback = LiberoRolloutCallback(selection, num_workers=0, env_factory=fake_env_factory())
    assert callback.protocol.instruction == "task_language"  # until a policy declares its convention
    callback.on_train_epoch_end(trainer, module)
    assert callback.protocol.instruction == "bddl" and prompted == ["bddl"]
    pinned = LiberoRolloutCallback(
        selection,
        num_workers=0,
        protocol=RolloutProtocol(instruction="task_language"),
        env_factory=fake_env_factory(),
    )
    with pytest.raises(ValueError, match="'bddl' convention"):
        pinned.on_train_epoch_end(trainer, module)


def test_checkpoint_metadata_records_instruction_tiling_and_state_and_reads_old_orientation_flags():
    from clap_lightning.actions import ActionStats
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.spec import DataMetadata
    from clap_lightning.template import ActionUnits

    metadata = DataMetadata(
        ActionStats((-1.0,) * 7, (1.0,) * 7),
        ActionUnits(),
        ImagePreprocessing(tiling="side_by_side"),
        instruction="task_language",
        state_stats=ActionStats((0.0,) * 8, (2.0,) * 8),
        state_bins=50,
    )
    saved = metadata.to_dict()
    assert saved["instruction"] == "task_language" and saved["image"]["tiling"] == "side_by_side"
    assert saved["state_stats"] == {"min": [0.0] * 8, "max": [2.0] * 8} and saved["state_bins"] == 50
    assert DataMetadata.from_dict(json.loads(json.dumps(saved))) == metadata
    # a checkpoint from before orientation moved into the sources: either flag meant upright model inputs
    for old_flag in (True, False):
        old = {**saved, "image": {**saved["image"], "rotate_180": old_flag}}
        old.pop("instruction")
        old.pop("state_stats")
        old.pop("state_bins")
        old["image"].pop("tiling")
        loaded = DataMetadata.from_dict(old)
        assert loaded.image == ImagePreprocessing() and loaded.instruction is None
        assert loaded.state_stats is None and loaded.state_bins is None


def test_evaluate_writes_the_success_chart_beside_the_results(tmp_path):
    from PIL import Image

    output = tmp_path / "run" / "results.json"
    evaluate(
        output=str(output),
        selection=EpisodeSelection(
            suites=["libero_goal", "libero_spatial_swap"], task_ids=[0, 1, 2], episodes_per_task=2
        ),
        num_workers=0,
        progress=False,
        env_factory=fake_env_factory(),
        policy_factory=FakeChunkPolicy,
    )
    chart = tmp_path / "run" / "results.png"
    with Image.open(chart) as image:
        assert image.format == "PNG" and image.size[0] == 990 and image.size[1] > 300  # 6 task rows


def test_evaluate_record_video_writes_one_captioned_mp4_per_episode(tmp_path):
    import cv2

    from clap_lightning.sim import video

    output = tmp_path / "results.json"
    data = evaluate(
        output=str(output),
        selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0], episodes_per_task=2),
        num_workers=0,
        progress=False,
        record_video=True,
        protocol=RolloutProtocol(camera_size=16),
        env_factory=fake_env_factory(),
        policy_factory=FakeChunkPolicy,
    )
    for record in data["episodes"]:
        path = tmp_path / "results_videos" / f"libero_goal_task0_ep{record['episode']}.mp4"
        assert record["video_path"] == str(path)
        capture = cv2.VideoCapture(str(path))
        frames = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        ok, frame = capture.read()
        capture.release()
        assert ok and frames == record["steps"] + 1  # the reset frame, then one per step
        scale = video.scale_for(2 * 16)
        assert (
            scale == 24 and frame.shape[1] == 2 * 16 * scale and frame.shape[0] > 16 * scale
        )  # caption panel
    assert "video" not in data["episodes"][0] and "notes" not in data["episodes"][0]


def test_video_captions_follow_the_query_that_chose_each_action():
    from clap_lightning.sim.rollout import EpisodeResult
    from clap_lightning.sim.video import _note_at

    notes = [
        {"step": 10, "chunk": [[0.1] * 7] * 8, "text": "a"},
        {"step": 18, "chunk": [[0.2] * 7] * 8, "text": "b"},
    ]
    assert _note_at(notes, 5) == (-1, None)  # a wait step
    assert _note_at(notes, 10)[0] == 0 and _note_at(notes, 17)[0] == 0 and _note_at(notes, 18)[0] == 1
    result = EpisodeResult(
        "libero_goal", 0, 0, True, 20, video=np.zeros((21, 16, 32, 3), np.uint8), notes=notes
    )
    from clap_lightning.sim.video import annotated_frames

    frames = annotated_frames(result)
    assert frames.shape[0] == 21 and frames[12, 16 * 24 :].any()  # captions drawn under the cameras
