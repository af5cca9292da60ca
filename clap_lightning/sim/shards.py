"""Episodes across processes (``torchrun``, ``srun``, a DDP trainer): each rank runs its shard, then every rank's
records are gathered (``Shards.gather``).

``evaluate``'s ranks meet in a ``gloo`` process group (so it works on CPUs and GPUs alike); each writes its
episodes to its own resumable part file beside the output (``<stem>.part<rank>.json``), and rank 0 merges the
gathered records into the output and removes the part files. An interrupted run resumes from the output and any
part files left, whatever the number of ranks the next run has. Rank ``r`` of ``W`` takes episodes
``r, r + W, ...`` (``protocol.shard``), in ``evaluate`` and in the rollout callback alike.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

BARRIER_TIMEOUT = timedelta(hours=72)
"""How long a rank that finished its shard waits for the others (an evaluation can run for days)."""
_OWN_GROUP: list[bool] = []  # whether this module set up the process group (and so tears it down)


@dataclass(frozen=True)
class Shards:
    """This process's place among the evaluation processes.

    Args:
        rank: this process's index.
        size: number of processes.
        local_rank: index on this machine (picks the GPU).
    """

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @classmethod
    def from_environment(cls) -> Shards:
        """``torchrun``'s ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK``, else ``srun``'s step variables, else alone."""
        env = os.environ
        if "RANK" in env and "WORLD_SIZE" in env:
            return cls(int(env["RANK"]), int(env["WORLD_SIZE"]), int(env.get("LOCAL_RANK", 0)))
        # SLURM_STEP_NUM_TASKS is set by srun for its tasks (a batch script's own shell is one process, not a shard)
        if "SLURM_PROCID" in env and int(env.get("SLURM_STEP_NUM_TASKS", "1")) > 1:
            return cls(
                int(env["SLURM_PROCID"]), int(env["SLURM_STEP_NUM_TASKS"]), int(env.get("SLURM_LOCALID", 0))
            )
        return cls()

    @property
    def distributed(self) -> bool:
        return self.size > 1

    def part_path(self, output: str | Path, rank: int | None = None) -> Path:
        path = Path(output)
        return path.with_name(f"{path.stem}.part{self.rank if rank is None else rank}.json")

    def part_paths(self, output: str | Path) -> list[Path]:
        """Every part file beside ``output`` (this run's and any an earlier run with other ranks left)."""
        path = Path(output)
        return sorted(path.parent.glob(f"{path.stem}.part*.json"))

    def join(self) -> None:
        """Meet the other ranks (the first call sets up the ``gloo`` group from ``MASTER_ADDR`` / ``MASTER_PORT``)."""
        import torch.distributed as dist

        self._group()
        dist.barrier()

    def gather(self, items: list) -> list:
        """Every rank's ``items``, on every rank, rank by rank (this process's alone when it is alone); over the
        caller's process group (a DDP trainer's) when there is one, else the ``gloo`` group ``join`` sets up."""
        if not self.distributed:
            return list(items)
        import torch.distributed as dist

        self._group()
        gathered: list = [None] * self.size
        dist.all_gather_object(gathered, items)
        return [item for part in gathered for item in part]

    def _group(self) -> None:
        import torch.distributed as dist

        if not dist.is_initialized():
            missing = [name for name in ("MASTER_ADDR", "MASTER_PORT") if name not in os.environ]
            if missing:
                raise RuntimeError(
                    f"evaluate runs as rank {self.rank} of {self.size} but {' and '.join(missing)} "
                    "is not set: torchrun sets them; under srun export MASTER_ADDR (the first node) and MASTER_PORT"
                )
            dist.init_process_group(
                "gloo", init_method="env://", rank=self.rank, world_size=self.size, timeout=BARRIER_TIMEOUT
            )
            _OWN_GROUP.append(True)

    def leave(self) -> None:
        """Tear down the process group if ``join`` set it up (a caller's own group stays)."""
        import torch.distributed as dist

        if _OWN_GROUP and dist.is_initialized():
            dist.destroy_process_group()
            _OWN_GROUP.clear()
