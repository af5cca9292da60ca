"""Export: a checkpoint → a plain HF folder that from_pretrained loads, and a Policy acting identically."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from clap_lightning.spec import checkpoint_digest


@pytest.fixture(scope="module")
def checkpoint(clap_checkpoint):
    return clap_checkpoint


def test_export_loads_with_plain_from_pretrained_and_acts_identically(checkpoint, tmp_path):
    from transformers import AutoModelForImageTextToText

    from clap_lightning.cli import main
    from clap_lightning.policy import Policy
    from tests.inference_helpers import stream_observations

    folder = tmp_path / "export"
    main(["export", "--checkpoint", checkpoint, "--output", str(folder)])
    model = AutoModelForImageTextToText.from_pretrained(folder)
    assert type(model).__name__ == "Qwen3_5ForConditionalGeneration"
    assert (folder / "chat_template.jinja").is_file() or "chat_template" in (
        folder / "tokenizer_config.json"
    ).read_text()
    config = json.loads((folder / "action_config.json").read_text())
    assert config["horizon"] == 8 and config["representation"]["class_path"].endswith("ClapRepresentation")
    assert len(config["metadata"]["stats"]["min"]) == 7

    observations = stream_observations(checkpoint.rsplit("/", 1)[0] + "/data", steps=range(2))
    original = Policy.from_checkpoint(checkpoint)
    exported = Policy.from_checkpoint(str(folder))  # a folder goes to from_pretrained
    np.testing.assert_array_equal(original.act(observations), exported.act(observations))


def test_export_refuses_a_non_empty_folder_and_a_folder_checkpoint(checkpoint, tmp_path):
    from clap_lightning.commands.export import export
    from clap_lightning.tools.export import load_action_config

    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "x").write_text("")
    with pytest.raises(FileExistsError, match="not empty"):
        export(checkpoint, str(tmp_path / "taken"))
    with pytest.raises(ValueError, match="is a folder"):
        export(str(tmp_path), str(tmp_path / "out"))
    with pytest.raises(FileNotFoundError, match="action_config.json"):
        load_action_config(tmp_path)


def test_export_writes_a_model_card_with_statistics_training_and_the_evaluation_table(checkpoint, tmp_path):
    from clap_lightning.commands.evaluate import evaluate
    from clap_lightning.commands.export import export
    from clap_lightning.sim.protocol import EpisodeSelection
    from tests.sim.fake_env import FakeChunkPolicy, fake_env_factory

    results = tmp_path / "eval.json"
    evaluate(
        checkpoint=checkpoint,  # its digest goes into the file (the fake policy acts)
        output=str(results),
        selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0], episodes_per_task=2),
        num_workers=0,
        progress=False,
        env_factory=fake_env_factory(),
        policy_factory=lambda: FakeChunkPolicy(),
    )
    config = tmp_path / "config.yaml"
    local = tmp_path / "run"  # LightningCLI's config.yaml holds every path the run used
    config.write_text(
        "seed_everything: 0\nmodel:\n  optimizer: AdamW\n"
        f"trainer:\n  default_root_dir: {local}/runs/quickstart/\n  logger:\n    init_args:\n"
        f"      save_dir: '{local}/my logs'\n"
        f"data:\n  sources: [{local}/data/libero_spatial, {local}/data/libero_goal]\n"
        f'  stats_file: "{local}/stats/action_stats.json"\n  cache: ~/.cache/clap\n'
        "  windows: C:\\data\\demos.hdf5\n  relative: data/demos\n"
        "  hub: https://huggingface.co/Qwen/Qwen3.5-0.8B\n"
    )
    folder = tmp_path / "my-policy"
    export(checkpoint, str(folder), results=str(results), training_config=str(config))
    card = (folder / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: transformers\n") and "# my-policy:" in card
    assert "ClapRepresentation" in card and "8 steps × 7 dimensions, 1000 bins" in card
    stats = json.loads((folder / "action_config.json").read_text())["metadata"]["stats"]
    assert f"| x | {stats['min'][0]:.6g} | {stats['max'][0]:.6g} |" in card and "| gripper |" in card
    assert "seed_everything: 0\nmodel:\n  optimizer: AdamW" in card
    assert (
        "trainer:\n  default_root_dir: quickstart\n  logger:\n    init_args:\n      save_dir: 'my logs'\n"
        'data:\n  sources: [libero_spatial, libero_goal]\n  stats_file: "action_stats.json"\n  cache: clap\n'
        "  windows: demos.hdf5\n  relative: data/demos\n  hub: https://huggingface.co/Qwen/Qwen3.5-0.8B\n"
    ) in card
    # no absolute path anywhere in the card: POSIX, home or Windows, after any separator
    assert str(tmp_path) not in card and "~/" not in card and ":\\" not in card
    assert re.search(r"(^|[\s`'\"=\[(,:])/[\w.-]", card, re.MULTILINE) is None
    assert "no training counters" in card  # this fixture's checkpoint is not one of Lightning's fit
    lightning = {"global_step": 600, "epoch": 59, "pytorch-lightning_version": "2.6.6"}
    lightning["optimizer_states"] = [
        {"param_groups": [{"initial_lr": 1.2e-4, "max_lr": 3e-3, "weight_decay": 0.0}]}
    ]
    lightning["lr_schedulers"] = [{"total_steps": 600}]
    from clap_lightning.tools.model_card import _args, _training

    assert _args({"model_name_or_path": "/models/Qwen3.5-0.8B", "lora_r": 8}) == (
        "`model_name_or_path=Qwen3.5-0.8B`, `lora_r=8`"
    )
    assert (
        "- decoding: greedy under the representation's action grammar (the most likely allowed token), at"
        in card
    )
    assert "generation_config is not applied: no repetition penalty" in card

    assert _training(lightning) == [
        "- steps: 600, epochs: 60",
        "- optimizer: initial_lr 0.00012, max_lr 0.003, weight_decay 0",
        "- learning-rate schedule over 600 steps",
        "- Lightning 2.6.6",
    ]
    assert "| libero_goal | 2 | 100.0 % | [34.2, 100.0] |" in card and "- seed: `7`" in card
    digest = checkpoint_digest(checkpoint)
    assert f"- source checkpoint: `model.ckpt` (digest `{digest}`)" in card
    assert (
        str(Path(checkpoint).parent) not in card
        and str(Path(checkpoint).parent) not in (folder / "action_config.json").read_text()
    )  # the file's name, never a local path
    # the evaluation of another checkpoint (one weight changed) is refused before anything is written
    other = _changed_copy(checkpoint, tmp_path / "other.ckpt")
    with pytest.raises(
        ValueError, match=r"holds the evaluation of another checkpoint .* not of --checkpoint"
    ):
        export(str(other), str(tmp_path / "other"), results=str(results))
    with pytest.raises(FileNotFoundError, match="export --results .*missing.json"):
        export(checkpoint, str(tmp_path / "other"), results=str(tmp_path / "missing.json"))
    assert not (tmp_path / "other").exists()  # refused before anything is written


def _changed_copy(checkpoint: str, path: Path) -> Path:
    """The checkpoint with one weight changed, at ``path``: another policy."""
    import torch

    content = torch.load(checkpoint, map_location="cpu", weights_only=False)
    name = next(iter(content["state_dict"]))
    content["state_dict"][name] = content["state_dict"][name] + 1.0
    torch.save(content, path)
    return path


def test_a_results_file_is_keyed_on_the_checkpoints_digest_not_its_path(checkpoint, tmp_path):
    import shutil

    from clap_lightning.commands.evaluate import evaluate
    from clap_lightning.sim.protocol import EpisodeSelection
    from tests.sim.fake_env import FakeChunkPolicy, fake_env_factory

    here = tmp_path / "last.ckpt"
    shutil.copy(checkpoint, here)
    common = dict(
        selection=EpisodeSelection(suites=["libero_goal"], task_ids=[0], episodes_per_task=1), num_workers=0, progress=False,
        output=str(tmp_path / "eval.json"), env_factory=fake_env_factory(), policy_factory=FakeChunkPolicy,
    )  # fmt: skip
    first = evaluate(checkpoint=str(here), **common)
    assert first["policy"]["digest"] == checkpoint_digest(checkpoint)  # a copy is the same policy
    moved = tmp_path / "moved.ckpt"
    shutil.move(here, moved)
    resumed = evaluate(checkpoint=str(moved), **common)  # moved: resumed, nothing runs again
    assert resumed["episodes"] == first["episodes"] and resumed["policy"]["checkpoint"] == str(moved)
    _changed_copy(checkpoint, moved)  # another checkpoint under the same path
    with pytest.raises(ValueError, match=r"holds the results of another policy .* pass --overwrite true"):
        evaluate(checkpoint=str(moved), **common)
    data = evaluate(checkpoint=str(moved), overwrite=True, **common)
    assert data["policy"]["digest"] == checkpoint_digest(moved) != first["policy"]["digest"]
