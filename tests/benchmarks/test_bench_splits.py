"""The learning benchmarks' splits (no simulator): disjoint train / validation / test init states, a choice that
never reads the test range, and a fresh run folder per call."""

from __future__ import annotations

import pytest

from benchmarks.bench_learning import choose, fresh_folder, splits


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
    import clap_lightning.commands.evaluate as evaluate_command
    from benchmarks.bench_layouts import bench_layouts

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
    run = tmp_path / "run_20-trained"  # a try trained with another recipe: resumed only with its own
    (run / "checkpoints").mkdir(parents=True)
    (run / "results.json").write_text('{"recipe": ["--data.batch_size=8"]}')
    with pytest.raises(
        ValueError, match=r"--recipe \['--trainer.max_steps=9'\] is not the recipe \['--data.batch_size=8'\]"
    ):
        bench_layouts(resume=str(run), recipe=["--trainer.max_steps=9"], output=out)
    with pytest.raises(ValueError, match=r"--recipe \[\] is not the recipe"):
        bench_layouts(resume=str(run), output=out)


def test_an_interrupted_benchmark_training_resumes_from_last_ckpt_to_the_same_weights(tmp_path):
    """The benchmarks' training writes ``last.ckpt`` every ``last_every`` steps; a call cut off after it continues
    from there (not from step 0) and ends with the weights an uninterrupted run ends with."""
    import json

    import torch

    from benchmarks.bench_learning import fit
    from tests.conftest import random_episode, write_libero_hdf5

    demo = tmp_path / "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5"
    write_libero_hdf5(demo, [random_episode(12, s) for s in range(2)])
    data_args = [
        "--data.source=clap_lightning.data.LiberoHdf5Source",
        f"--data.source.init_args.files={json.dumps([str(demo)])}",
        "--model.backbone.init_args.size=micro",
        "--data.image.image_size=32",
    ]

    def checkpoint(run, name):
        return torch.load(run / "checkpoints" / name, map_location="cpu", weights_only=False)

    cut = tmp_path / "cut"
    with pytest.raises(RuntimeError, match=r"saved no checkpoint at steps \[8\]"):  # stopped at step 5
        fit(cut, [4, 8], data_args, extra_args=["--trainer.max_steps=5"], last_every=2)
    assert checkpoint(cut, "last.ckpt")["global_step"] == 4
    first = (cut / "checkpoints" / "step=4.ckpt").stat().st_mtime_ns
    fit(cut, [4, 8], data_args, last_every=2)
    assert (cut / "checkpoints" / "step=4.ckpt").stat().st_mtime_ns == first  # not trained again from 0
    whole = tmp_path / "whole"
    fit(whole, [4, 8], data_args, last_every=2)
    resumed, straight = checkpoint(cut, "step=8.ckpt"), checkpoint(whole, "step=8.ckpt")
    assert resumed["global_step"] == straight["global_step"] == 8
    ended = json.loads((whole / "fit_metrics.json").read_text())  # how well the run fitted, at its end
    assert ended["global_step"] == 8 and 0 <= ended["train/action_token_acc"] <= 1 and ended["train/loss"] > 0
    for key, value in straight["state_dict"].items():
        torch.testing.assert_close(resumed["state_dict"][key], value, msg=key)


def test_blind_replays_are_shared_only_by_calls_on_the_same_demos_episodes_and_protocol():
    from benchmarks.bench_layouts import blind_key

    recording = {"suite": "libero_spatial", "init_states": [10, 11], "camera_size": 128}
    key = blind_key([0, 1], 128, None, [recording])
    assert key == blind_key([0, 1], 128, None, [dict(reversed(recording.items()))])  # the same demos
    rerecorded = {**recording, "init_states": [12, 13]}  # the same folder, demos from other init states
    assert (
        len(
            {
                key,
                blind_key([0, 1], 128, None, [rerecorded]),
                blind_key([0, 2], 128, None, [recording]),
                blind_key([0, 1], 64, None, [recording]),
                blind_key([0, 1], 128, 30, [recording]),
            }
        )
        == 5
    )
