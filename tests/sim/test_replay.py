"""The blind replay baseline: the demos' step-wise mean, executed open-loop through `evaluate`."""

from pathlib import Path

import numpy as np
import pytest

from clap_lightning.commands.evaluate import evaluate
from clap_lightning.data.source import EpisodeInfo, EpisodeSource
from clap_lightning.sim.protocol import EpisodeSelection, RolloutProtocol
from clap_lightning.sim.replay import ReplayFactory, mean_action_sequences
from clap_lightning.template import ActionUnits
from tests.sim.fake_env import fake_env_factory

FAKE = "fake instruction for libero_goal task 0"


class ActionsOnly(EpisodeSource):
    def __init__(self, episodes: list[tuple[str, np.ndarray]]) -> None:
        self.data, self.units = episodes, ActionUnits()

    def episodes(self) -> list[EpisodeInfo]:
        return [EpisodeInfo(f"mem:{i}", len(a), text) for i, (text, a) in enumerate(self.data)]

    def actions(self, episode: int) -> np.ndarray:
        return self.data[episode][1]

    def frames(self, episode: int, step: int):
        raise AssertionError("the replay baseline sees no frame")


def _actions(rows: list[list[float]]) -> np.ndarray:
    return np.array(rows, dtype=np.float32)


def test_mean_pads_with_the_last_action_and_snaps_the_gripper():
    short = _actions([[0.2, 0, 0, 0, 0, 0, -1], [0.4, 0, 0, 0, 0, 0, 1]])
    long = _actions([[0.4, 0, 0, 0, 0, 0, -1], [0.0, 0, 0, 0, 0, 0, -1], [1.0, 0, 0, 0, 0, 0, 1]])
    other = _actions([[-0.5, 0, 0, 0, 0, 0, 1]])
    means = mean_action_sequences(ActionsOnly([("a", short), ("a", long), ("b", other)]))
    assert sorted(means) == ["a", "b"]
    # step 2: the short demo holds its last action (0.4, close): mean x 0.7, gripper +1
    np.testing.assert_allclose(means["a"][:, 0], [0.3, 0.2, 0.7], atol=1e-6)
    # step 1: one demo closes, one stays open: the mean 0 snaps to open
    assert means["a"][:, 6].tolist() == [-1.0, -1.0, 1.0]
    np.testing.assert_allclose(means["b"], other, atol=1e-6)


def test_bad_demos_name_the_culprit():
    with pytest.raises(ValueError, match="no episode"):
        mean_action_sequences(ActionsOnly([]))
    with pytest.raises(ValueError, match=r"mem:0 has actions of shape \(3, 6\)"):
        mean_action_sequences(ActionsOnly([("a", np.zeros((3, 6), np.float32))]))
    with pytest.raises(ValueError, match="needs --demos"):
        evaluate(
            policy="replay",
            selection=EpisodeSelection(suites=["libero_goal"]),
            env_factory=fake_env_factory(),
            progress=False,
        )
    with pytest.raises(ValueError, match="--demos is read by --policy replay only; got --policy expert"):
        evaluate(
            policy="expert",
            demos=["d.hdf5"],
            selection=EpisodeSelection(suites=["libero_goal"]),
            env_factory=fake_env_factory(),
        )


def test_replay_runs_through_evaluate(tmp_path, libero_file):
    # the fake env moves 0.05 per unit of action x and succeeds at 0.5 + 0.05 (episode % 5)
    forward = _actions([[1.0, 0, 0, 0, 0, 0, -1]] * 4 + [[0.5, 0, 0, 0, 0, 0, -1]])
    common = dict(
        policy="replay", selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0], episodes_per_task=3), num_workers=0,
        protocol=RolloutProtocol(num_wait_steps=2), env_factory=fake_env_factory(), progress=False,
    )  # fmt: skip
    data = evaluate(output=str(tmp_path / "ok.json"), policy_factory=ReplayFactory({FAKE: forward}), **common)
    # 4 steps reach 0.2; the held 0.5 adds 0.025 per step: 0.5 at 16 steps, 0.55 at 18, 0.6 at 20 (+ 2 waits)
    assert [e["success"] for e in data["episodes"]] == [True, True, True]
    assert [e["steps"] for e in data["episodes"]] == [18, 20, 22]
    # demos read from a LIBERO-format file, replayed in a simulator worker process (the factory is pickled there)
    common["num_workers"] = 1
    data = evaluate(output=str(tmp_path / "bad.json"), demos=[libero_file], **common)
    assert data["policy"]["demos"] == [str(Path(libero_file).resolve())]
    assert not any(e["success"] for e in data["episodes"])
    assert "the demos' instructions: put the black bowl on the plate" in data["episodes"][0]["error"]
    assert (
        "no demo has the instruction 'fake instruction for libero_goal task 0'"
        in data["episodes"][0]["error"]
    )
