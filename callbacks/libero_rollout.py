"""`LiberoRolloutCallback`: closed-loop LIBERO success rate of the model being trained, at train epoch ends.

Configured under ``trainer.callbacks`` with ``class_path: callbacks.LiberoRolloutCallback``. The episodes run
through ``evaluate``'s driver (``sim.evaluate.run_selection``): under DDP each rank runs its shard (rank r takes
episodes r, r + W, ...), and the gathered records are summarized as ``evaluate`` summarizes its results file
(``clap_lightning.results.summary``).
"""

from __future__ import annotations

import logging

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback

from clap_lightning.policy.interface import check_chunk_policy
from clap_lightning.sim.protocol import EpisodeSelection, RolloutProtocol, settle_protocol
from clap_lightning.sim.rollout import EnvFactory, EpisodeResult, libero_env
from clap_lightning.sim.workers import EpisodeWorkers

log = logging.getLogger(__name__)

ROLLOUT_SELECTION = EpisodeSelection(suites=["libero_spatial"], episodes_per_task=2)
"""The callback's selection when none is given: every task of libero_spatial from init states 0 and 1."""


class LiberoRolloutCallback(Callback):
    """Evaluate the policy in the LIBERO simulator every ``every_n_epochs`` train epochs and log success.

    Logs ``rollout/success`` (all episodes), ``rollout/success/<suite>`` and
    ``rollout/success/<suite>/task_<id>``; with a ``WandbLogger`` also a per-task table and episode videos.
    The module must provide ``as_policy()`` (a ``policy.interface.ChunkPolicy`` sharing its weights).

    Args:
        selection: the episodes (``EpisodeSelection``, the one ``evaluate`` takes: suites, task ids, episodes per
            task or init states; LIBERO or LIBERO-PRO names, e.g. ``libero_spatial``, ``libero_goal_swap``, the
            generated ``libero_goal_env`` or ``libero_goal+env+swap``: built and checked once at ``setup``),
            given as a ``selection:`` mapping. None: ``ROLLOUT_SELECTION``, libero_spatial from init states 0
            and 1. A given selection's fields left out mean what they mean everywhere: every task, every init
            state (50 per task), so a training-time rollout names its ``episodes_per_task``.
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
        selection: EpisodeSelection | None = None,
        every_n_epochs: int = 1,
        num_workers: int = 1,
        record_video: bool = False,
        max_videos: int = 4,
        protocol: RolloutProtocol | None = None,
        worker_timeout_s: float = 600.0,
        keep_workers: bool = True,
        env_factory: EnvFactory | None = None,
    ):
        if every_n_epochs < 1:
            raise ValueError(f"every_n_epochs must be >= 1, got {every_n_epochs}")
        self.selection = selection if selection is not None else ROLLOUT_SELECTION
        self.workers = EpisodeWorkers(num_workers, keep=keep_workers, worker_timeout_s=worker_timeout_s)
        self.every_n_epochs = every_n_epochs
        self.record_video, self.max_videos = record_video, max_videos
        self.configured = protocol if protocol is not None else RolloutProtocol()
        # settled again at each rollout, with the module's policy
        self.protocol = settle_protocol(self.configured)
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

        self.generated = prepare_suites(self.selection.keys(), self.protocol, progress=trainer.is_global_zero)

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or (trainer.current_epoch + 1) % self.every_n_epochs:
            return
        if not hasattr(pl_module, "as_policy"):
            raise TypeError(
                f"LiberoRolloutCallback needs {type(pl_module).__name__}.as_policy() returning a policy"
            )
        from clap_lightning.sim.evaluate import EvaluatedPolicy, run_selection
        from clap_lightning.sim.shards import Shards

        was_training = pl_module.training
        pl_module.eval()
        try:
            policy = check_chunk_policy(pl_module.as_policy(), f"{type(pl_module).__name__}.as_policy()")
            ran = run_selection(
                # the module's own policy, loaded already: it declares what the protocol is settled with
                EvaluatedPolicy({"kind": "model"}, declared=policy, load=lambda local_rank: policy),
                self.selection,
                self.configured,
                self.workers,
                Shards(trainer.global_rank, trainer.world_size),
                self.env_factory,
                self.record_video,
                self.max_videos,
                title=f"rollout at epoch {trainer.current_epoch}",
                # a bar where the trainer shows one (not when its progress bar is off)
                progress=getattr(trainer, "progress_bar_callback", None) is not None,
            )
        finally:
            pl_module.train(was_training)
        self.protocol, self.last_results = ran.protocol, ran.results
        self._log(trainer, pl_module, ran.records)

    def close_workers(self) -> None:
        """Stop the kept simulator processes (the next rollout starts new ones)."""
        self.workers.close()

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        self.close_workers()

    def _log(self, trainer: pl.Trainer, pl_module: pl.LightningModule, records: list[dict]) -> None:
        """Log the success of every rank's episode ``records`` (every rank has them all)."""
        from lightning.pytorch.utilities import rank_zero_info

        from clap_lightning.results.summary import summarize

        validity = {suite: entry["tasks"] for suite, entry in self.generated.items()}
        summary = summarize(records, validity)
        rates = {"rollout/success": summary["overall"]}
        rates |= {f"rollout/success/{suite}": row for suite, row in summary["suites"].items()}
        rates |= {f"rollout/success/{t['suite']}/task_{t['task_id']}": t for t in summary["tasks"]}
        # every rank has every record, so every rank logs the same values
        metrics = {name: row["success_rate"] for name, row in rates.items() if row["episodes"]}
        self.last_metrics = metrics
        pl_module.log_dict(metrics, on_epoch=True, sync_dist=False)
        suites = summary["suites"]
        per_suite = ", ".join(
            f"{s} {suites[s]['success_rate']:.0%}" for s in self.selection.suites if s in suites
        )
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
