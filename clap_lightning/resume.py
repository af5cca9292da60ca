"""Exactly resumable training data: a seeded, rank-sharded sampler and a DataLoader Lightning checkpoints.

Lightning restores model, optimizer, scheduler and loop counters, but a plain DataLoader restarts its epoch
from the first batch with a fresh random order. ``ResumableDataLoader`` implements ``state_dict`` /
``load_state_dict`` (Lightning stores them in the checkpoint's ``loops.fit_loop.state_dict.combined_loader``)
so ``fit --ckpt_path last`` continues mid-epoch with the batch the interrupted run would have seen next.

Every random draw of the data pipeline is a function of (seed, epoch, position), not of a process-wide
random stream: the order comes from ``seed + epoch``, each sample's augmentation runs under its own torch
seed, and each batch's masking generator is seeded from its first sample. Results therefore do not depend on
``num_workers``, persistent workers or where the run was interrupted.
"""

from __future__ import annotations

import logging
import random
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.distributed import DistributedSampler

log = logging.getLogger(__name__)

_MASK64 = (1 << 63) - 1


def sample_seed(seed: int, epoch: int, index: int) -> int:
    """The torch seed of one sample's augmentation: distinct per (seed, epoch, dataset index)."""
    return int(np.random.SeedSequence([seed, epoch, index]).generate_state(2, np.uint64)[0]) & _MASK64


class ResumableSampler(DistributedSampler):
    """A shuffled (or ordered) sampler whose order depends only on ``seed`` and the epoch, and which can
    start mid-epoch.

    It subclasses ``DistributedSampler`` so that Lightning keeps it under DDP instead of wrapping it; it
    shards by rank itself (the permutation is the same on every rank, each rank takes every
    ``num_replicas``-th index, padded like ``DistributedSampler``). It yields ``(index, sample_seed)`` pairs
    for ``SeededDataset``.

    Args:
        dataset: the map-style dataset (only its length is used).
        seed: seed of the order and of the per-sample augmentation seeds.
        shuffle: random order per epoch; False keeps the dataset order.
        num_replicas: number of data-parallel ranks.
        rank: this process's rank.
    """

    def __init__(
        self, dataset: Dataset, seed: int = 0, shuffle: bool = True, num_replicas: int = 1, rank: int = 0
    ) -> None:
        super().__init__(
            dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=False
        )
        self.start = 0  # samples of this rank's shard to skip in the current epoch (set when resuming)

    def indices(self) -> list[int]:
        """This rank's indices of the current epoch, in order."""
        n = len(self.dataset)
        if self.shuffle:
            order = torch.randperm(
                n, generator=torch.Generator().manual_seed(self.seed + self.epoch)
            ).tolist()
        else:
            order = list(range(n))
        if self.total_size > n:  # pad so that every rank gets the same number of samples
            order += (order * (self.total_size // max(n, 1) + 1))[: self.total_size - n]
        return order[self.rank : self.total_size : self.num_replicas]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        picks = self.indices()[self.start :]
        self.start = 0
        return iter([(i, sample_seed(self.seed, self.epoch, i)) for i in picks])


class SeededDataset(Dataset):
    """Fetches ``dataset[index]`` under the torch seed the sampler chose for it, leaving the caller's global
    random state untouched (with ``num_workers=0`` the fetch runs in the training process)."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item: tuple[int, int]) -> dict:
        index, seed = item
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            sample = self.dataset[index]
        return {**sample, "_seed": seed}


class SeededCollate:
    """Runs the collator with its masking generator seeded from the batch's first sample (picklable)."""

    def __init__(self, collate_fn) -> None:
        self.collate_fn = collate_fn

    def __call__(self, samples: list[dict]) -> dict:
        seeds = [s.pop("_seed") for s in samples]
        # The collator draws masking randomness from a lazily created generator; give it one per batch
        # so the batch does not depend on what earlier batches (or another worker) drew.
        if hasattr(self.collate_fn, "reseed"):
            self.collate_fn.reseed(seeds[0])
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seeds[0])
            return self.collate_fn(samples)


class ResumableDataLoader(DataLoader):
    """A training DataLoader that Lightning saves and restores mid-epoch.

    ``state_dict()`` records the epoch, the batches this epoch already delivered and the process's random
    states (torch, CUDA, numpy, python; the model's own randomness, e.g. dropout, draws from them);
    ``load_state_dict()`` makes the next epoch iteration skip those batches without loading them.

    Args:
        dataset: the training dataset.
        batch_size: samples per batch on this rank.
        seed: seed of the order and the augmentation.
        shuffle: random order per epoch.
        num_replicas: data-parallel ranks (the sampler shards by rank).
        rank: this process's rank.
        collate_fn: the batch collator.
        num_workers: worker processes.
        persistent_workers: keep workers between epochs.
    """

    def __init__(
        self,
        dataset: Dataset,
        batch_size: int,
        seed: int = 0,
        shuffle: bool = True,
        num_replicas: int = 1,
        rank: int = 0,
        collate_fn=None,
        num_workers: int = 0,
        persistent_workers: bool = False,
    ) -> None:
        sampler = ResumableSampler(dataset, seed=seed, shuffle=shuffle, num_replicas=num_replicas, rank=rank)
        super().__init__(
            SeededDataset(dataset),
            batch_size=batch_size,
            sampler=sampler,
            collate_fn=SeededCollate(collate_fn) if collate_fn is not None else None,
            num_workers=num_workers,
            persistent_workers=persistent_workers and num_workers > 0,
            drop_last=False,
        )
        self.delivered = 0  # batches delivered in the current epoch
        self._resume: dict[str, Any] | None = None

    def __iter__(self) -> Iterator:
        # A generator: nothing runs until the first batch is requested, i.e. after Lightning has called
        # ``set_epoch`` on the sampler (it creates the iterator before that).
        return self._batches()

    def _batches(self) -> Iterator:
        sampler: ResumableSampler = self.sampler
        self.delivered = 0
        if self._resume is not None:
            resume, self._resume = self._resume, None
            _set_random_states(resume.get("random"))
            if resume["epoch"] == sampler.epoch and int(resume["batches"]) < len(self):
                self.delivered = int(resume["batches"])
                sampler.start = self.delivered * self.batch_size
            elif not (resume["epoch"] < sampler.epoch and int(resume["batches"]) >= len(self)):
                log.warning(
                    "the checkpoint's data position is for epoch %d but training resumes at epoch %d; "
                    "starting this epoch from its first batch",
                    resume["epoch"],
                    sampler.epoch,
                )
        for batch in super().__iter__():
            self.delivered += 1
            yield batch

    def state_dict(self) -> dict[str, Any]:
        sampler: ResumableSampler = self.sampler
        return {
            "epoch": sampler.epoch,
            "batches": self.delivered,
            "seed": sampler.seed,
            "batch_size": self.batch_size,
            "num_replicas": sampler.num_replicas,
            "random": _random_states(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        sampler: ResumableSampler = self.sampler
        for key, now in (
            ("seed", sampler.seed),
            ("batch_size", self.batch_size),
            ("num_replicas", sampler.num_replicas),
        ):
            if key in state and state[key] != now:
                log.warning(
                    "resuming with data %s=%s but the checkpoint was written with %s=%s: the data order "
                    "after the resume point differs from the interrupted run's",
                    key,
                    now,
                    key,
                    state[key],
                )
        self._resume = dict(state)


def _random_states() -> dict[str, Any]:
    """The process's random states as tensors and lists (checkpoints load with ``weights_only``)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    states: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
        "python": [version, list(internal), gauss_next],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state()
    return states


def _set_random_states(states: dict[str, Any] | None) -> None:
    if not states:
        return
    torch.set_rng_state(states["torch"])
    kind, keys, pos, has_gauss, gauss = states["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
    version, internal, gauss_next = states["python"]
    random.setstate((version, tuple(internal), gauss_next))
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state(states["cuda"])


_CKPT_ALIASES = ("last", "best", "hpc")
# What marks a folder as one checkpoint: Lightning's FSDP / model-parallel sharded checkpoints keep their
# non-sharded state in meta.pt, torch.distributed.checkpoint writes .metadata, DeepSpeed a "latest" tag file.
_FOLDER_CHECKPOINT_MARKS = ("meta.pt", ".metadata", "latest")


def is_folder_checkpoint(path) -> bool:
    """Whether ``path`` is a checkpoint saved as a folder (sharded FSDP, distributed or DeepSpeed)."""
    from pathlib import Path

    path = Path(path)
    return path.is_dir() and any((path / mark).is_file() for mark in _FOLDER_CHECKPOINT_MARKS)


def check_ckpt_path(ckpt_path: str | None, trainer=None) -> None:
    """Fail before any model loading when ``--ckpt_path`` names no checkpoint: a missing path, a folder that is
    not a folder checkpoint (``is_folder_checkpoint``), naming the checkpoints found near it, or a file (or, for
    ``last``, a ``last.ckpt``) that is truncated (``UnreadableFileError``).

    ``last`` without a checkpoint stays Lightning's warning (the same command starts and resumes a job);
    remote URLs and registry names are left to Lightning.
    """
    from pathlib import Path

    from clap_lightning.spec import check_checkpoint_file

    if ckpt_path == "last":  # the file Lightning resumes from: a truncated one is named, not unzipped
        for callback in getattr(trainer, "checkpoint_callbacks", []) or []:
            last = Path(getattr(callback, "dirpath", None) or ".") / "last.ckpt"
            if getattr(callback, "dirpath", None) and last.is_file():
                check_checkpoint_file(last)
    if (
        ckpt_path is None
        or ckpt_path in _CKPT_ALIASES
        or "://" in str(ckpt_path)
        or str(ckpt_path).startswith("registry:")
    ):
        return
    path = Path(ckpt_path).expanduser()
    if path.is_file():
        check_checkpoint_file(path)
        return
    if is_folder_checkpoint(path):
        return
    folders = {path} if path.is_dir() else {path.parent}
    for callback in getattr(trainer, "checkpoint_callbacks", []) or []:
        if getattr(callback, "dirpath", None):
            folders.add(Path(callback.dirpath))
    found = sorted(
        str(p)
        for folder in folders
        if folder.is_dir()
        for p in folder.glob("*.ckpt")
        if p.is_file() or is_folder_checkpoint(p)
    )
    hint = (
        f"; checkpoints found: {', '.join(found[:10])}"
        if found
        else "; no checkpoint in " + ", ".join(sorted(str(f) for f in folders))
    )
    what = (
        f"is a folder but no checkpoint (none of {', '.join(_FOLDER_CHECKPOINT_MARKS)} in it)"
        if path.is_dir()
        else "does not exist"
    )
    raise SystemExit(f"--ckpt_path {str(ckpt_path)!r} {what}{hint} (or pass --ckpt_path last)")
