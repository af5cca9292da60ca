"""evaluate across processes: 2 CPU ranks (gloo) run their shards and rank 0 merges one resumable file; the rollout
callback shards and gathers by rank the same way."""

from __future__ import annotations

import json
import multiprocessing as mp
import socket

import pytest

from clap_lightning.commands.evaluate import evaluate
from clap_lightning.sim.protocol import EpisodeSelection
from clap_lightning.sim.shards import Shards
from tests.sim.fake_env import FakeChunkPolicy, fake_env_factory

COMMON = dict(num_workers=0, progress=False)


def _selection(episodes: int) -> EpisodeSelection:
    return EpisodeSelection(["libero_goal"], [0, 1], episodes_per_task=episodes)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _counting_env_factory(seen: list):
    """The fake env factory, noting every (task, episode) this process resets to."""
    base = fake_env_factory()

    def build(suite, task_id, protocol):
        env = base(suite, task_id, protocol)
        reset = env.reset

        def counted(episode, *args, **kwargs):
            seen.append((task_id, episode))
            return reset(episode, *args, **kwargs)

        env.reset = counted
        return env

    return build


def _rank(rank: int, world: int, port: int, output: str, episodes: int, queue) -> None:
    import os

    os.environ.update(
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    seen: list = []
    data = evaluate(
        output=output,
        selection=_selection(episodes),
        env_factory=_counting_env_factory(seen),
        policy_factory=FakeChunkPolicy,
        **COMMON,
    )
    queue.put((rank, sorted(seen), len(data["episodes"]), data["complete"]))


def _run_ranks(world: int, output: str, episodes: int) -> list:
    context = mp.get_context("spawn")
    queue = context.Queue()
    port = _free_port()
    processes = [
        context.Process(target=_rank, args=(r, world, port, output, episodes, queue)) for r in range(world)
    ]
    for p in processes:
        p.start()
    for p in processes:
        p.join(timeout=240)
        assert p.exitcode == 0, f"rank exited with {p.exitcode}"
    return sorted(queue.get(timeout=5) for _ in processes)


def test_two_ranks_shard_the_episodes_and_merge_one_file_that_resumes(tmp_path):
    alone = evaluate(output=str(tmp_path / "alone.json"), selection=_selection(3), env_factory=fake_env_factory(),
                     policy_factory=FakeChunkPolicy, **COMMON)  # fmt: skip
    output = tmp_path / "shared.json"
    # rank r runs episodes r, r + 2, ... of the selection (task 0: 0, 1, 2; task 1: 0, 1, 2)
    assert _run_ranks(2, str(output), 3) == [
        (0, [(0, 0), (0, 2), (1, 1)], 6, True),
        (1, [(0, 1), (1, 0), (1, 2)], 6, True),
    ]
    merged = json.loads(output.read_text())
    assert not list(tmp_path.glob("shared.part*.json"))  # merged and removed
    key = lambda e: (e["suite"], e["task_id"], e["episode"])  # noqa: E731
    assert [key(e) for e in merged["episodes"]] == [key(e) for e in alone["episodes"]]
    assert [(e["success"], e["steps"]) for e in merged["episodes"]] == [
        (e["success"], e["steps"]) for e in alone["episodes"]
    ]
    assert merged["suites"] == alone["suites"] and merged["fingerprint"] == alone["fingerprint"]
    # resume with one more episode per task, on 2 ranks: only the new ones run, the file grows
    # rank 0's new shard (episodes 0, 2 of each task) is done; rank 1 runs the two new episodes
    assert _run_ranks(2, str(output), 4) == [(0, [], 8, True), (1, [(0, 3), (1, 3)], 8, True)]
    assert len(json.loads(output.read_text())["episodes"]) == 8


def test_a_part_file_left_by_an_interrupted_run_is_merged_on_resume(tmp_path):
    output = tmp_path / "results.json"
    # an interrupted 3-rank run left rank 2's part file: its episodes are kept, not run again
    evaluate(output=str(Shards(2, 3).part_path(output)), selection=_selection(1), env_factory=fake_env_factory(),
             policy_factory=FakeChunkPolicy, **COMMON)  # fmt: skip
    assert _run_ranks(2, str(output), 2) == [(0, [], 4, True), (1, [(0, 1), (1, 1)], 4, True)]
    assert not list(tmp_path.glob("results.part*.json"))


def _callback_rank(rank: int, world: int, port: int, queue) -> None:
    """The rollout callback on rank ``rank`` of a process group the test sets up, as a DDP trainer has one."""
    from types import SimpleNamespace

    import torch.distributed as dist

    from callbacks import LiberoRolloutCallback

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    seen: list = []
    callback = LiberoRolloutCallback(
        EpisodeSelection(["libero_goal"], [0, 1], episodes_per_task=3),
        num_workers=0,
        env_factory=_counting_env_factory(seen),
    )
    logged = []
    callback._log = lambda trainer, module, records: logged.append(sorted(r["episode"] for r in records))
    trainer = SimpleNamespace(sanity_checking=False, current_epoch=0, global_rank=rank, world_size=world)
    module = SimpleNamespace(
        training=True, eval=lambda: None, train=lambda mode: None, as_policy=FakeChunkPolicy
    )
    callback.on_train_epoch_end(trainer, module)
    dist.destroy_process_group()
    queue.put((rank, sorted(seen), logged))


def test_the_rollout_callback_shards_and_gathers_by_rank_as_evaluate_does():
    context = mp.get_context("spawn")
    queue, port = context.Queue(), _free_port()
    processes = [context.Process(target=_callback_rank, args=(r, 2, port, queue)) for r in range(2)]
    for p in processes:
        p.start()
    for p in processes:
        p.join(timeout=240)
        assert p.exitcode == 0, f"rank exited with {p.exitcode}"
    # each rank ran its shard (evaluate's: episodes r, r + 2, ...) and logged the records of all 6 episodes
    assert sorted(queue.get(timeout=5) for _ in processes) == [
        (0, [(0, 0), (0, 2), (1, 1)], [[0, 0, 1, 1, 2, 2]]),
        (1, [(0, 1), (1, 0), (1, 2)], [[0, 0, 1, 1, 2, 2]]),
    ]


def test_ranks_come_from_torchrun_or_srun_variables(monkeypatch):
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "SLURM_PROCID", "SLURM_STEP_NUM_TASKS", "SLURM_LOCALID"):
        monkeypatch.delenv(name, raising=False)
    assert Shards.from_environment() == Shards(0, 1, 0)
    monkeypatch.setenv("SLURM_PROCID", "0")  # a batch script's own shell: one process
    assert not Shards.from_environment().distributed
    monkeypatch.setenv("SLURM_PROCID", "3")
    monkeypatch.setenv("SLURM_STEP_NUM_TASKS", "4")
    monkeypatch.setenv("SLURM_LOCALID", "1")
    assert Shards.from_environment() == Shards(3, 4, 1)
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert Shards.from_environment() == Shards(1, 2, 0)


def test_a_rank_without_a_rendezvous_address_is_refused(monkeypatch, tmp_path):
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    monkeypatch.delenv("MASTER_PORT", raising=False)
    with pytest.raises(RuntimeError, match="MASTER_ADDR and MASTER_PORT is not set"):
        evaluate(output=str(tmp_path / "x.json"), selection=_selection(1), env_factory=fake_env_factory(),
                 policy_factory=FakeChunkPolicy, **COMMON)  # fmt: skip
