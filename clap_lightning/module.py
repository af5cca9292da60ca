"""The LightningModule: next-token cross-entropy on the assistant turn, logits only where supervised."""

from __future__ import annotations

import warnings
from typing import Any

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from torchmetrics import MeanMetric

from backbones.base import Backbone
from clap_lightning.actions import Discretizer
from clap_lightning.collate import Collator
from clap_lightning.representations.base import IGNORE_INDEX, Representation
from clap_lightning.spec import (
    CHECKPOINT_KEY,
    NONFINITE_STEPS_KEY,
    DataMetadata,
    PolicySpec,
    spec_of_checkpoint,
    store_in_checkpoint,
)


def paper_adamw(params) -> torch.optim.Optimizer:
    """The paper's optimizer: AdamW, lr 5e-6 (constant), weight decay 1e-10."""
    return torch.optim.AdamW(params, lr=5e-6, weight_decay=1e-10)


def _chunk_cross_entropy(head: torch.nn.Module, states: torch.Tensor, targets: torch.Tensor):
    logits = head(states).float()
    return F.cross_entropy(logits, targets, reduction="sum"), (logits.argmax(-1) == targets).float()


def supervised_cross_entropy(
    head: torch.nn.Module, states: torch.Tensor, targets: torch.Tensor, chunk_size: int | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(summed cross-entropy, per-token correctness) of the LM head on the supervised hidden states.

    With ``chunk_size`` the logits exist for one chunk of positions at a time: each chunk is recomputed in
    the backward pass (activation checkpointing), so peak memory holds chunk × vocabulary logits, not N × V.
    """
    if chunk_size is None or len(targets) <= chunk_size:
        return _chunk_cross_entropy(head, states, targets)
    from torch.utils.checkpoint import checkpoint

    total, correct = states.new_zeros((), dtype=torch.float32), []
    for start in range(0, len(targets), chunk_size):
        part = slice(start, start + chunk_size)
        loss, right = checkpoint(_chunk_cross_entropy, head, states[part], targets[part], use_reentrant=False)
        total, correct = total + loss, correct + [right]
    return total, torch.cat(correct)


class VLAModule(L.LightningModule):
    """A VLM fine-tuned to write its actions (VLA-0 / CLAP / masked), with no architecture change.

    The data's metadata (action statistics, units, image preprocessing) is taken from the datamodule at
    ``setup`` and saved in every checkpoint, so a checkpoint alone can act.

    Args:
        backbone: the vision-language model plugin (e.g. ``backbones.Qwen3_5Backbone``).
        representation: the output representation plugin (``Vla0Representation`` or ``ClapRepresentation``).
        optimizer: optimizer factory; the default is the paper's AdamW (lr 5e-6, weight decay 1e-10).
        lr_scheduler: learning-rate scheduler factory; None keeps the rate constant (the paper). A length the
            config leaves out (``OneCycleLR``'s ``total_steps``) is the run's number of optimizer steps.
        val_generate_batches: validation batches decoded by constrained greedy generation for the action
            L1 error and the parse-failure rate (0 disables).
        seed: seed of the masking randomness in the collator.
        loss_chunk_size: supervised positions per chunk of LM-head logits (recomputed in the backward pass);
            None computes all supervised logits at once.
        max_nonfinite_steps: a step whose loss is NaN or inf (on any rank) is skipped without a weight
            update and counted (``train/nonfinite_steps``); the run stops with an error once more than this
            many were skipped (None never stops).
    """

    def __init__(
        self,
        backbone: Backbone,
        representation: Representation,
        optimizer: OptimizerCallable = paper_adamw,
        lr_scheduler: LRSchedulerCallable | None = None,
        val_generate_batches: int = 1,
        seed: int = 0,
        loss_chunk_size: int | None = 256,
        max_nonfinite_steps: int | None = 10,
    ) -> None:
        super().__init__()
        self.backbone, self.representation = backbone, representation
        self.optimizer_factory, self.scheduler_factory = optimizer, lr_scheduler
        self.val_generate_batches, self.seed, self.loss_chunk_size = (
            val_generate_batches,
            seed,
            loss_chunk_size,
        )
        self.max_nonfinite_steps, self.nonfinite_steps = max_nonfinite_steps, 0
        self.metadata: DataMetadata | None = None
        self.train_token_acc = MeanMetric()
        self.val_loss, self.val_token_acc = MeanMetric(), MeanMetric()
        self.val_l1, self.val_parse_failure = MeanMetric(), MeanMetric()
        # val/vision_gap's weighted sum and weight on this rank, summed over the ranks at the epoch's end
        self._gap_sum, self._gap_weight, self._gap_skipped = 0.0, 0, []
        self.vision_gap: float | None = None  # the latest epoch's val/vision_gap (None: not computed)

    # -- data wiring ---------------------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if datamodule is not None and hasattr(datamodule, "metadata"):
            metadata = datamodule.metadata()
            if metadata.stats.dim != self.representation.action_format.action_dim:
                raise ValueError(
                    f"the data has {metadata.stats.dim}-D actions but model.representation.action_dim="
                    f"{self.representation.action_format.action_dim}"
                )
            if self.metadata is None:
                self.metadata = metadata

    def _require_metadata(self) -> DataMetadata:
        if self.metadata is None:
            raise RuntimeError("the module has no data metadata: attach a datamodule or load a checkpoint")
        return self.metadata

    @property
    def discretizer(self) -> Discretizer:
        return self.representation.action_format.discretizer(self._require_metadata().stats)

    def collator(self, train: bool) -> Collator:
        metadata = self._require_metadata()
        return Collator(
            self.backbone.processor,
            self.representation,
            self.discretizer,
            metadata.units,
            self.backbone.end_of_turn_token,
            train=train,
            seed=self.seed,
            state_stats=metadata.state_stats,
            state_bins=metadata.state_bins,
        )

    def as_policy(self):
        """A Policy sharing this module's weights (for rollouts during fit)."""
        from clap_lightning.policy import Policy

        return Policy(self.backbone, self.representation, self._require_metadata())

    # -- training ------------------------------------------------------------------------------------
    def forward_loss(
        self, batch: dict, image_order: list[int] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """(loss, per-supervised-token correctness, per-supervised-token action flag).

        With ``image_order`` row ``i`` sees the image of row ``image_order[i]`` (None when the backbone cannot
        exchange its rows' images)."""
        inputs = self.backbone.model_inputs(batch)
        if image_order is not None:
            inputs = self.backbone.permute_images(inputs, image_order)
            if inputs is None:
                return None
        hidden = self.backbone.hidden_states(**inputs)
        labels = batch["labels"][:, 1:]
        supervised = labels != IGNORE_INDEX
        # Logits only where a label exists: the full B×T×V tensor would dominate memory.
        states, targets = hidden[:, :-1][supervised], labels[supervised]
        loss_sum, correct = supervised_cross_entropy(
            self.backbone.output_embeddings(), states, targets, self.loss_chunk_size
        )
        return loss_sum / max(len(targets), 1), correct, batch["action_mask"][:, 1:][supervised]

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor | None:
        loss, correct, is_action = self.forward_loss(batch)
        if self._skip_nonfinite(loss):
            return None  # Lightning then skips backward and the optimizer step
        if is_action.any():
            self.train_token_acc(correct[is_action])  # forward: the step value and the running mean
        size = batch["input_ids"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=size)
        self.log(
            "train/action_token_acc", self.train_token_acc, on_step=True, on_epoch=False, batch_size=size
        )
        return loss

    def _skip_nonfinite(self, loss: torch.Tensor) -> bool:
        finite = bool(torch.isfinite(loss.detach()).all())
        if self._trainer is not None:  # every rank must skip together, or DDP's gradient all-reduce hangs
            finite = self.trainer.strategy.reduce_boolean_decision(finite, all=True)
        if finite:
            return False
        self.nonfinite_steps += 1
        self.log(
            "train/nonfinite_steps", float(self.nonfinite_steps), on_step=True, on_epoch=False, batch_size=1
        )
        if self.max_nonfinite_steps is not None and self.nonfinite_steps > self.max_nonfinite_steps:
            raise FloatingPointError(
                f"{self.nonfinite_steps} training steps had a non-finite loss (the last at global step "
                f"{self.global_step}), more than model.max_nonfinite_steps={self.max_nonfinite_steps}; lower the "
                "learning rate, check the data, or raise the limit"
            )
        warnings.warn(
            f"non-finite loss at global step {self.global_step}: step skipped "
            f"({self.nonfinite_steps} of at most model.max_nonfinite_steps={self.max_nonfinite_steps})",
            stacklevel=2,
        )
        return True

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        loss, correct, is_action = self.forward_loss(batch)
        size = batch["input_ids"].shape[0]
        self.val_loss.update(loss, weight=size)
        if is_action.any():
            self.val_token_acc.update(correct[is_action])
        self.log("val/loss", self.val_loss, prog_bar=True, batch_size=size)
        self.log("val/action_token_acc", self.val_token_acc, batch_size=size)
        self._vision_gap(batch, loss, size)
        if batch_idx < self.val_generate_batches:
            prompt = {k[len("prompt_") :]: v for k, v in batch.items() if k.startswith("prompt_")}
            vision = {k: batch[k] for k in self.backbone.vision_input_names if k in batch}
            chunks, parsed, _ = self.as_policy().generate_chunks({**prompt, **vision})
            target = batch["actions"].float().cpu().numpy()
            self.val_l1.update(torch.tensor(np.abs(chunks - target).mean(axis=(1, 2))))
            self.val_parse_failure.update(torch.tensor([float(p.failed) for p in parsed]))
            self.log("val/action_l1", self.val_l1, batch_size=size)
            self.log("val/parse_failure_rate", self.val_parse_failure, batch_size=size)

    def _vision_gap(self, batch: dict, loss: torch.Tensor, size: int) -> None:
        """``val/vision_gap``: the loss with every row given another row's (different) image, minus the true loss.

        About 0 means the model ignores what it sees: it writes the same actions whatever the cameras show,
        which teacher-forced token accuracy does not reveal but a closed-loop rollout does. Rows exchange images
        only with rows whose pictures differ (the validation loader mixes episodes in each batch); a batch where
        that is impossible is left out, and an epoch with no usable batch warns instead of logging. The value
        is logged once per epoch on every rank (``on_validation_epoch_end``), so a rank without a usable batch
        takes part in the synchronisation with weight 0.
        """
        rows = self.backbone.image_rows(self.backbone.model_inputs(batch)) if size > 1 else None
        order = None if rows is None else derangement_between_different(rows)
        if order is None:
            self._gap_skipped.append(
                "batches of one row"
                if size < 2
                else "rows whose images cannot be exchanged (different image sizes, or a backbone without "
                "permute_images)"
                if rows is None
                else "batches whose rows mostly show the same picture"
            )
            return
        shuffled = self.forward_loss(batch, image_order=order)
        self._gap_sum += float(shuffled[0] - loss) * size
        self._gap_weight += size

    def on_validation_epoch_start(self) -> None:
        self._gap_sum, self._gap_weight, self._gap_skipped = 0.0, 0, []

    def on_validation_epoch_end(self) -> None:
        totals = torch.tensor([self._gap_sum, float(self._gap_weight)])
        if self._trainer is not None:  # every rank sums, those without a usable batch too (weight 0)
            totals = self.trainer.strategy.reduce(totals.to(self.device), reduce_op="sum").cpu()
        gap_sum, weight = totals.tolist()
        self.vision_gap = gap_sum / weight if weight > 0 else None
        if self.vision_gap is not None:  # the same value on every rank (sync_dist averages equal values)
            self.log("val/vision_gap", self.vision_gap, prog_bar=True, sync_dist=True)
        elif self._gap_skipped:
            warnings.warn(
                f"val/vision_gap was not computed: no validation batch could swap images between rows, "
                f"only {sorted(set(self._gap_skipped))}; validate on several episodes with a batch size of 2 or "
                "more (data.val_episodes / data.val_source, data.batch_size)",
                stacklevel=2,
            )

    def configure_optimizers(self):
        params = [p for p in self.parameters() if p.requires_grad]
        optimizer = self.optimizer_factory(params)
        if self.scheduler_factory is None:
            return optimizer
        scheduler = self.scheduler_factory(optimizer, **self._schedule_length_of_the_run())
        self._check_schedule_covers_the_run(scheduler)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def _schedule_length_of_the_run(self) -> dict:
        """A schedule whose length the config leaves out (``OneCycleLR`` with ``total_steps`` null and no
        ``epochs``) spans the run: ``total_steps`` is the trainer's estimated optimizer steps."""
        # the factory is the partial that LightningCLI builds from the config, each constructor argument named
        given = getattr(self.scheduler_factory, "keywords", {})
        if "total_steps" not in given or given["total_steps"] is not None or given.get("epochs") is not None:
            return {}
        steps = self.trainer.estimated_stepping_batches
        if steps == float("inf"):
            raise ValueError(
                "model.lr_scheduler.init_args.total_steps is left out and the run has no end to take it from: "
                "set trainer.max_steps or trainer.max_epochs, or total_steps"
            )
        return {"total_steps": int(steps)}

    def _check_schedule_covers_the_run(self, scheduler) -> None:
        """A scheduler of fixed length (``OneCycleLR``'s ``total_steps``) raises at the first step past its end:
        refuse, before training, a run that the trainer will make longer than that."""
        total = getattr(scheduler, "total_steps", None)
        trainer = self._trainer
        if not isinstance(total, int) or trainer is None:
            return
        steps = trainer.estimated_stepping_batches
        if steps != float("inf") and steps > total:
            limit = (
                f"trainer.max_steps {trainer.max_steps}"
                if trainer.max_steps != -1
                else f"trainer.max_epochs {trainer.max_epochs} of {steps // max(trainer.max_epochs, 1)} "
                "optimizer steps each"
            )
            raise ValueError(
                f"model.lr_scheduler.init_args.total_steps is {total}, but the trainer will take {int(steps)} "
                f"optimizer steps ({limit}); {type(scheduler).__name__} cannot step past its end: set "
                f"model.lr_scheduler.init_args.total_steps to {int(steps)} or limit the run with "
                f"trainer.max_steps {total}"
            )

    # -- checkpoints ---------------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        spec = PolicySpec.of(self.backbone, self.representation, self._require_metadata())
        store_in_checkpoint(checkpoint, spec)
        checkpoint[NONFINITE_STEPS_KEY] = self.nonfinite_steps

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        if CHECKPOINT_KEY in checkpoint:
            self.metadata = spec_of_checkpoint(checkpoint, "the checkpoint being loaded").metadata
        self.nonfinite_steps = int(checkpoint.get(NONFINITE_STEPS_KEY, 0))


def derangement_between_different(rows: list[torch.Tensor]) -> list[int] | None:
    """An order in which row ``i`` gets the image of a row ``order[i]`` whose picture differs from its own, or
    None when the most frequent picture fills more than half the rows (then no such order exists)."""
    keys: list[int] = []
    for row in rows:
        match = next((keys[j] for j in range(len(keys)) if torch.equal(rows[j], row)), None)
        keys.append(len(set(keys)) if match is None else match)
    largest = max(keys.count(k) for k in set(keys))
    if 2 * largest > len(rows):
        return None
    by_picture = sorted(range(len(rows)), key=lambda i: keys[i])  # each picture's rows side by side
    order = [0] * len(rows)
    for position, row in enumerate(by_picture):
        order[row] = by_picture[(position + largest) % len(rows)]  # a shift past the largest group
    return order
