"""The policy spec: one document says what a checkpoint and an export are."""

from __future__ import annotations

import json

import pytest

from clap_lightning.actions import ActionStats
from clap_lightning.observation import ImagePreprocessing
from clap_lightning.representations import ClapSuffixRepresentation
from clap_lightning.spec import (
    CHECKPOINT_KEY,
    DataMetadata,
    PolicySpec,
    read_checkpoint,
    read_export_config,
    spec_of_checkpoint,
    store_in_checkpoint,
    write_export_config,
)
from clap_lightning.template import ActionUnits


def _spec() -> PolicySpec:
    from clap_lightning.plugins import spec

    metadata = DataMetadata(ActionStats((-1.0,) * 7, (1.0,) * 7), ActionUnits(), ImagePreprocessing())
    backbone = {"class_path": "backbones.TinyBackbone", "init_args": {"size": "small"}}
    return PolicySpec(backbone, spec(ClapSuffixRepresentation(max_description_tokens=7)), metadata)


def test_spec_round_trips_through_a_checkpoint_and_an_export(tmp_path):
    spec = _spec()
    checkpoint: dict = {}
    store_in_checkpoint(checkpoint, spec)
    assert spec_of_checkpoint(checkpoint, "x.ckpt") == spec
    representation = spec.build_representation()
    assert type(representation) is ClapSuffixRepresentation and representation.max_description_tokens == 7
    write_export_config(tmp_path, spec, dtype="bfloat16")
    loaded, config = read_export_config(tmp_path)
    assert loaded == spec and config["dtype"] == "bfloat16"


def test_broken_specs_are_refused_naming_the_file(tmp_path):
    with pytest.raises(ValueError, match=r"x\.ckpt: not a clap_lightning checkpoint"):
        spec_of_checkpoint({}, "x.ckpt")
    with pytest.raises(ValueError, match=r"x\.ckpt: invalid policy spec .*metadata"):
        spec_of_checkpoint({CHECKPOINT_KEY: json.dumps({"backbone": {}, "representation": {}})}, "x.ckpt")
    (tmp_path / "action_config.json").write_text(json.dumps({"format_version": 99}))
    with pytest.raises(ValueError, match="action_config.json: invalid action config .*format_version 99"):
        read_export_config(tmp_path)
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        read_checkpoint(tmp_path / "missing.ckpt")


def test_the_image_backend_travels_with_the_metadata_and_older_ones_read_as_kornia():
    stats = ActionStats((-1.0,) * 7, (1.0,) * 7)
    fast = DataMetadata(stats, ActionUnits(), ImagePreprocessing(backend="torch"))
    assert DataMetadata.from_dict(fast.to_dict()).image.backend == "torch"
    older = fast.to_dict()
    del older["image"]["backend"]  # written before the option existed: trained with kornia's ops
    assert DataMetadata.from_dict(older).image.backend == "kornia"
