"""LIBERO HDF5 reading, chunking, statistics and the shared image preprocessing."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch

from clap_lightning.actions import ActionFormat
from clap_lightning.data import ActionChunkDataModule, LiberoHdf5Source
from clap_lightning.data.dataset import chunk_at
from clap_lightning.observation import ImagePreprocessing
from clap_lightning.sim.instruction import task_language
from tests.conftest import random_episode, write_libero_hdf5


def test_instruction_conventions_task_language_by_default_or_problem_info(tmp_path, libero_file):
    # task_language: LIBERO's task.language, from the task's BDDL file name, else the file's own name
    source = LiberoHdf5Source([libero_file])
    assert source.instruction_convention == "task_language"
    assert [e.instruction for e in source.episodes()] == ["put the black bowl on the plate"] * 3
    named = write_libero_hdf5(
        tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5",
        [random_episode(3, 0)],
        instruction="Turn the  stove on",
    )
    assert LiberoHdf5Source([named]).episodes()[0].instruction == "turn on the stove"
    assert LiberoHdf5Source([named], instruction="bddl").episodes()[0].instruction == "Turn the stove on"
    with h5py.File(named, "a") as f:  # LIBERO's files (and the recorder's) name the BDDL file they came from
        f["data"].attrs["bddl_file_name"] = (
            "bddl_files/libero_spatial/pick_up_the_black_bowl_on_the_plate.bddl"
        )
    assert LiberoHdf5Source([named]).episodes()[0].instruction == "pick up the black bowl on the plate"
    with h5py.File(
        named, "a"
    ) as f:  # LIBERO-PRO suites that perturb the instruction: only the BDDL text is right
        f["data"].attrs["bddl_file_name"] = "bddl_files/libero_goal_lan/KITCHEN_SCENE3_turn_on_the_stove.bddl"
    assert LiberoHdf5Source([named]).episodes()[0].instruction == "Turn the stove on"
    bare = write_libero_hdf5(
        tmp_path / "LIVING_ROOM_SCENE2_pick_up_the_ketchup_demo.hdf5",
        [random_episode(3, 0)],
        problem_info=False,
    )
    assert LiberoHdf5Source([bare], instruction="bddl").episodes()[0].instruction == "pick up the ketchup"
    assert task_language("KITCHEN_SCENE10_turn_on_the_stove_demo.hdf5") == "turn on the stove"
    with pytest.raises(
        ValueError, match="LiberoHdf5Source.instruction='problem' is not an instruction convention"
    ):
        LiberoHdf5Source([bare], instruction="problem")


def test_task_language_rule_matches_libero_names():
    from clap_lightning.sim.instruction import task_instruction, task_language

    assert task_language("KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet.bddl") == (
        "close the top drawer of the cabinet"
    )
    assert task_language(
        "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"
    ) == ("put both the alphabet soup and the tomato sauce in the basket")
    assert (
        task_language("pick_up_the_black_bowl_on_the_plate_demo.hdf5")
        == "pick up the black bowl on the plate"
    )
    bddl = "Pick the akita black bowl on the plate"
    for suite, expected in [
        ("libero_spatial", "pick up the black bowl on the plate"),
        ("libero_spatial_swap", "pick up the black bowl on the plate"),
        ("libero_spatial_object", "pick up the black bowl on the plate"),
        ("libero_spatial_lan", bddl),
        ("libero_10_task", bddl),
        (None, "pick up the black bowl on the plate"),
    ]:
        assert task_instruction(suite, "pick_up_the_black_bowl_on_the_plate.bddl", bddl) == expected, suite
    assert task_instruction("libero_spatial", "x.bddl", bddl, "bddl") == bddl


def test_hdf5_frames_come_out_upright(tmp_path):
    """LIBERO's files store OpenGL (upside-down) frames; the reader rotates them, an ``opencv`` file is read as is."""
    path = write_libero_hdf5(tmp_path / "KITCHEN_SCENE1_x_demo.hdf5", [random_episode(2, 0)], size=8)
    with h5py.File(path, "r") as f:
        stored = f["data/demo_0/obs/agentview_rgb"][1], f["data/demo_0/obs/eye_in_hand_rgb"][1]
    agentview, wrist = LiberoHdf5Source([path]).frames(0, 1)
    np.testing.assert_array_equal(agentview, stored[0][::-1, ::-1])
    np.testing.assert_array_equal(wrist, stored[1][::-1, ::-1])
    with h5py.File(path, "a") as f:
        f["data"].attrs["macros_image_convention"] = "opencv"
    np.testing.assert_array_equal(LiberoHdf5Source([path]).frames(0, 1)[0], stored[0])


def test_chunks_pad_the_episode_end_with_its_last_action():
    actions = np.arange(10 * 7, dtype=np.float32).reshape(10, 7)
    np.testing.assert_array_equal(chunk_at(actions, 0, 8), actions[:8])
    end = chunk_at(actions, 7, 8)
    np.testing.assert_array_equal(end[:3], actions[7:])
    np.testing.assert_array_equal(end[3:], np.repeat(actions[-1:], 5, axis=0))


def test_datamodule_splits_stats_cache_and_samples(libero_file, tmp_path):
    dm = ActionChunkDataModule(LiberoHdf5Source([libero_file]), val_episodes=1, batch_size=2, num_workers=0)
    dm.setup("fit")
    train, val = dm.splits()
    assert train == [0, 1] and val == [2]
    stats = dm.action_stats()
    all_actions = np.concatenate([random_episode(12, seed=s) for s in range(3)])
    np.testing.assert_allclose(stats.min, all_actions.min(0), rtol=1e-6)
    np.testing.assert_allclose(stats.max, all_actions.max(0), rtol=1e-6)
    cache = json.loads((tmp_path / "action_stats.json").read_text())
    assert cache["min"] == list(stats.min)
    sample = dm.dataset(True, ActionFormat())[5]
    assert sample["image"].shape == (3, 224, 224) and sample["image"].dtype == torch.uint8
    assert sample["actions"].shape == (8, 7) and sample["name"].endswith("demo_0:5")
    # A second datamodule reads the cache (same fingerprint) instead of recomputing.
    cache_path = tmp_path / "action_stats.json"
    cached = json.loads(cache_path.read_text())
    cached["min"][0] = -5.0
    cache_path.write_text(json.dumps(cached))
    assert ActionChunkDataModule(LiberoHdf5Source([libero_file])).action_stats().min[0] == -5.0
    # the chunk length is the representation's: alone, the datamodule cuts chunks for the format it is given
    alone = ActionChunkDataModule(LiberoHdf5Source([libero_file]))
    assert alone.dataset(True, ActionFormat(horizon=3))[5]["actions"].shape == (3, 7)
    with pytest.raises(ValueError, match="the action format .* is the model's representation's"):
        alone.dataset(train=True)


def test_val_per_task_holds_out_the_last_episodes_of_every_task(tmp_path):
    """Two tasks (files) of 3 and 4 episodes: the last 2 of each validate, the rest trains."""
    spatial = write_libero_hdf5(
        tmp_path / "KITCHEN_SCENE1_put_the_bowl_demo.hdf5", [random_episode(9, s) for s in range(3)]
    )
    goal = write_libero_hdf5(
        tmp_path / "KITCHEN_SCENE2_open_the_drawer_demo.hdf5", [random_episode(9, s) for s in range(4)]
    )
    source = LiberoHdf5Source([spatial, goal])
    assert [e.instruction for e in source.episodes()] == ["put the bowl"] * 3 + ["open the drawer"] * 4
    data = ActionChunkDataModule(source, val_episodes=2, val_per_task=True)
    assert data.splits() == ([0, 3, 4], [1, 2, 5, 6])
    assert ActionChunkDataModule(source, val_episodes=2).splits() == ([0, 1, 2, 3, 4], [5, 6])
    with pytest.raises(
        ValueError,
        match="data.val_episodes=3 with data.val_per_task leaves no training episode of the task 'put the bowl' \\(it has 3",
    ):
        ActionChunkDataModule(source, val_episodes=3, val_per_task=True).splits()


def test_missing_file_and_folder_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.hdf5"):
        LiberoHdf5Source([str(tmp_path / "nope.hdf5")]).episodes()
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no"):
        LiberoHdf5Source([str(tmp_path / "empty")]).episodes()


def test_file_without_expected_keys_is_named(tmp_path):
    path = tmp_path / "bad.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("data/demo_0")["actions"] = np.zeros((3, 7), np.float32)
    with pytest.raises(ValueError, match=r"bad.hdf5:demo_0: missing dataset 'obs/agentview_rgb'"):
        LiberoHdf5Source([str(path)]).episodes()
    with h5py.File(tmp_path / "nodata.hdf5", "w") as f:
        f.create_group("other")
    with pytest.raises(ValueError, match="no 'data' group"):
        LiberoHdf5Source([str(tmp_path / "nodata.hdf5")]).episodes()


def test_nan_actions_name_file_episode_and_step(tmp_path):
    actions = random_episode(5, 0)
    actions[3, 2] = np.nan
    path = write_libero_hdf5(tmp_path / "nan_demo.hdf5", [random_episode(4, 1), actions])
    with pytest.raises(
        ValueError, match=r"nan_demo.hdf5:demo_1: actions contain NaN or inf \(first at step 3\)"
    ):
        LiberoHdf5Source([path]).episodes()


def test_statistics_cover_a_separate_validation_source(tmp_path, libero_file):
    """Validation chunks are encoded with the same bins, so the statistics span them too (else a held-out demo
    that moves a little further than the training ones stops the run at its first validation)."""
    wide = random_episode(12, seed=9) * 1.1  # beyond the training episodes' range
    (tmp_path / "val").mkdir()
    val_file = write_libero_hdf5(
        tmp_path / "val" / "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5", [wide]
    )
    dm = ActionChunkDataModule(
        LiberoHdf5Source([libero_file]),
        val_source=LiberoHdf5Source([val_file]),
        batch_size=2,
        num_workers=0,
    )
    train = np.concatenate([random_episode(12, seed=s) for s in range(3)])
    np.testing.assert_allclose(dm.action_stats().min, np.minimum(train.min(0), wide.min(0)), rtol=1e-6)
    np.testing.assert_allclose(dm.action_stats().max, np.maximum(train.max(0), wide.max(0)), rtol=1e-6)


def test_stats_file_and_out_of_range_validation_data(tmp_path, libero_file):
    stats_file = tmp_path / "stats.json"
    stats_file.write_text(json.dumps({"min": [-0.1] * 7, "max": [0.1] * 7}))
    dm = ActionChunkDataModule(LiberoHdf5Source([libero_file]), stats_file=str(stats_file))
    assert dm.action_stats().max == (0.1,) * 7
    with pytest.raises(FileNotFoundError, match="data.stats_file"):
        ActionChunkDataModule(
            LiberoHdf5Source([libero_file]), stats_file=str(tmp_path / "missing.json")
        ).action_stats()


def test_preprocessing_crops_and_tiles_both_cameras_without_flipping():
    prep = ImagePreprocessing(image_size=8, crop_scale=1.0, brightness=0, contrast=0, saturation=0, hue=0)
    agent = np.zeros((1, 8, 8, 3), np.uint8)
    agent[0, 0, 0] = 255  # top-left pixel stays top-left: orientation is the source's business
    wrist = np.full((1, 8, 8, 3), 100, np.uint8)
    out = prep.batch(agent, wrist, train=False)[0]
    assert out.shape == (3, 8, 8)
    left, right = out[:, :, :4], out[:, :, 4:]
    assert left[:, 0, 0].float().mean() > 0 and left[:, -1, -1].sum() == 0
    assert (right == 100).all()
    # Evaluation preprocessing is deterministic; training augmentation is not.
    frames = np.random.default_rng(0).integers(0, 255, (2, 64, 64, 3), dtype=np.uint8)
    prep = ImagePreprocessing()
    assert torch.equal(prep.batch(frames, frames), prep.batch(frames, frames))
    torch.manual_seed(0)
    assert not torch.equal(prep.batch(frames, frames, train=True), prep.batch(frames, frames, train=True))
    with pytest.raises(ValueError, match="uint8"):
        prep.batch(frames.astype(np.float32), frames)


def test_pixel_noise_has_its_std_in_training_only():
    frames = np.full((4, 32, 32, 3), 128, np.uint8)
    off = {"image_size": 32, "crop_scale": 1.0, "brightness": 0, "contrast": 0, "saturation": 0, "hue": 0}
    prep = ImagePreprocessing(**off, noise=4.0)
    torch.manual_seed(0)
    noisy = prep.batch(frames, frames, train=True).float()
    assert abs((noisy - 128).std().item() - 4.0) < 0.2 and abs((noisy - 128).mean().item()) < 0.2
    assert (prep.batch(frames, frames) == 128).all()
    with pytest.raises(ValueError, match="noise must be a pixel-level std"):
        ImagePreprocessing(noise=-1.0)


def test_side_by_side_tiling_keeps_two_square_crops():
    """VLA-0's tiling: each camera's crop at image_size × image_size, next to each other."""
    frames = np.random.default_rng(0).integers(0, 255, (1, 64, 64, 3), dtype=np.uint8)
    wrist = np.zeros_like(frames)
    for backend in ("torch", "kornia"):
        prep = ImagePreprocessing(image_size=32, tiling="side_by_side", backend=backend)
        side = prep.batch(frames, wrist)[0]
        squashed = ImagePreprocessing(image_size=32, backend=backend).batch(frames, wrist)[0]
        assert side.shape == (3, 32, 64) and squashed.shape == (3, 32, 32)
        camera = prep._camera_torch if backend == "torch" else prep._camera
        single = camera(frames, train=False)
        assert torch.equal(side[:, :, :32], (single[0].clamp(0, 1) * 255).round().to(torch.uint8))
        assert (side[:, :, 32:] == 0).all()
    with pytest.raises(ValueError, match="tiling='stacked' is not one of squashed_halves, side_by_side"):
        ImagePreprocessing(tiling="stacked")


def test_torch_backend_crops_resizes_and_jitters_like_kornia_but_is_its_own_option(monkeypatch):
    frames = np.random.default_rng(0).integers(0, 255, (3, 64, 64, 3), dtype=np.uint8)
    wrist = np.random.default_rng(1).integers(0, 255, (3, 64, 64, 3), dtype=np.uint8)
    fast, kornia = ImagePreprocessing(image_size=32), ImagePreprocessing(image_size=32, backend="kornia")
    assert fast.backend == "torch"  # the default of new checkpoints
    # evaluation: the centred crop is the centre slice, then an antialiased bilinear resize
    out = fast.batch(frames, wrist)
    assert out.shape == (3, 3, 32, 32) and torch.equal(out, fast.batch(frames, wrist))
    centre = torch.from_numpy(frames[:, 4:60, 4:60]).permute(0, 3, 1, 2).float() / 255
    expected = torch.nn.functional.interpolate(centre, size=(32, 16), mode="bilinear", antialias=True)
    assert torch.equal(out[..., :16], (expected * 255).round().to(torch.uint8))
    assert (out.float() - kornia.batch(frames, wrist).float()).abs().mean() / 255 < 0.05
    # training: each frame its own crop window and colours, reproducible from the torch seed
    torch.manual_seed(0)
    a = fast.batch(frames, wrist, train=True)
    torch.manual_seed(0)
    assert torch.equal(a, fast.batch(frames, wrist, train=True)) and not torch.equal(a, out)
    # hue and saturation leave grey pixels grey; brightness scales them
    grey = np.full((2, 16, 16, 3), 100, np.uint8)
    colour_only = {
        "image_size": 16,
        "crop_scale": 1.0,
        "backend": "torch",
        "brightness": 0.0,
        "contrast": 0.0,
    }
    shifted = ImagePreprocessing(**colour_only, saturation=0.5, hue=0.5).batch(grey, grey, train=True)
    assert (shifted.int() - 100).abs().max() <= 1
    torch.manual_seed(0)
    brighter = ImagePreprocessing(**{**colour_only, "brightness": 0.5}, saturation=0.0, hue=0.0)
    values = brighter.batch(grey, grey, train=True).float()
    assert values.std(dim=(1, 2, 3)).max() < 1 and 50 <= values.min() and values.max() <= 150
    # a pure red pixel turned by a third of a revolution about the grey axis becomes pure green (or blue)
    red = torch.zeros(1, 3, 1, 1)
    red[0, 0] = 1.0
    turned = ImagePreprocessing(**colour_only, saturation=0.0, hue=0.5)
    monkeypatch.setattr(
        torch, "rand", lambda n: torch.full((n,), 1 / 3 + 0.5)
    )  # angle (2u − 1)·0.5·2π = 2π/3
    result = turned._jitter_torch(red)
    monkeypatch.undo()
    assert torch.allclose(result.flatten(), torch.tensor([0.0, 1.0, 0.0]), atol=1e-5)
    with pytest.raises(ValueError, match="backend='pil' is not one of torch, kornia"):
        ImagePreprocessing(backend="pil")


def test_robot_state_comes_from_ee_and_gripper_states_and_enters_the_prompt(tmp_path, tiny_backbone):
    """``data.state: true``: the 8-D state (eef position + axis-angle, fingers) per step, its own min/max, and
    ``State: 8 integers`` after the instruction; a file without the keys and a policy input without a state
    are named."""
    import h5py

    from clap_lightning.collate import PromptBuilder
    from clap_lightning.representations import Vla0Representation

    path = write_libero_hdf5(tmp_path / "a_demo.hdf5", [random_episode(6, seed=0), random_episode(5, seed=1)])
    rng = np.random.default_rng(0)
    with h5py.File(path, "a") as f:
        for demo, steps in (("demo_0", 6), ("demo_1", 5)):
            f[f"data/{demo}/obs/ee_states"] = rng.uniform(-1, 1, (steps, 6))
            f[f"data/{demo}/obs/gripper_states"] = rng.uniform(0, 0.04, (steps, 2))
        expected = np.concatenate(
            [f["data/demo_1/obs/ee_states"][:], f["data/demo_1/obs/gripper_states"][:]], 1
        )
    dm = ActionChunkDataModule(LiberoHdf5Source([path]), batch_size=2, num_workers=0, state=True)
    dm.setup("fit")
    np.testing.assert_allclose(dm.dataset(True, ActionFormat())[8]["state"].numpy(), expected[2], rtol=1e-6)
    stats = dm.metadata().state_stats
    assert stats.dim == 8 and stats.max[6] <= 0.04
    prompts = PromptBuilder(tiny_backbone.processor, Vla0Representation(), stats)
    lowest = np.asarray(stats.min)
    assert prompts.user_text("go", lowest) == "go\nState: " + " ".join(["0"] * 8)
    above = np.asarray(stats.max) + 1.0  # clipped to the training range at inference
    assert prompts.user_text("go", above).endswith(" ".join(["1000"] * 8))
    assert "State: 0 0" in prompts.prompt_text(prompts.user_text("go", lowest))
    with pytest.raises(ValueError, match="observation 3: this policy was trained with the robot state"):
        prompts.user_text("go", None, where="observation 3")
    with pytest.raises(ValueError, match="state has 7 numbers, the policy was trained on 8"):
        prompts.user_text("go", lowest[:7])
    assert PromptBuilder(tiny_backbone.processor, Vla0Representation()).user_text("go", lowest) == "go"
    bare = write_libero_hdf5(tmp_path / "b_demo.hdf5", [random_episode(6, seed=0)])
    with pytest.raises(ValueError, match="b_demo.hdf5:demo_0: no obs/ee_states"):
        ActionChunkDataModule(LiberoHdf5Source([bare]), num_workers=0, state=True).setup("fit")


def test_state_bins_write_the_state_on_a_coarser_grid_recorded_in_the_checkpoint(tmp_path, tiny_backbone):
    """``data.state_bins: 50``: each state dimension is written as round((s - min) / (max - min) * 50), the
    metadata carries the 50 to the policy, and the option without ``data.state`` is refused."""
    from clap_lightning.actions import ActionStats
    from clap_lightning.collate import PromptBuilder
    from clap_lightning.representations import Vla0Representation

    stats = ActionStats((0.0,) * 8, (1.0,) * 8)
    state = np.array([0.0, 0.5, 1.0, 0.3, 0.011, 0.009, 0.99, 2.0])  # the last one is clipped to the max
    coarse = PromptBuilder(tiny_backbone.processor, Vla0Representation(), stats, state_bins=50)
    assert coarse.user_text("go", state) == "go\nState: 0 25 50 15 1 0 50 50"
    fine = PromptBuilder(tiny_backbone.processor, Vla0Representation(), stats)
    assert fine.user_text("go", state) == "go\nState: 0 500 1000 300 11 9 990 1000"
    path = write_libero_hdf5(tmp_path / "a_demo.hdf5", [random_episode(6, seed=0)])
    import h5py

    with h5py.File(path, "a") as f:
        f["data/demo_0/obs/ee_states"] = np.zeros((6, 6))
        f["data/demo_0/obs/gripper_states"] = np.zeros((6, 2))
    dm = ActionChunkDataModule(LiberoHdf5Source([path]), num_workers=0, state=True, state_bins=50)
    dm.setup("fit")
    assert dm.metadata().state_bins == 50
    with pytest.raises(ValueError, match="data.state_bins=50 needs data.state: true"):
        ActionChunkDataModule(LiberoHdf5Source([path]), num_workers=0, state_bins=50)
    with pytest.raises(ValueError, match="data.state_bins=1 needs data.state: true and at least 2 bins"):
        ActionChunkDataModule(LiberoHdf5Source([path]), num_workers=0, state=True, state_bins=1)


def test_state_noise_perturbs_training_states_by_a_share_of_their_range(tmp_path):
    import h5py

    path = write_libero_hdf5(tmp_path / "a_demo.hdf5", [random_episode(40, seed=0)])
    with h5py.File(path, "a") as f:
        f["data/demo_0/obs/ee_states"] = np.linspace(0, 1, 40)[:, None] * np.arange(1, 7)
        steps = np.arange(40)
        f["data/demo_0/obs/gripper_states"] = np.stack([steps % 2 * 0.03, steps % 3 * 0.02], axis=1)
        raw = np.concatenate([f["data/demo_0/obs/ee_states"][:], f["data/demo_0/obs/gripper_states"][:]], 1)
    torch.manual_seed(0)
    dm = ActionChunkDataModule(LiberoHdf5Source([path]), num_workers=0, state=True, state_noise=0.01)
    dm.setup("fit")
    noisy = np.stack([dm.dataset(True, ActionFormat())[t]["state"].numpy() for t in range(40)])
    spread = (noisy - raw).std(0) / (raw.max(0) - raw.min(0))
    np.testing.assert_allclose(spread, 0.01, rtol=0.35)
    with pytest.raises(ValueError, match="data.state_noise=0.01 needs data.state: true"):
        ActionChunkDataModule(LiberoHdf5Source([path]), state_noise=0.01)


def test_simulator_demos_refuse_negative_after_success_before_any_env():
    from clap_lightning.data import SimulatorDemoSource
    from clap_lightning.recording.config import DemoRecording

    with pytest.raises(ValueError, match="after_success must be >= 0 .*got -1"):
        SimulatorDemoSource(recording=DemoRecording(after_success=-1)).check()
    with pytest.raises(ValueError, match="replay_bins must be >= 0 .*got -2"):
        SimulatorDemoSource(recording=DemoRecording(replay_bins=-2)).check()


def test_a_recording_of_two_layouts_reads_both_folders_and_shares_one_grid_in_its_identity():
    """``layouts``: the same tasks and init states in further suites, one folder each, one action grid (the
    files' identity names every suite the grid spans; a recording without layouts keeps its old identity)."""
    from pathlib import Path

    from clap_lightning.data import SimulatorDemoSource
    from clap_lightning.recording.config import DemoRecording

    both = DemoRecording(layouts=["libero_spatial_swap"], replay_bins=1000)
    assert both.suites == ["libero_spatial", "libero_spatial_swap"]
    source = SimulatorDemoSource("demos", both)
    assert [Path(f).parts for f in source.files] == [
        ("demos", "libero_spatial"),
        ("demos", "libero_spatial_swap"),
    ]
    config = both.file_config("libero_spatial_swap", 0, "task")
    assert config["suite"] == "libero_spatial_swap"
    assert config["replay_suites"] == ["libero_spatial", "libero_spatial_swap"]
    assert "replay_suites" not in DemoRecording(replay_bins=1000).file_config("libero_spatial", 0, "task")
    with pytest.raises(ValueError, match=r"recording.layouts \['libero_spatial'\] must name suites other"):
        DemoRecording(layouts=["libero_spatial"])


def test_prompts_are_the_rendered_template_without_rendering_each_one(tiny_backbone):
    """The chat template is rendered once around a sentinel; every prompt equals a fresh rendering, and a
    template that rewrites its content is rendered each time."""
    from types import SimpleNamespace

    from clap_lightning.collate import PromptBuilder
    from clap_lightning.representations import ClapRepresentation, Vla0Representation

    for representation in (ClapRepresentation(), Vla0Representation()):
        builder = PromptBuilder(tiny_backbone.processor, representation)
        assert builder._frame is not None
        for text in ("put the bowl on the plate\nState: 1 2 3", "open the drawer", " padded \n", "<think>"):
            assert builder.prompt_text(text) == builder._render(text)

    def shouting(messages, **_):
        return "|".join(str(m["content"]).upper() for m in messages)

    loud = PromptBuilder(SimpleNamespace(apply_chat_template=shouting), Vla0Representation())
    assert loud._frame is None and "OPEN THE DRAWER" in loud.prompt_text("open the drawer")
