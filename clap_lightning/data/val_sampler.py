"""The validation order under DDP: batches are cut from the episode-mixing order first, then dealt to the ranks
whole, so every rank's batches mix episodes and layouts as one process's do (``val/vision_gap`` needs that)."""

from __future__ import annotations

from collections.abc import Iterator

from torch.utils.data import Dataset
from torch.utils.data.distributed import DistributedSampler


class WholeBatchSampler(DistributedSampler):
    """Rank ``r`` of ``W`` takes batches ``r, r + W, ...`` of ``order`` cut into ``batch_size`` rows, in order.

    Lightning's own ``DistributedSampler`` would give rank ``r`` every ``W``-th row of the order instead: with
    ``W`` layouts interleaved row by row, each rank would see one layout and no batch could swap images between
    layouts. Batches are whole, so the ranks together run exactly one process's batches; a rank left without
    one (fewer batches than ranks) runs batch ``r mod B`` again, so that every rank validates. The ranks' batch
    counts may differ by one (validation needs no collective per step; metrics are synchronised once, at the
    epoch's end). It subclasses ``DistributedSampler`` so that Lightning keeps it under DDP instead of wrapping
    it.

    Args:
        dataset: the map-style dataset ``order`` indexes.
        order: the dataset indices in validation order (``interleave_episodes``).
        batch_size: rows per batch (the loader's).
        num_replicas: number of data-parallel ranks.
        rank: this process's rank.
    """

    def __init__(
        self, dataset: Dataset, order: list[int], batch_size: int, num_replicas: int = 1, rank: int = 0
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"WholeBatchSampler batch_size must be >= 1, got {batch_size}")
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=False, drop_last=False)
        batches = [order[i : i + batch_size] for i in range(0, len(order), batch_size)]
        mine = batches[rank::num_replicas]
        if not mine and batches:
            mine = [batches[rank % len(batches)]]
        self.picks = [index for batch in mine for index in batch]

    def __iter__(self) -> Iterator[int]:
        return iter(self.picks)

    def __len__(self) -> int:
        return len(self.picks)
