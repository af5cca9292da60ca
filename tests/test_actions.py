import numpy as np
import pytest

from clap_lightning.actions import ActionOutOfRangeError, ActionStats, Discretizer


def test_discretize_matches_vla0_formula_and_round_trips_within_half_a_bin():
    stats = ActionStats((-1.0, 0.0), (1.0, 2.0))
    disc = Discretizer(stats)
    actions = np.array([[-1.0, 0.0], [1.0, 2.0], [0.0, 1.0], [0.0011, 0.5]])
    bins = disc.encode(actions)
    assert bins.tolist() == [[0, 0], [1000, 1000], [500, 500], [501, 250]]
    decoded = disc.decode(bins)
    np.testing.assert_allclose(decoded[:3], actions[:3], atol=1e-6)
    assert np.all(np.abs(decoded - actions) <= np.array([2.0, 2.0]) / 1000 / 2 + 1e-7)


def test_stats_from_actions_and_json_round_trip(tmp_path):
    actions = np.array([[0.0, -2.0, 1.0], [3.0, 2.0, 1.0]])
    stats = ActionStats.from_actions(actions)
    assert stats.min == (0.0, -2.0, 1.0) and stats.max == (3.0, 2.0, 1.0)
    stats.save(tmp_path / "s.json")
    assert ActionStats.load(tmp_path / "s.json") == stats
    # A constant dimension encodes to bin 0 and decodes back to its value.
    disc = Discretizer(stats)
    assert disc.encode(actions)[:, 2].tolist() == [0, 0]
    assert disc.decode(disc.encode(actions))[:, 2].tolist() == [1.0, 1.0]


def test_out_of_range_action_names_where_it_came_from():
    disc = Discretizer(ActionStats((-1.0,), (1.0,)))
    with pytest.raises(ActionOutOfRangeError, match=r"demo.hdf5:demo_3.*dim 0"):
        disc.encode(np.array([[1.5]]), where="demo.hdf5:demo_3")
    with pytest.raises(ValueError, match="NaN"):
        disc.encode(np.array([[np.nan]]), where="x")
