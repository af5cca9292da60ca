"""Tests of the open-loop check: decoded chunks against a demo's recorded actions."""

from types import SimpleNamespace

import numpy as np
import pytest

from clap_lightning.data import LiberoHdf5Source
from clap_lightning.tools.open_loop import chunk_error, mean_chunk_error
from tests.inference_helpers import write_smooth_data


class _ShiftedReplay:
    """A policy that writes the recorded chunk of the frame it is shown plus a fixed offset per dimension."""

    horizon = 4

    def __init__(self, source, offset):
        self.source, self.offset, self.seen = source, np.asarray(offset), []
        self.metadata = SimpleNamespace(state_stats=None)
        self.frames = {}
        for e, info in enumerate(source.episodes()):
            for t in range(info.length):
                self.frames[source.frames(e, t)[0].tobytes()] = (e, t)

    def reset(self):
        pass

    def act(self, observation):
        e, t = self.frames[observation.agentview.tobytes()]
        self.seen.append((e, t))
        assert observation.state is None  # the policy's prompt carries no state
        return self.source.actions(e)[t : t + self.horizon] + self.offset


def test_chunk_error_is_the_mean_absolute_chunk_difference(tmp_path):
    source = LiberoHdf5Source([write_smooth_data(tmp_path, episodes=2, steps=12)])
    offset = [0.1, -0.2, 0.3, 0.5, 0.0, 0.0, 1.0]
    policy = _ShiftedReplay(source, offset)
    result = chunk_error(policy, source, [0, 1], stride=4)
    # steps 0, 4, 8 of each 12-step episode hold a whole 4-step chunk
    assert policy.seen == [(0, 0), (0, 4), (0, 8), (1, 0), (1, 4), (1, 8)]
    assert result["queries"] == 6
    assert result["mean"] == pytest.approx(0.2)  # positions: (0.1 + 0.2 + 0.3) / 3
    assert result["per_dim"] == pytest.approx(np.abs(offset))
    assert result["per_query"] == pytest.approx([0.2] * 6)
    assert chunk_error(policy, source, [1], stride=4, max_queries=2)["queries"] == 2


def test_chunk_error_names_a_bad_episode_and_stride(tmp_path):
    source = LiberoHdf5Source([write_smooth_data(tmp_path, episodes=1, steps=12)])
    policy = _ShiftedReplay(source, [0.0] * 7)
    with pytest.raises(ValueError, match="episode 3 is not in the source"):
        chunk_error(policy, source, [3])
    with pytest.raises(ValueError, match="stride must be >= 1"):
        chunk_error(policy, source, [0], stride=0)


def test_mean_chunk_error_compares_the_demos_time_indexed_mean(tmp_path):
    demos = LiberoHdf5Source([write_smooth_data(tmp_path / "a", episodes=2, steps=12)])
    source = LiberoHdf5Source([write_smooth_data(tmp_path / "b", episodes=1, steps=12)])
    a0, a1, target = demos.actions(0), demos.actions(1), source.actions(0)
    result = mean_chunk_error(demos, source, [0], horizon=4, stride=4)
    mean = (a0 + a1) / 2
    expected = [np.abs(mean[t : t + 4] - target[t : t + 4])[:, :3].mean() for t in (0, 4, 8)]
    assert result["queries"] == 3
    assert result["per_query"] == pytest.approx(expected)
    assert result["mean"] == pytest.approx(np.mean(expected))
    # a demo compared with itself alone: no error
    assert mean_chunk_error(source, source, [0], horizon=4, stride=2)["mean"] == pytest.approx(0.0)


def test_mean_chunk_error_names_an_instruction_no_demo_has(tmp_path):
    demos = LiberoHdf5Source([write_smooth_data(tmp_path / "a", episodes=1, steps=12)])
    other = LiberoHdf5Source(
        [write_smooth_data(tmp_path / "b", episodes=1, steps=12, instruction="stack it")]
    )
    with pytest.raises(ValueError, match="episode 0 .*'stack it'"):
        mean_chunk_error(demos, other, [0], horizon=4)
