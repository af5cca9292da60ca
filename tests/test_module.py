"""The LightningModule end to end on the tiny offline Qwen3.5: loss, supervised-only logits, overfit → act."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from backbones import TinyBackbone
from clap_lightning.actions import ActionStats
from clap_lightning.data import DataMetadata, EpisodeInfo, EpisodeSource
from clap_lightning.data.dataset import ChunkDataset
from clap_lightning.module import VLAModule
from clap_lightning.observation import ImagePreprocessing, Observation
from clap_lightning.representations import ClapRepresentation, Vla0Representation
from clap_lightning.template import ActionUnits, describe_chunk


class InMemorySource(EpisodeSource):
    """Episodes held in arrays (tests only)."""

    def __init__(self, episodes: list[dict]) -> None:
        self.data, self.units = episodes, ActionUnits()

    def episodes(self) -> list[EpisodeInfo]:
        return [EpisodeInfo(f"mem:{i}", len(e["actions"]), e["instruction"]) for i, e in enumerate(self.data)]

    def actions(self, episode: int) -> np.ndarray:
        return self.data[episode]["actions"]

    def frames(self, episode: int, step: int):
        return self.data[episode]["agentview"][step], self.data[episode]["wrist"][step]


def make_episodes(
    count: int = 2, steps: int = 8, size: int = 32, seed: int = 0, same_instruction: bool = False
) -> list[dict]:
    """Episodes that each hold one distinctive action (a steady motion), with their own images and instruction."""
    rng = np.random.default_rng(seed)
    instructions = ["put the black bowl on the plate", "open the top drawer of the cabinet"]
    if same_instruction:
        instructions = instructions[:1]
    corners = [(0, 0), (size // 2, size // 2), (0, size // 2), (size // 2, 0)]
    episodes = []
    for i in range(count):
        action = rng.uniform(-0.8, 0.8, 7).astype(np.float32)
        action[6] = 1.0 if i % 2 == 0 else -1.0
        agentview = rng.integers(0, 255, (steps, size, size, 3), dtype=np.uint8)
        wrist = rng.integers(0, 255, (steps, size, size, 3), dtype=np.uint8)
        if same_instruction:  # what tells the episodes apart: where a bright square stands in a grey scene
            agentview[:], wrist[:] = 60, 60
            y, x = corners[i % len(corners)]
            agentview[:, y : y + size // 2, x : x + size // 2] = 230
            wrist[:, y : y + size // 2, x : x + size // 2] = (230, 40, 40)
        episodes.append(
            {
                "actions": np.repeat(action[None], steps, axis=0),
                "agentview": agentview,
                "wrist": wrist,
                "instruction": instructions[i % len(instructions)],
            }
        )
    return episodes


def build(
    representation, seed: int = 0, lr: float = 1e-3, size: str = "micro", same_instruction: bool = False
):
    torch.manual_seed(seed)
    episodes = make_episodes(same_instruction=same_instruction)
    source = InMemorySource(episodes)
    stats = ActionStats((-1.0,) * 7, (1.0,) * 7)  # LIBERO's action range
    metadata = DataMetadata(stats, source.units, ImagePreprocessing())
    backbone = TinyBackbone(size=size)
    module = VLAModule(backbone, representation, optimizer=lambda p: torch.optim.AdamW(p, lr=lr))
    module.metadata = metadata
    dataset = ChunkDataset(source, [0, 1], representation.horizon, metadata.image, train=False)
    samples = [dataset[0], dataset[8]]  # step 0 of each episode
    return module, episodes, samples


def overfit(module, samples, steps: int) -> list[float]:
    collate = module.collator(train=True)
    batch = collate(samples)
    optimizer = module.configure_optimizers()
    module.train()
    losses = []
    for _ in range(steps):
        loss, _, _ = module.forward_loss(batch)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 1.0)
        optimizer.step()
        losses.append(loss.item())
    return losses


def observations(episodes) -> list[Observation]:
    return [Observation(e["agentview"][0], e["wrist"][0], e["instruction"]) for e in episodes]


@pytest.mark.parametrize("representation", [Vla0Representation(), ClapRepresentation()], ids=["vla0", "clap"])
def test_overfit_reproduces_actions_through_generate_parse_denormalize(representation):
    module, episodes, samples = build(representation)
    losses = overfit(module, samples, steps=40)
    assert losses[-1] < 0.1 * losses[0]
    module.eval()
    policy = module.as_policy()
    chunks, parsed, texts = policy.act_with_details(observations(episodes))
    disc = policy.discretizer
    for i, sample in enumerate(samples):
        target = sample["actions"].numpy()
        assert parsed[i].status == "ok", texts[i]
        assert np.abs(disc.encode(chunks[i]) - disc.encode(target)).max() <= 1, texts[i]
        np.testing.assert_allclose(
            chunks[i], target, atol=float(np.max(np.subtract(disc.stats.max, disc.stats.min))) / 1000 + 1e-6
        )
        if representation.enable_thinking:
            assert parsed[i].reasoning == describe_chunk(target, ActionUnits())


def test_the_small_tiny_model_tells_apart_samples_that_differ_only_in_their_images():
    """One instruction, two images, two chunks: only what the model sees can decide which chunk to write."""
    module, episodes, samples = build(ClapRepresentation(), lr=1e-3, size="small", same_instruction=True)
    assert samples[0]["instruction"] == samples[1]["instruction"]
    batch = module.collator(train=False)(samples)
    blind_gap = validation_gap(module, batch)
    overfit(module, samples, steps=100)
    gap = validation_gap(module, batch)
    assert abs(blind_gap) < 0.05 < gap  # untrained: the images change nothing; trained: swapping them hurts
    # a batch whose rows all show one picture has no gap to measure: it warns instead of logging 0
    same = module.collator(train=False)([samples[0], samples[0]])
    with pytest.warns(UserWarning, match="val/vision_gap was not computed.*same picture"):
        assert validation_gap(module, same) is None
    policy = module.as_policy()
    chunks, parsed, texts = policy.act_with_details(observations(episodes))
    for i, sample in enumerate(samples):
        assert parsed[i].status == "ok", texts[i]
        np.testing.assert_allclose(chunks[i], sample["actions"].numpy(), atol=2 / 1000 + 1e-6)


def validation_gap(module, batch) -> float | None:
    """``val/vision_gap`` of one validation epoch over ``batch`` through ``validation_step`` (no decoding)."""
    module.eval()
    module.on_validation_epoch_start()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", "You are trying to `self.log()`")  # no Trainer here
        module.validation_step(batch, batch_idx=module.val_generate_batches)
        module.on_validation_epoch_end()  # logs the gap, or warns that none was computed
    return module.vision_gap


def test_vision_gap_swaps_only_between_different_pictures_and_batches_mix_episodes():
    from clap_lightning.data.datamodule import interleave_episodes
    from clap_lightning.module import derangement_between_different

    a, b, c = torch.zeros(2), torch.ones(2), torch.full((2,), 2.0)
    for rows in ([a, b], [a, a, b, b], [a, a, b, c], [a, b, c, a, b, c, a]):
        order = derangement_between_different(rows)
        assert sorted(order) == list(range(len(rows)))  # a permutation
        assert all(not torch.equal(rows[i], rows[order[i]]) for i in range(len(rows))), order
    assert derangement_between_different([a, a, a, b]) is None  # 3 of 4 rows show the same picture
    assert derangement_between_different([a, a]) is None
    keys = [(0, 0), (0, 8), (0, 16), (1, 0), (1, 8), (2, 0)]
    assert interleave_episodes(keys, [10, 11, 12, 13, 14, 15]) == [10, 13, 15, 11, 14, 12]
    # two files (e.g. two layouts), episodes 0-1 in the first and 2-3 in the second: each round takes them in turn
    keys = [(0, 0), (0, 8), (1, 0), (1, 8), (2, 0), (2, 8), (3, 0), (3, 8)]
    files = {0: "base.hdf5", 1: "base.hdf5", 2: "swap.hdf5", 3: "swap.hdf5"}
    assert interleave_episodes(keys, list(range(8)), files) == [0, 4, 2, 6, 1, 5, 3, 7]


def test_validation_ranks_take_whole_batches_of_the_mixing_order():
    from torch.utils.data.distributed import DistributedSampler

    from clap_lightning.data.val_sampler import WholeBatchSampler

    rows = list(range(8))
    order = [0, 4, 2, 6, 1, 5, 3, 7]  # rows 0-3 from one layout, 4-7 from another, interleaved
    ranks = [list(WholeBatchSampler(rows, order, 2, num_replicas=2, rank=r)) for r in (0, 1)]
    assert ranks == [[0, 4, 1, 5], [2, 6, 3, 7]]  # batches [0 4] [1 5] | [2 6] [3 7]: each mixes both layouts
    dealt = [
        [order[i] for i in DistributedSampler(rows, num_replicas=2, rank=r, shuffle=False)] for r in (0, 1)
    ]
    assert dealt == [[0, 2, 1, 3], [4, 6, 5, 7]]  # every 2nd row: one layout per rank
    assert [len(WholeBatchSampler(rows, order[:5], 2, num_replicas=2, rank=r)) for r in (0, 1)] == [3, 2]
    # fewer batches than ranks: a rank without one runs batch r mod B again
    few = [list(WholeBatchSampler(rows, [0, 1, 2], 2, num_replicas=4, rank=r)) for r in range(4)]
    assert few == [[0, 1], [2], [0, 1], [2]]
    assert list(WholeBatchSampler(rows, order, 3)) == order  # one process: the order itself


def test_loss_uses_only_supervised_positions_and_matches_full_logits():
    module, _, samples = build(Vla0Representation())
    batch = module.collator(train=False)(samples)
    loss, correct, is_action = module.forward_loss(batch)
    # Reference: the model's own full-vocabulary loss (labels shifted inside the model).
    inputs = {
        k: batch[k]
        for k in ("input_ids", "attention_mask", "pixel_values", "image_grid_thw", "mm_token_type_ids")
    }
    reference = module.backbone.model(**inputs, labels=batch["labels"]).loss
    torch.testing.assert_close(loss, reference, rtol=1e-5, atol=1e-5)
    supervised = int((batch["labels"][:, 1:] != -100).sum())
    assert correct.shape == (supervised,)
    assert int(is_action.sum()) == int(batch["action_mask"].sum())


def test_prompt_tokens_images_and_padding_are_not_supervised():
    module, _, samples = build(ClapRepresentation())
    batch = module.collator(train=True)(samples)
    tokenizer = module.backbone.tokenizer
    for row in range(2):
        labels = batch["labels"][row]
        supervised = labels[labels != -100].tolist()
        text = tokenizer.decode(supervised)
        assert (
            text.startswith("move ")
            or text.startswith("tilt ")
            or text.startswith("rotate ")
            or "gripper" in text
        )
        assert text.endswith("<|im_end|>")
        assert "<|image_pad|>" not in text and "<|im_start|>" not in text
    image_id = tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert (batch["labels"][batch["input_ids"] == image_id] == -100).all()
    assert (batch["labels"][batch["attention_mask"] == 0] == -100).all()


@pytest.mark.parametrize(
    ("architecture", "model_class"),
    [("qwen2_5_vl", "Qwen2_5_VLForConditionalGeneration"), ("qwen3_vl", "Qwen3VLForConditionalGeneration")],
)
def test_other_architecture_families_train_through_the_same_code_path(architecture, model_class):
    torch.manual_seed(0)
    episodes = make_episodes()
    source = InMemorySource(episodes)
    stats = ActionStats.from_actions(np.concatenate([e["actions"] for e in episodes]))
    module = VLAModule(
        TinyBackbone(architecture=architecture),
        Vla0Representation(),
        optimizer=lambda p: torch.optim.AdamW(p, lr=3e-3),
    )
    module.metadata = DataMetadata(stats, source.units, ImagePreprocessing())
    assert type(module.backbone.base_model).__name__ == model_class
    dataset = ChunkDataset(source, [0, 1], 8, module.metadata.image, train=True)
    losses = overfit(module, [dataset[0], dataset[8]], steps=8)
    assert losses[-1] < losses[0]
    module.eval()
    chunks = module.as_policy().act(observations(episodes))
    assert chunks.shape == (2, 8, 7) and np.isfinite(chunks).all()


def test_clap_on_a_template_without_thinking_is_a_clear_error():
    module = VLAModule(TinyBackbone(architecture="qwen2_5_vl"), ClapRepresentation())
    module.metadata = DataMetadata(ActionStats((0.0,) * 7, (1.0,) * 7), ActionUnits(), ImagePreprocessing())
    with pytest.raises(ValueError, match="does not open one"):
        module.collator(train=True)


def test_lora_gradient_checkpointing_and_frozen_vision_train():
    from backbones import LoraSettings

    torch.manual_seed(0)
    backbone = TinyBackbone(lora=LoraSettings(r=4, alpha=8), gradient_checkpointing=True, freeze_vision=True)
    trainable = {n for n, p in backbone.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n for n in trainable)
    assert not any("visual" in n for n in trainable)
    episodes = make_episodes()
    stats = ActionStats.from_actions(np.concatenate([e["actions"] for e in episodes]))
    module = VLAModule(backbone, Vla0Representation(), optimizer=lambda p: torch.optim.AdamW(p, lr=1e-2))
    module.metadata = DataMetadata(stats, ActionUnits(), ImagePreprocessing())
    dataset = ChunkDataset(InMemorySource(episodes), [0, 1], 8, module.metadata.image, train=False)
    before = {n: p.detach().clone() for n, p in backbone.named_parameters()}
    losses = overfit(module, [dataset[0], dataset[8]], steps=3)
    assert losses[-1] < losses[0]
    changed = {n for n, p in backbone.named_parameters() if not torch.equal(p, before[n])}
    assert changed and changed <= trainable


def test_validation_targets_outside_the_checkpoint_statistics_are_clipped_with_a_warning_training_refuses():
    """A checkpoint validated on other demos than its own: the model writes only its statistics' range, so the
    targets are clipped to it (one warning naming the sample); a training batch out of range stays an error."""
    from clap_lightning.actions import ActionOutOfRangeError

    module, _, samples = build(ClapRepresentation())
    module.metadata = dataclasses.replace(module.metadata, stats=ActionStats((-0.5,) * 7, (0.5,) * 7))
    inside = [dict(s, actions=s["actions"].clamp(-0.5, 0.5)) for s in samples]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reference = module.collator(train=False)(inside)  # in range: no warning
    wide = [dict(s, actions=s["actions"] * 0 + 0.9) for s in samples]
    clipped = [dict(s, actions=s["actions"] * 0 + 0.5) for s in samples]
    with pytest.warns(
        UserWarning, match=rf"{samples[0]['name']}.*outside the checkpoint's action statistics"
    ):
        batch = module.collator(train=False)(wide)
    expected = module.collator(train=False)(clipped)
    assert torch.equal(
        batch["input_ids"], expected["input_ids"]
    )  # integers and think text of the clipped chunk
    assert torch.equal(
        batch["actions"], wide[0]["actions"][None].expand_as(batch["actions"])
    )  # L1: the truth
    assert not torch.equal(reference["input_ids"], batch["input_ids"])
    with pytest.raises(ActionOutOfRangeError, match=samples[0]["name"]):
        module.collator(train=True)(wide)
