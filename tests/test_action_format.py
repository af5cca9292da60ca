"""One owner for what defines a policy: the representation's action format cuts the data's chunks, bins the
actions and sets the executed steps; the demos' camera size travels in the checkpoint to the rollout protocol."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from clap_lightning.actions import ActionFormat, ActionStats
from clap_lightning.data import ActionChunkDataModule, LiberoHdf5Source
from clap_lightning.observation import ImagePreprocessing
from clap_lightning.plugins import spec
from clap_lightning.representations import ClapRepresentation, Vla0Representation
from clap_lightning.results.evaluation import run_evaluation
from clap_lightning.sim.evaluate import EvaluatedPolicy
from clap_lightning.sim.protocol import CAMERA_SIZE, EpisodeSelection, RolloutProtocol, settle_protocol
from clap_lightning.spec import CHECKPOINT_KEY, DataMetadata, PolicySpec, read_spec
from clap_lightning.template import ActionUnits
from tests.conftest import random_episode, write_libero_hdf5
from tests.sim.fake_env import FakeChunkPolicy, make_fake_env

STATS = ActionStats((-1.0,) * 7, (1.0,) * 7)


def test_the_representation_owns_one_format_that_everything_reads():
    representation = Vla0Representation(horizon=4, num_bins=255, fixed_width=True, mask_p_max=0.2)
    action_format = representation.action_format
    assert action_format == ActionFormat(4, 7, 255, mask_p_max=0.2, fixed_width=True)
    assert (representation.horizon, representation.num_bins, representation.mask_p_max) == (4, 255, 0.2)
    assert representation.num_integers == action_format.num_integers == 28
    assert representation.integers().width == action_format.width == 3
    assert action_format.discretizer(STATS).num_bins == 255
    with pytest.raises(AttributeError):
        representation.horizon = 8  # a view of the format, never a second copy
    # a checkpoint stores it once, in the representation's entry; its metadata holds no horizon
    metadata = DataMetadata(STATS, ActionUnits(), ImagePreprocessing())
    stored = PolicySpec({"class_path": "x.Backbone"}, spec(representation), metadata)
    read = PolicySpec.from_dict(json.loads(stored.to_json()), "x.ckpt")
    assert read.action_format == action_format and read.horizon == 4
    assert "horizon" not in stored.to_dict()["metadata"]
    with pytest.raises(ValueError, match="horizon, action_dim and num_bins must be positive"):
        ClapRepresentation(horizon=0)


def test_the_data_cuts_chunks_for_the_module_it_serves_and_checks_its_grid_before_recording(libero_file):
    from backbones import TinyBackbone
    from clap_lightning.module import VLAModule

    module = VLAModule(TinyBackbone(size="micro"), Vla0Representation(horizon=3, num_bins=200))
    data = ActionChunkDataModule(
        LiberoHdf5Source([libero_file]), batch_size=2, num_workers=0, cache_stats=False
    )
    data.trainer = SimpleNamespace(lightning_module=module, world_size=1, global_rank=0)
    data.setup("fit")
    assert data.action_format() is module.representation.action_format
    assert data.dataset(train=True)[0]["actions"].shape == (3, 7)
    module.metadata = data.metadata()
    assert module.discretizer.num_bins == module.as_policy().discretizer.num_bins == 200

    class Replayed(LiberoHdf5Source):
        replay_bins = 1000  # demos recorded on another grid than the representation's 200 bins

        def resolved_files(self):
            raise AssertionError("the demos were read (recorded) before the grids were compared")

    wrong = ActionChunkDataModule(Replayed([libero_file]), num_workers=0)
    wrong.trainer = data.trainer
    with pytest.raises(
        ValueError, match="data.source.replay_bins=1000 .* model.representation writes 200 bins"
    ):
        wrong.setup("fit")


def test_the_demos_camera_size_is_stored_in_the_metadata_and_old_checkpoints_have_none(tmp_path):
    file = write_libero_hdf5(tmp_path / "a_demo.hdf5", [random_episode(10, seed=0)], size=48)
    metadata = ActionChunkDataModule(LiberoHdf5Source([file]), cache_stats=False).metadata()
    assert metadata.camera_size == 48 and DataMetadata.from_dict(metadata.to_dict()) == metadata
    older = {**metadata.to_dict(), "horizon": 8}  # written before the field, with the horizon copy it dropped
    del older["camera_size"]
    assert DataMetadata.from_dict(older).camera_size is None
    other = write_libero_hdf5(tmp_path / "b_demo.hdf5", [random_episode(10, seed=1)], size=32)
    assert LiberoHdf5Source([file, other]).camera_size() is None  # two sizes: no one camera to render


def _checkpoint(path: Path, representation, camera_size: int | None) -> str:
    metadata = DataMetadata(
        STATS, ActionUnits(), ImagePreprocessing(), instruction="task_language", camera_size=camera_size
    )
    backbone = {"class_path": "backbones.TinyBackbone", "init_args": {}}
    torch.save({CHECKPOINT_KEY: PolicySpec(backbone, spec(representation), metadata).to_json()}, path)
    return str(path)


def test_evaluate_renders_at_the_checkpoints_camera_size_and_executes_its_whole_chunk(tmp_path):
    path = _checkpoint(tmp_path / "model.ckpt", Vla0Representation(horizon=4), camera_size=48)
    declared = read_spec(path)
    settled = settle_protocol(RolloutProtocol(), declared)
    assert (settled.camera_size, settled.action_horizon, settled.steps_per_query) == (48, 4, 4)
    # what the protocol says wins; a checkpoint without a camera size renders the published 256
    assert settle_protocol(RolloutProtocol(camera_size=128, action_horizon=2), declared).camera_size == 128
    old = _checkpoint(tmp_path / "old.ckpt", Vla0Representation(), camera_size=None)
    assert (settle_protocol(RolloutProtocol(), read_spec(old)).camera_size, CAMERA_SIZE) == (256, 256)
    with pytest.raises(ValueError, match="predicts 4 steps per query but the protocol executes 8"):
        settle_protocol(RolloutProtocol(action_horizon=8), declared)

    built = []

    def env_factory(suite, task_id, protocol):
        built.append(protocol.camera_size)
        return make_fake_env(suite, task_id, protocol)

    policy = EvaluatedPolicy(
        {"kind": "model"}, declared=declared, load=lambda rank: FakeChunkPolicy(horizon=4)
    )
    results = run_evaluation(
        policy,
        EpisodeSelection(["libero_goal"], [0], init_states=[0]),
        str(tmp_path / "results.json"),
        num_workers=0,
        progress=False,
        env_factory=env_factory,
    )
    assert built == [48]
    protocol = results["fingerprint"]["protocol"]
    assert (protocol["camera_size"], protocol["action_horizon"]) == (48, 4)
