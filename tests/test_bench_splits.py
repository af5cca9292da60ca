"""The learning benchmarks' splits (no simulator): disjoint train / validation / test init states, a choice that
never reads the test range, and a fresh run folder per call."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from bench_learning import choose, fresh_folder, splits  # noqa: E402


def test_ranges_are_parsed_checked_against_the_suite_and_disjoint():
    chosen = splits({"train": "10:30", "validation": "0:10", "test": [30, 31]}, ["libero_spatial"], 0)
    assert chosen == {"train": list(range(10, 30)), "validation": list(range(10)), "test": [30, 31]}
    with pytest.raises(ValueError, match=r"--train and --test share init states \[28, 29\]"):
        splits({"train": "10:30", "validation": "0:10", "test": "28:40"}, ["libero_spatial"], 0)
    with pytest.raises(
        ValueError,
        match=r"--test '45:55': init states \[50, .*out of range for suite 'libero_spatial' \(init states 0..49\)",
    ):
        splits({"test": "45:55"}, ["libero_spatial", "libero_spatial_swap"], 0)


def test_the_choice_reads_validation_alone_and_run_folders_are_fresh(tmp_path):
    def row(steps, successes, unseen=None):
        return {"steps": steps, "validation": {"successes": successes}, "unseen_chunk_l1": unseen}

    assert choose([row(3000, 4), row(6000, 3)])["steps"] == 3000
    assert choose([row(3000, 4, 0.05), row(6000, 4, 0.07)])["steps"] == 3000  # the lower unseen error
    assert choose([row(3000, 4), row(6000, 4)])["steps"] == 6000  # then the later checkpoint
    first, second = fresh_folder(tmp_path, "run_20"), fresh_folder(tmp_path, "run_20")
    assert first != second and first.is_dir() and second.is_dir() and not any(first.iterdir())


def test_the_two_layout_benchmark_refuses_bad_arguments_before_any_episode(tmp_path, monkeypatch):
    from bench_layouts import bench_layouts

    import clap_lightning.commands.evaluate as evaluate_command

    monkeypatch.setattr(evaluate_command, "evaluate", lambda **kwargs: pytest.fail("an episode ran"))
    out = str(tmp_path)
    with pytest.raises(
        ValueError, match="--suite 'libero_spatial_swap' must be a base suite with a LIBERO-PRO _swap"
    ):
        bench_layouts(suite="libero_spatial_swap", output=out)
    with pytest.raises(ValueError, match=r"--demos 21 must be 1 .. 20 \(the --train range '10:30'\)"):
        bench_layouts(demos=21, output=out)
    with pytest.raises(ValueError, match=r"--train and --validation share init states \[10\]"):
        bench_layouts(train="10:30", validation="0:11", output=out)
    with pytest.raises(ValueError, match="--steps"):
        bench_layouts(steps=[], output=out)
    with pytest.raises(FileNotFoundError, match="--resume '.*nowhere' is not a run folder of this benchmark"):
        bench_layouts(resume=str(tmp_path / "nowhere"), output=out)
