"""Export: a checkpoint → a plain HF folder that from_pretrained loads, and a Policy acting identically."""

from __future__ import annotations

import json

import numpy as np
import pytest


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
    from clap_lightning.inference.export import load_action_config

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
    from tests.fake_env import FakeChunkPolicy, fake_env_factory

    results = tmp_path / "eval.json"
    evaluate(
        output=str(results),
        suites=["libero_goal"],
        task_ids=[0],
        episodes_per_task=2,
        num_workers=0,
        progress=False,
        env_factory=fake_env_factory(),
        policy_factory=lambda: FakeChunkPolicy(),
    )
    config = tmp_path / "config.yaml"
    config.write_text("seed_everything: 0\nmodel:\n  optimizer: AdamW\n")
    folder = tmp_path / "my-policy"
    export(checkpoint, str(folder), results=str(results), training_config=str(config))
    card = (folder / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: transformers\n") and "# my-policy:" in card
    assert "ClapRepresentation" in card and "8 steps × 7 dimensions, 1000 bins" in card
    stats = json.loads((folder / "action_config.json").read_text())["metadata"]["stats"]
    assert f"| x | {stats['min'][0]:.6g} | {stats['max'][0]:.6g} |" in card and "| gripper |" in card
    assert "seed_everything: 0\nmodel:\n  optimizer: AdamW" in card
    assert "no training counters" in card  # this fixture's checkpoint is not one of Lightning's fit
    lightning = {"global_step": 600, "epoch": 59, "pytorch-lightning_version": "2.6.6"}
    lightning["optimizer_states"] = [
        {"param_groups": [{"initial_lr": 1.2e-4, "max_lr": 3e-3, "weight_decay": 0.0}]}
    ]
    lightning["lr_schedulers"] = [{"total_steps": 600}]
    from clap_lightning.inference.model_card import _training

    assert _training(lightning) == [
        "- steps: 600, epochs: 60",
        "- optimizer: initial_lr 0.00012, max_lr 0.003, weight_decay 0",
        "- learning-rate schedule over 600 steps",
        "- Lightning 2.6.6",
    ]
    assert "| libero_goal | 2 | 100.0 % | [34.2, 100.0] |" in card and "- seed: `7`" in card
    with pytest.raises(FileNotFoundError, match="export --results .*missing.json"):
        export(checkpoint, str(tmp_path / "other"), results=str(tmp_path / "missing.json"))
    assert not (tmp_path / "other").exists()  # refused before anything is written
