"""The LightningDataModule: episode sources → chunk datasets, action statistics, and the data's metadata."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import lightning as L
import numpy as np
from torch.utils.data import DataLoader

from clap_lightning.actions import ActionFormat, ActionStats
from clap_lightning.data.dataset import ChunkDataset
from clap_lightning.data.source import EpisodeSource
from clap_lightning.observation import ImagePreprocessing
from clap_lightning.spec import DataMetadata

log = logging.getLogger(__name__)


class ActionChunkDataModule(L.LightningDataModule):
    """Demonstration episodes cut into action chunks.

    It serves a VLA module (the trainer's): the chunks are as long as the module's representation's action format
    says (``Representation.action_format``, the one owner of the horizon and the bins), and the batches are
    tokenized by the module's collator (it owns the backbone's processor and the representation), so the same
    data serves every backbone and representation.

    Args:
        source: the training episodes (e.g. ``clap_lightning.data.LiberoHdf5Source``).
        val_source: separate validation episodes; when None, the last ``val_episodes`` episodes of ``source``
            are held out.
        val_episodes: episodes of ``source`` held out for validation when ``val_source`` is None (0 with no
            ``val_source``: no validation, and no ``val/*`` metric; ``validate`` then refuses to run).
        val_per_task: ``val_episodes`` counts per task (the episodes sharing an instruction): the last
            ``val_episodes`` episodes of every task are held out, so each task is validated (LIBERO: one task per
            file, the paper configs hold out 2 of its 50 demonstrations).
        image: the image preprocessing shared by training, rollouts and the server.
        batch_size: samples per batch on each device.
        num_workers: DataLoader worker processes.
        stats_file: JSON file with ``min``/``max`` lists to use instead of statistics computed from ``source``.
        cache_stats: cache computed statistics in ``action_stats.json`` beside the data.
        val_max_samples: cap on validation samples (spread evenly over the held-out steps); None for all.
        seed: seed of the training order and augmentation; with it the training batches depend only on
            (seed, epoch, position), so ``fit --ckpt_path last`` resumes mid-epoch exactly.
        train_stride: train on every n-th step of each episode, from its first (1: every step). With the
            action horizon it gives exactly the observations a chunked policy is queried with when it replays a
            demonstration (the quickstart: memorise three demos, then act from their init states).
        state: write the robot's proprioceptive state into the prompt after the instruction, binned like the
            actions with its own min/max (``State: 8 integers``; LIBERO: eef position, axis-angle, gripper).
            Not part of the paper's recipe (images and instruction only); the checkpoint records it, and the
            policy then needs ``Observation.state`` (the simulator and the server's ``state`` field give it).
        state_noise: std of Gaussian noise on the training states, per unit of each dimension's range (0.005 ≈
            5 bins), against a policy that keys on exact bins (closed-loop states are never exactly a demo's).
        state_bins: bins of each state dimension in the prompt (None: the representation's ``num_bins``).
            Coarser bins let nearby states write the same integers, so a state off the demos still reads as
            one the model was trained on (50: about 5 mm of LIBERO's eef workspace per bin).
    """

    def __init__(
        self,
        source: EpisodeSource,
        val_source: EpisodeSource | None = None,
        val_episodes: int = 0,
        val_per_task: bool = False,
        image: ImagePreprocessing = ImagePreprocessing(),  # noqa: B008 - a config value, shown by --help
        batch_size: int = 16,
        num_workers: int = 4,
        stats_file: str | None = None,
        cache_stats: bool = True,
        val_max_samples: int | None = 256,
        seed: int = 0,
        train_stride: int = 1,
        state: bool = False,
        state_noise: float = 0.0,
        state_bins: int | None = None,
    ) -> None:
        super().__init__()
        if train_stride < 1:
            raise ValueError(f"data.train_stride must be positive, got {train_stride}")
        if batch_size < 1:
            raise ValueError(f"data.batch_size must be positive, got {batch_size}")
        if val_episodes < 0:
            raise ValueError(f"data.val_episodes must be >= 0, got {val_episodes}")
        self.source, self.val_source, self.val_episodes = source, val_source, val_episodes
        self.val_per_task = val_per_task
        self.image, self.batch_size, self.num_workers = image, batch_size, num_workers
        self.stats_file, self.cache_stats, self.val_max_samples = stats_file, cache_stats, val_max_samples
        if state_noise < 0 or (state_noise > 0 and not state):
            raise ValueError(f"data.state_noise={state_noise} needs data.state: true and a value >= 0")
        if state_bins is not None and (not state or state_bins < 2):
            raise ValueError(f"data.state_bins={state_bins} needs data.state: true and at least 2 bins")
        self.seed, self.train_stride, self.state, self.state_noise = seed, train_stride, state, state_noise
        self.state_bins = state_bins
        self._state_stats: ActionStats | None = None
        self.collate_fns: dict[str, object] = {}
        self._stats: ActionStats | None = None
        self._splits: tuple[list[int], list[int]] | None = None

    # -- the module served -----------------------------------------------------------------------------
    def _served(self):
        """The VLA module of this datamodule's trainer (None when it is used alone)."""
        module = self.trainer.lightning_module if self.trainer is not None else None
        return module if hasattr(module, "representation") and hasattr(module, "collator") else None

    def action_format(self) -> ActionFormat:
        """The action format the chunks are cut for: the served module's representation's."""
        module = self._served()
        if module is None:
            raise ValueError(
                "the action format (the chunks' length) is the model's representation's, but this datamodule is not "
                "attached to a VLA module's trainer: build its datasets with dataset(train, action_format)"
            )
        return module.representation.action_format

    def check_action_grid(self, action_format: ActionFormat) -> None:
        """Refuse sources whose demos' actions lie on another bin grid than ``action_format``'s (``replay_bins`` of
        a ``SimulatorDemoSource``); checked before the demos are recorded."""
        for key, source in (("source", self.source), ("val_source", self.val_source)):
            replay_bins = getattr(source, "replay_bins", 0)
            if replay_bins and replay_bins != action_format.num_bins:
                raise ValueError(
                    f"data.{key}.replay_bins={replay_bins} puts the demos' actions on a {replay_bins}-bin grid, "
                    f"but model.representation writes {action_format.num_bins} bins: set them equal"
                )

    # -- metadata -------------------------------------------------------------------------------------
    def metadata(self) -> DataMetadata:
        convention = getattr(self.source, "instruction_convention", None)
        if self.val_source is not None:
            other = getattr(self.val_source, "instruction_convention", None)
            if other != convention:
                raise ValueError(
                    f"data.source follows the instruction convention {convention!r} but data.val_source "
                    f"follows {other!r}; set both sources' instruction option to the same value"
                )
        return DataMetadata(
            self.action_stats(),
            self.source.units,
            self.image,
            instruction=convention,
            state_stats=self.state_stats() if self.state else None,
            state_bins=self.state_bins,
            camera_size=self.source.camera_size(),
        )

    def _state_range(self) -> np.ndarray:
        stats = self.state_stats()
        return np.asarray(stats.max, dtype=np.float64) - np.asarray(stats.min, dtype=np.float64)

    def state_stats(self) -> ActionStats:
        """Min/max of the robot state over every episode of ``source`` and ``val_source`` (binned like the
        actions, 0..num_bins, in the prompt)."""
        if self._state_stats is None:
            sources = [self.source] + ([self.val_source] if self.val_source is not None else [])
            states = [s.states(e) for s in sources for e in range(len(s.episodes()))]
            dims = {x.shape[1] for x in states}
            if len(dims) != 1:
                raise ValueError(f"data.state: the episodes' states have different dimensions {sorted(dims)}")
            self._state_stats = ActionStats.from_actions(np.concatenate(states))
        return self._state_stats

    def action_stats(self) -> ActionStats:
        if self._stats is None:
            self._stats = self._load_or_compute_stats()
        return self._stats

    def _load_or_compute_stats(self) -> ActionStats:
        if self.stats_file is not None:
            path = Path(self.stats_file)
            if not path.is_file():
                raise FileNotFoundError(f"data.stats_file {self.stats_file!r} does not exist")
            try:
                return ActionStats.load(path)
            except ValueError as error:
                raise ValueError(f"data.stats_file {self.stats_file!r}: {error}") from error
        declared = getattr(self.source, "declared_stats", None)  # statistics shipped with the dataset
        if callable(declared) and (stats := declared()) is not None:
            return stats
        train, _ = self.splits()
        sources = [self.source] + ([self.val_source] if self.val_source is not None else [])
        fingerprint = hashlib.sha256("|".join(s.fingerprint() for s in sources).encode()).hexdigest()[:16]
        cache = self._stats_cache_path()
        if cache is not None and cache.is_file():
            try:
                cached = json.loads(cache.read_text())
                if cached.get("fingerprint") == fingerprint:
                    return ActionStats.from_dict(cached)
            except (ValueError, OSError):
                log.warning("ignoring unreadable statistics cache %s", cache)
        # Statistics over every episode of the source and of val_source (held-out ones too): the bins must cover
        # all the data that is encoded, validation included.
        all_actions = np.concatenate([s.actions(e) for s in sources for e in range(len(s.episodes()))])
        stats = ActionStats.from_actions(all_actions)
        if cache is not None:
            try:
                cache.write_text(json.dumps({"fingerprint": fingerprint, **stats.to_dict()}, indent=2))
            except OSError as error:
                log.warning("could not cache action statistics at %s: %s", cache, error)
        return stats

    def _stats_cache_path(self) -> Path | None:
        if not self.cache_stats:
            return None
        files = getattr(self.source, "resolved_files", None)
        if files is None:
            return None
        resolved = files()
        return resolved[0].parent / "action_stats.json" if resolved else None

    def splits(self) -> tuple[list[int], list[int]]:
        """The training and the held-out episode indices of ``source``."""
        if self._splits is None:
            episodes = self.source.episodes()
            count = len(episodes)
            if self.val_source is not None:
                self._splits = (list(range(count)), [])
            elif self.val_per_task:
                tasks: dict[str, list[int]] = {}
                for index, episode in enumerate(episodes):
                    tasks.setdefault(episode.instruction, []).append(index)
                for task, ids in tasks.items():
                    if self.val_episodes >= len(ids):
                        raise ValueError(
                            f"data.val_episodes={self.val_episodes} with data.val_per_task leaves no training "
                            f"episode of the task {task!r} (it has {len(ids)}, e.g. {episodes[ids[0]].name})"
                        )
                held = {i for ids in tasks.values() for i in ids[len(ids) - self.val_episodes :]}
                self._splits = ([i for i in range(count) if i not in held], sorted(held))
            else:
                if self.val_episodes >= count:
                    raise ValueError(
                        f"data.val_episodes={self.val_episodes} leaves no training episode (the source has {count})"
                    )
                cut = count - self.val_episodes
                self._splits = (list(range(cut)), list(range(cut, count)))
        return self._splits

    # -- Lightning hooks ------------------------------------------------------------------------------
    def setup(self, stage: str | None = None) -> None:
        if (module := self._served()) is not None:
            self.check_action_grid(module.representation.action_format)  # before the statistics record demos
        self.action_stats()  # validates the data and fixes the statistics before any training
        if self.state:
            self.state_stats()
        if self.val_source is not None:
            self.val_source.episodes()

    def dataset(self, train: bool, action_format: ActionFormat | None = None) -> ChunkDataset:
        """The training (``train``) or the validation samples, their chunks ``action_format.horizon`` long.

        Args:
            train: the training split (augmented, ``train_stride``) or the validation one.
            action_format: the format the chunks are cut for; None: the served module's (``action_format()``).
        """
        action_format = self.action_format() if action_format is None else action_format
        self.check_action_grid(action_format)
        horizon = action_format.horizon
        train_ids, val_ids = self.splits()
        if train:
            return ChunkDataset(
                self.source,
                train_ids,
                horizon,
                self.image,
                train=True,
                stride=self.train_stride,
                state=self.state,
                state_noise=self.state_noise,
                state_range=self._state_range() if self.state_noise > 0 else None,
            )
        if self.val_source is not None:
            source, ids = self.val_source, list(range(len(self.val_source.episodes())))
        else:
            source, ids = self.source, val_ids
        return ChunkDataset(source, ids, horizon, self.image, train=False, state=self.state)

    def _collate(self, split: str):
        if split not in self.collate_fns:
            module = self._served()
            if module is None:
                raise RuntimeError(
                    "ActionChunkDataModule needs collate_fns set, or a trainer with a VLA module"
                )
            self.collate_fns[split] = module.collator(train=split == "train")
        return self.collate_fns[split]

    def train_dataloader(self) -> DataLoader:
        from clap_lightning.resume import ResumableDataLoader

        trainer = self.trainer
        return ResumableDataLoader(
            self.dataset(train=True),
            batch_size=self.batch_size,
            seed=self.seed,
            num_replicas=trainer.world_size if trainer is not None else 1,
            rank=trainer.global_rank if trainer is not None else 0,
            num_workers=self.num_workers,
            collate_fn=self._collate("train"),
            persistent_workers=self.num_workers > 0,
        )

    def val_dataloader(self) -> DataLoader | list:
        dataset = self.dataset(train=False)
        if len(dataset) == 0:
            return self._no_validation()
        from clap_lightning.data.val_sampler import WholeBatchSampler

        picks = list(range(len(dataset)))
        if self.val_max_samples is not None and len(dataset) > self.val_max_samples:
            spread = np.linspace(0, len(dataset) - 1, self.val_max_samples).round().astype(int)
            picks = sorted(set(spread.tolist()))
        # Episodes in turn, and files in turn among them, so that each batch mixes episodes and, with several
        # files (tasks, layouts), files (``val/vision_gap`` swaps images between its rows); under DDP each rank
        # takes whole batches of that order
        files = {e: name.rsplit(":", 1)[0] for e, name in dataset.names.items()}
        order = interleave_episodes([dataset.index[i] for i in picks], picks, files)
        trainer = self.trainer
        sampler = WholeBatchSampler(
            dataset,
            order,
            self.batch_size,
            num_replicas=trainer.world_size if trainer is not None else 1,
            rank=trainer.global_rank if trainer is not None else 0,
        )
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            sampler=sampler,
            num_workers=self.num_workers,
            collate_fn=self._collate("val"),
        )

    def _no_validation(self) -> list:
        """No validation data: ``validate`` fails, ``fit`` says once that no ``val/*`` metric will be logged."""
        why = (
            "data.val_source has no episodes"
            if self.val_source is not None
            else f"data.val_episodes={self.val_episodes} holds out no episode of data.source"
        )
        hint = "set data.val_episodes (with data.val_per_task: true, per task) or data.val_source"
        trainer = self.trainer
        if trainer is not None and trainer.state.fn == "validate":
            raise ValueError(f"validate: the validation set is empty ({why}); {hint}")
        if trainer is not None and trainer.limit_val_batches != 0:
            from lightning.pytorch.utilities import rank_zero_warn

            rank_zero_warn(f"no validation data ({why}): no val/* metric is logged; {hint}")
        return []


def interleave_episodes(
    keys: list[tuple[int, int]], items: list[int], files: dict[int, str] | None = None
) -> list[int]:
    """``items`` (whose ``(episode, step)`` are ``keys``) reordered to take each episode in turn: the first step of
    every episode, then the second of every episode, and so on; deterministic. With ``files`` (episode → the file
    or dataset it comes from) the episodes of each round take the files in turn too: the first episode of every
    file, then the second of every file, and so on."""
    order: dict[int, tuple] = {}
    if files is not None:
        seen: dict[str, int] = {}
        groups: dict[str, int] = {}
        for episode in sorted({e for e, _ in keys}):
            group = files[episode]
            groups.setdefault(group, len(groups))
            order[episode] = (seen.get(group, 0), groups[group], episode)
            seen[group] = seen.get(group, 0) + 1
    rank: dict[int, int] = {}
    places = []
    for (episode, _), item in zip(keys, items, strict=True):
        places.append((rank.get(episode, 0), order.get(episode, (episode,)), item))
        rank[episode] = rank.get(episode, 0) + 1
    return [item for _, _, item in sorted(places)]
