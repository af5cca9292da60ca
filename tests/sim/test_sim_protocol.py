"""The evaluation protocol against the standard sequential run in the real simulator: episode identity (any
order, any worker, resumed), the hard reset as the default, the instruction each task is prompted with."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.sim
pytest.importorskip("libero.libero")

from clap_lightning.commands.evaluate import evaluate  # noqa: E402
from clap_lightning.policy.interface import ChunkPolicy  # noqa: E402
from clap_lightning.sim import hard_reset as rebuild  # noqa: E402
from clap_lightning.sim.env import LiberoEnv  # noqa: E402
from clap_lightning.sim.protocol import (  # noqa: E402
    NUM_WAIT_STEPS,
    WAIT_ACTION,
    EpisodeSelection,
    RolloutProtocol,
)

torch.set_num_threads(1)
SIZE = 64


def _scene(robosuite_env) -> dict:
    """Object and fixture poses, joint state and an agentview render of the current state."""
    sim = robosuite_env.sim
    return {
        "body_pos": sim.model.body_pos.copy(),
        "body_quat": sim.model.body_quat.copy(),
        "qpos": sim.data.qpos.copy(),
        "qvel": sim.data.qvel.copy(),
        "frame": sim.render(camera_name="agentview", width=SIZE, height=SIZE).copy(),
    }


def _standard_sequential_run(suite: str, task_id: int, episodes: int) -> list[dict]:
    """The loop of the standard scripts: one env (LIBERO's hard reset), seeded once with 7, then for each episode
    reset, set init state i and 10 wait steps (cameras off, the scene is rendered once at the end)."""
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    bench = benchmark.get_benchmark_dict()[suite]()
    task, states = bench.get_task(task_id), bench.get_task_init_states(task_id)
    env = OffScreenRenderEnv(
        bddl_file_name=os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file),
        camera_heights=SIZE,
        camera_widths=SIZE,
        use_camera_obs=False,
    )
    try:
        env.seed(7)
        scenes = []
        for i in range(episodes):
            env.reset()
            env.set_init_state(states[i])
            for _ in range(NUM_WAIT_STEPS):
                env.step(WAIT_ACTION)
            scenes.append(_scene(env.env))
        return scenes
    finally:
        env.close()


def _episode_scene(env: LiberoEnv, episode: int) -> dict:
    env.reset(episode, render=False)
    for _ in range(NUM_WAIT_STEPS):
        env.step(WAIT_ACTION, render=False)
    return _scene(env.robosuite_env)


def _assert_same_scene(got: dict, want: dict, what: str) -> None:
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=f"{what}: {key} differs")


@pytest.mark.parametrize("suite, task_id", [("libero_goal", 0), ("libero_10", 2)])
def test_episode_i_matches_the_sequential_run_in_any_order(suite, task_id, monkeypatch):
    """The protocol's hard reset reproduces the standard run bit for bit, whichever episode runs first, though it
    compiles the scene once and keeps its render context (``sim.hard_reset``)."""
    reference = _standard_sequential_run(suite, task_id, 3)  # robosuite's own hard reset
    assert not np.array_equal(reference[2]["body_pos"], reference[0]["body_pos"])  # the stream moves fixtures
    hard = LiberoEnv(suite, task_id, RolloutProtocol(camera_size=SIZE, hard_reset=True))
    compiled = []
    monkeypatch.setattr(
        rebuild, "_compile", lambda xml, _compile=rebuild._compile: compiled.append(1) or _compile(xml)
    )
    try:
        context = id(hard.robosuite_env.sim._render_context_offscreen)  # no reference: close() frees it
        for episode in (2, 1, 0):  # last first, then backwards
            _assert_same_scene(
                _episode_scene(hard, episode), reference[episode], f"hard reset, episode {episode}"
            )
            # the scene compiled once per process, the render context carried over: the same scene and frames
            assert id(hard.robosuite_env.sim._render_context_offscreen) == context and not compiled
        assert hard.num_resets == 1
    finally:
        hard.close()
    fast = LiberoEnv(suite, task_id, RolloutProtocol(camera_size=SIZE, hard_reset=False))
    try:
        for episode in (2, 0, 2):
            _assert_same_scene(
                _episode_scene(fast, episode), reference[episode], f"fast reset, episode {episode}"
            )
    finally:
        fast.close()


def test_fast_reset_differs_from_the_hard_one_in_the_last_bits_on_libero_object():
    """Why the protocol defaults to the hard reset: same placements and first frames, but the contact solver's
    warm start carries over the fast reset, and the joint state drifts apart in its last bits."""
    hard = LiberoEnv("libero_object", 5, RolloutProtocol(camera_size=SIZE, hard_reset=True))
    fast = LiberoEnv("libero_object", 5, RolloutProtocol(camera_size=SIZE, hard_reset=False))
    try:
        a, b = _episode_scene(hard, 0), _episode_scene(fast, 0)
    finally:
        hard.close()
        fast.close()
    for key in ("body_pos", "body_quat", "frame"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    np.testing.assert_allclose(a["qpos"], b["qpos"], rtol=0, atol=1e-12)
    assert not np.array_equal(a["qpos"], b["qpos"]) or not np.array_equal(a["qvel"], b["qvel"]), (
        "the fast reset now matches bit for bit here: it could become the default again"
    )


def test_instruction_convention_of_the_env():
    from libero.libero import benchmark

    task = benchmark.get_benchmark_dict()["libero_spatial"]().get_task(0)
    env = LiberoEnv("libero_spatial", 0, RolloutProtocol(camera_size=SIZE, hard_reset=False))
    try:
        assert env.instruction == task.language and env.instruction != env.bddl_instruction
        assert env.instruction_convention == "task_language"
    finally:
        env.close()
    bddl = LiberoEnv(
        "libero_spatial", 0, RolloutProtocol(camera_size=SIZE, hard_reset=False, instruction="bddl")
    )
    try:
        assert bddl.instruction == " ".join(bddl.env.language_instruction.split())
    finally:
        bddl.close()


class FirstFramePolicy(ChunkPolicy):
    """Never moves; remembers each episode's first frame (one query per episode with max_steps=1)."""

    horizon = 8

    def __init__(self):
        self.frames = []

    def act(self, observations):
        self.frames.extend(o.agentview.copy() for o in observations)
        return np.tile(np.array(WAIT_ACTION), (len(observations), self.horizon, 1))


def _first_frames(tmp_path, name: str, episodes: int, num_workers: int, output=None) -> list[bytes]:
    policy = FirstFramePolicy()
    evaluate(
        policy_factory=lambda: policy,
        output=str(output or tmp_path / f"{name}.json"),
        selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0], episodes_per_task=episodes),
        num_workers=num_workers,
        # the fast reset: the same placements and first frames as the hard one (tested above), and cheaper
        protocol=RolloutProtocol(max_steps=1, camera_size=SIZE, hard_reset=False),
        progress=False,
    )
    return sorted(frame.tobytes() for frame in policy.frames)


def test_workers_and_resumed_runs_give_each_episode_its_sequential_scene(tmp_path):
    sequential = _first_frames(tmp_path, "sequential", 4, num_workers=0)
    assert len(set(sequential)) == 4
    assert _first_frames(tmp_path, "workers", 4, num_workers=2) == sequential
    resumed = tmp_path / "resumed.json"
    first = _first_frames(tmp_path, "resumed", 2, num_workers=0, output=resumed)
    rest = _first_frames(
        tmp_path, "resumed", 4, num_workers=0, output=resumed
    )  # episodes 2, 3 on a fresh env
    assert sorted(first + rest) == sequential
