"""`LiberoRolloutCallback`: closed-loop LIBERO success rate of the model being trained, at train epoch ends.

Configured under ``trainer.callbacks`` with ``class_path: callbacks.LiberoRolloutCallback``. Under DDP each
rank runs its own shard of the episodes (rank r takes episodes r, r + W, ...); the episodes' records are
gathered and summarized as ``evaluate`` summarizes its results file (``clap_lightning.sim.summary``).
"""

from __future__ import annotations

import logging

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback

from clap_lightning.policy_interface import ChunkPolicy, check_chunk_policy
from clap_lightning.progress import EpisodeProgress
from clap_lightning.sim.protocol import (
    RolloutProtocol,
    episode_keys,
    select_init_states,
    settle_protocol,
    shard,
    validate_selection,
)
from clap_lightning.sim.rollout import EnvFactory, EpisodeResult, libero_env

log = logging.getLogger(__name__)


class LiberoRolloutCallback(Callback):
    """Evaluate the policy in the LIBERO simulator every ``every_n_epochs`` train epochs and log success.

    Logs ``rollout/success`` (all episodes), ``rollout/success/<suite>`` and
    ``rollout/success/<suite>/task_<id>``; with a ``WandbLogger`` also a per-task table and episode videos.
    The module must provide ``as_policy()`` (a ``policy_interface.ChunkPolicy`` sharing its weights).

    Args:
        suites: suites to roll out (LIBERO or LIBERO-PRO names, e.g. ``libero_spatial``, ``libero_goal_swap``, the
            generated ``libero_goal_env`` or ``libero_goal+env+swap``: built and checked once at ``setup``).
        task_ids: task indices in every suite; None takes all.
        episodes_per_task: episodes per task, from init states ``0 .. n - 1``; None: 2, or ``init_states``.
        init_states: the init states of every task instead, a list (``[30, 31]``) or a range ``"30:50"``
            (30 .. 49; quoted in YAML, which reads a bare 30:50 as the number 1850); episode ``i`` starts from
            init state ``i`` and the ``i``-th placement of the seeded stream, as in ``evaluate``.
        every_n_epochs: roll out after every n-th train epoch.
        num_workers: simulator worker processes per rank (≈ 2 GB RAM each); 0 runs in the trainer process.
        record_video: record and log videos of up to ``max_videos`` episodes (renders every step: slow).
        max_videos: videos logged per rollout (rank 0's first episodes of distinct tasks).
        protocol: how episodes are run (``RolloutProtocol``, the one ``evaluate`` takes: seed, step limits,
            camera size, hard reset, ...); None is the standard protocol. For a cheaper training-time signal set
            ``hard_reset: false`` (cheaper per reset, timed in docs/performance.md: same placements and first
            frames, physics equal up to the contact solver's last bits) and a smaller ``camera_size`` the data was
            recorded at. It is settled with the policy as ``evaluate`` settles it (``settle_protocol``): its
            instruction convention, when not given, is the one the training data declares.
        worker_timeout_s: a worker silent this long while working is killed and its episode retried once.
        keep_workers: keep the simulator processes and their envs alive between rollouts (they hold their
            memory through training, ≈ 2 GB each); later rollouts then start no process and build no env.
            False starts and stops them at every rollout.
        env_factory: advanced / tests: ``(suite, task_id, protocol) -> env`` instead of the LIBERO env.
    """

    def __init__(
        self,
        suites: list[str] = ["libero_spatial"],  # noqa: B006 (jsonargparse shows list defaults)
        task_ids: list[int] | None = None,
        episodes_per_task: int | None = None,
        init_states: list[int] | str | int | None = None,
        every_n_epochs: int = 1,
        num_workers: int = 1,
        record_video: bool = False,
        max_videos: int = 4,
        protocol: RolloutProtocol | None = None,
        worker_timeout_s: float = 600.0,
        keep_workers: bool = True,
        env_factory: EnvFactory | None = None,
    ):
        self.init_states = select_init_states(init_states, episodes_per_task, default=2)
        validate_selection(list(suites), task_ids, self.init_states)
        if every_n_epochs < 1:
            raise ValueError(f"every_n_epochs must be >= 1, got {every_n_epochs}")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.suites, self.task_ids = list(suites), task_ids
        self.every_n_epochs, self.num_workers = every_n_epochs, num_workers
        self.record_video, self.max_videos = record_video, max_videos
        self.configured = protocol if protocol is not None else RolloutProtocol()
        self.protocol = settle_protocol(self.configured)  # settled again per rollout with the module's policy
        self.worker_timeout_s, self.keep_workers = worker_timeout_s, keep_workers
        self._pool, self._pool_settings = None, None
        self.env_factory = env_factory or libero_env
        self.last_results: list[EpisodeResult] = []
        self.last_metrics: dict[str, float] = {}
        self.generated: dict[str, dict] = {}

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        """Build and check the generated LIBERO-PRO suites before training (``validity.prepare_suites``: once for
        every rank, under the cache's lock), so a rollout never waits on them and a bad one fails first."""
        if stage != "fit" or self.env_factory is not libero_env:
            return
        from clap_lightning.sim.validity import prepare_suites

        keys = episode_keys(self.suites, self.task_ids, self.init_states)
        self.generated = prepare_suites(keys, self.protocol, progress=trainer.is_global_zero)

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or (trainer.current_epoch + 1) % self.every_n_epochs:
            return
        if not hasattr(pl_module, "as_policy"):
            raise TypeError(
                f"LiberoRolloutCallback needs {type(pl_module).__name__}.as_policy() returning a policy"
            )
        all_keys = episode_keys(self.suites, self.task_ids, self.init_states)
        keys = shard(all_keys, trainer.global_rank, trainer.world_size)
        video_keys = self._video_keys(keys) if self.record_video and trainer.global_rank == 0 else set()
        was_training = pl_module.training
        pl_module.eval()
        try:
            from clap_lightning.sim.workers import run_episodes

            policy = check_chunk_policy(pl_module.as_policy(), f"{type(pl_module).__name__}.as_policy()")
            self._settle_protocol(policy)
            # a bar where the trainer shows one (rank 0; not when its progress bar is off)
            shown = getattr(trainer, "progress_bar_callback", None) is not None and trainer.global_rank == 0
            title = f"rollout at epoch {trainer.current_epoch}"
            with EpisodeProgress(len(keys), title, enabled=shown) as bar:

                def on_result(result: EpisodeResult) -> None:
                    bar.update(result.success)

                if self.num_workers == 0:
                    self.last_results = run_episodes(
                        keys,
                        self.protocol,
                        policy=policy,
                        num_workers=0,
                        env_factory=self.env_factory,
                        record_video=bool(video_keys),
                        video_keys=video_keys,
                        on_result=on_result,
                    )
                else:
                    self.last_results = self._worker_pool(video_keys).run(keys, policy, on_result)
        finally:
            pl_module.train(was_training)
        self._log(trainer, pl_module)

    def _worker_pool(self, video_keys: set):
        """The pool of this rollout: the kept one when its protocol and videos are this rollout's, else a new one."""
        from clap_lightning.sim.workers import WorkerPool

        settings = (self.protocol, frozenset(video_keys))
        if self._pool is None or self._pool_settings != settings:
            self.close_workers()
            self._pool = WorkerPool(
                self.num_workers,
                self.protocol,
                self.env_factory,
                record_video=bool(video_keys),
                video_keys=video_keys,
                worker_timeout_s=self.worker_timeout_s,
                keep_workers=self.keep_workers,
            )
            self._pool_settings = settings
        return self._pool

    def close_workers(self) -> None:
        """Stop the kept simulator processes (the next rollout starts new ones)."""
        if self._pool is not None:
            self._pool.close()
        self._pool, self._pool_settings = None, None

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        self.close_workers()

    def _settle_protocol(self, policy: ChunkPolicy) -> None:
        """Run ``policy`` under the protocol ``evaluate`` would (its training data's instruction convention unless
        one was given, then they must agree; a horizon that covers the executed steps)."""
        self.protocol = settle_protocol(self.configured, policy)

    def _video_keys(self, keys: list[tuple[str, int, int]]) -> set:
        chosen, tasks = set(), set()
        for key in keys:
            if len(chosen) < self.max_videos and key[:2] not in tasks:
                chosen.add(key)
                tasks.add(key[:2])
        return chosen

    def _log(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        from lightning.pytorch.utilities import rank_zero_info

        from clap_lightning.sim.summary import summarize

        validity = {suite: entry["tasks"] for suite, entry in self.generated.items()}
        summary = summarize(_gathered([result.record() for result in self.last_results], trainer), validity)
        rates = {"rollout/success": summary["overall"]}
        rates |= {f"rollout/success/{suite}": row for suite, row in summary["suites"].items()}
        rates |= {f"rollout/success/{t['suite']}/task_{t['task_id']}": t for t in summary["tasks"]}
        # every rank has every record, so every rank logs the same values
        metrics = {name: row["success_rate"] for name, row in rates.items() if row["episodes"]}
        self.last_metrics = metrics
        pl_module.log_dict(metrics, on_epoch=True, sync_dist=False)
        suites = summary["suites"]
        per_suite = ", ".join(f"{s} {suites[s]['success_rate']:.0%}" for s in self.suites if s in suites)
        # The vision gap beside the success: a blind model (gap ≈ 0) explains a 0 % success at once.
        gap = trainer.callback_metrics.get("val/vision_gap")
        seen = f", val/vision_gap {float(gap):.3f}" if gap is not None else ""
        overall = summary["overall"]
        rank_zero_info(
            f"rollout at epoch {trainer.current_epoch}: success {overall['success_rate'] or 0.0:.0%} over "
            f"{overall['episodes']} episodes ({per_suite}){seen}"
        )
        if trainer.is_global_zero:
            self._log_wandb(trainer, summary)

    def _log_wandb(self, trainer: pl.Trainer, summary: dict) -> None:
        from lightning.pytorch.loggers import WandbLogger

        loggers = [lg for lg in trainer.loggers if isinstance(lg, WandbLogger)]
        if not loggers:
            return
        import wandb

        from clap_lightning.sim.video import write_episode_video

        table = wandb.Table(columns=["suite", "task_id", "instruction", "episodes", "success_rate"])
        for task in summary["tasks"]:
            table.add_data(
                task["suite"], task["task_id"], task["instruction"], task["episodes"], task["success_rate"]
            )
        payload = {"rollout/tasks": table}
        for result in self.last_results:
            if result.video is not None:
                path = write_episode_video(result)
                caption = f"{result.suite} task {result.task_id} ep {result.episode}: " + (
                    "success" if result.success else "failure"
                )
                payload[f"rollout/video/{result.suite}_task{result.task_id}"] = wandb.Video(
                    path, caption=caption
                )
        for logger in loggers:
            logger.experiment.log(payload | {"trainer/global_step": trainer.global_step})


def _gathered(records: list[dict], trainer: pl.Trainer) -> list[dict]:
    """Every rank's episode records, on every rank (this rank's alone outside DDP)."""
    import torch.distributed as dist

    if trainer.world_size < 2 or not (dist.is_available() and dist.is_initialized()):
        return records
    gathered: list = [None] * trainer.world_size
    dist.all_gather_object(gathered, records)
    return [record for part in gathered for record in part]
