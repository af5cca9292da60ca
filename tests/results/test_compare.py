"""`evaluate --compare`: paired episodes, McNemar's exact test and the Agresti–Min interval, on results files
written by `evaluate` itself (fake env: episode i's goal is 0.5 + 0.05 (i mod 5), the robot moves 0.05 × a per step)."""

from __future__ import annotations

import json

import pytest

from clap_lightning.cli import main
from clap_lightning.commands.evaluate import evaluate
from clap_lightning.results.compare import compare_results, mcnemar_exact, paired_difference_interval
from clap_lightning.sim.protocol import EpisodeSelection, RolloutProtocol
from tests.sim.fake_env import FakeChunkPolicy, fake_env_factory


def _run(path, speed: float, episodes: int, max_steps: int, seed: int = 7) -> str:
    evaluate(
        output=str(path),
        selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0], episodes_per_task=episodes),
        protocol=RolloutProtocol(max_steps=max_steps, seed=seed),
        num_workers=0,
        progress=False,
        env_factory=fake_env_factory(),
        policy_factory=lambda: FakeChunkPolicy([speed, 0, 0, 0, 0, 0, -1]),
    )
    return str(path)


def test_exact_values():
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(6, 0) == pytest.approx(2 / 64)
    assert mcnemar_exact(1, 6) == pytest.approx(2 * (1 + 7) / 128)
    assert mcnemar_exact(3, 3) == 1.0
    # 6 of 10 pairs discordant for A, none for B: cells + 1/2, m = 12 -> 0.5 +- 1.96 * sqrt((7/12 - 1/4) / 12)
    low, high = paired_difference_interval(6, 0, 10)
    assert (low, high) == pytest.approx((0.5 - 1.96 / 6, 0.5 + 1.96 / 6))


def test_compare_pairs_episodes_of_two_evaluate_runs_and_flags_protocol_differences(tmp_path, capsys):
    # A (speed 1, 20 steps) solves all 10; B (speed 0.8, 14 steps: 0.56) only the goals 0.5 and 0.55
    a = _run(tmp_path / "a.json", 1.0, 10, 20)
    b = _run(tmp_path / "b.json", 0.8, 12, 14)
    comparison = compare_results(a, b)
    row = comparison["suites"]["libero_goal"]
    assert (row["pairs"], row["a_successes"], row["b_successes"], row["a_only"], row["b_only"]) == (
        10,
        10,
        4,
        6,
        0,
    )
    assert row["difference"] == pytest.approx(0.6) and row["mcnemar_p"] == pytest.approx(0.03125)
    assert row["difference_ci95"] == pytest.approx([0.5 - 1.96 / 6, 0.5 + 1.96 / 6], abs=1e-4)
    assert comparison["unpaired"] == {"a": 0, "b": 2}
    assert comparison["protocol_differences"] == ["protocol.max_steps", "step_limits.libero_goal"]
    assert compare_results(b, a)["overall"]["difference"] == pytest.approx(-0.6)

    main(["evaluate", "--compare", f"[{a}, {b}]"])
    out = capsys.readouterr().out
    assert "protocols differ in protocol.max_steps" in out and "McNemar" in out and "0.0312" in out
    assert "+60.0" in out and "[+17.3, +82.7]" in out and "without a partner" in out


def test_compare_names_the_bad_file(tmp_path):
    good = _run(tmp_path / "a.json", 1.0, 2, 20)
    with pytest.raises(FileNotFoundError, match="second results file .*missing.json"):
        compare_results(good, str(tmp_path / "missing.json"))
    (tmp_path / "bad.json").write_text(json.dumps({"episodes": [{"suite": "libero_goal"}]}))
    with pytest.raises(
        ValueError, match="bad.json' episode record 0 lacks \\['task_id', 'episode', 'success'\\]"
    ):
        compare_results(str(tmp_path / "bad.json"), good)
    with pytest.raises(ValueError, match="compare takes two results files"):
        evaluate(compare=[good])
    other = tmp_path / "other.json"
    evaluate(
        output=str(other),
        selection=EpisodeSelection(suites=["libero_spatial"], task_ids=[0], episodes_per_task=1),
        num_workers=0,
        progress=False,
        env_factory=fake_env_factory(),
        policy_factory=lambda: FakeChunkPolicy(),
    )
    with pytest.raises(ValueError, match="share no episode"):
        compare_results(good, str(other))
    # another seed places episode i's fixtures elsewhere: the same key, another episode
    reseeded = _run(tmp_path / "reseeded.json", 1.0, 2, 20, seed=8)
    with pytest.raises(
        ValueError, match=r"share no episode .*; libero_goal starts differently \(protocol.seed\)"
    ):
        compare_results(good, reseeded)
