"""`LiberoRolloutCallback`: closed-loop LIBERO success rate of the model being trained, at train epoch ends.

Configured under ``trainer.callbacks`` with ``class_path: callbacks.LiberoRolloutCallback``. Under DDP each
rank runs its own shard of the episodes (rank r takes episodes r, r + W, ...) and the counts are all-reduced.
"""

from __future__ import annotations

import logging

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback

from clap_lightning.progress import EpisodeProgress
from clap_lightning.sim.protocol import RolloutProtocol, episode_keys, shard, validate_selection
from clap_lightning.sim.rollout import EnvFactory, EpisodeResult, libero_env

log = logging.getLogger(__name__)


class LiberoRolloutCallback(Callback):
    """Evaluate the policy in the LIBERO simulator every ``every_n_epochs`` train epochs and log success.

    Logs ``rollout/success`` (all episodes), ``rollout/success/<suite>`` and
    ``rollout/success/<suite>/task_<id>``; with a ``WandbLogger`` also a per-task table and episode videos.
    The module must provide ``as_policy()`` (a `ChunkPolicy` sharing its weights).

    Args:
        suites: suites to roll out (LIBERO or LIBERO-PRO names, e.g. ``libero_spatial``, ``libero_goal_swap``).
        task_ids: task indices in every suite; None takes all.
        episodes_per_task: episodes per task (init states 0..n-1).
        every_n_epochs: roll out after every n-th train epoch.
        num_workers: simulator worker processes per rank (≈ 2 GB RAM each); 0 runs in the trainer process.
        record_video: record and log videos of up to ``max_videos`` episodes (renders every step: slow).
        max_videos: videos logged per rollout (rank 0's first episodes of distinct tasks).
        protocol: how episodes are run (``RolloutProtocol``, the one ``evaluate`` takes: seed, step limits,
            camera size, hard reset, ...); None is the standard protocol. For a cheaper training-time signal set
            ``hard_reset: false`` (≈ 0.3 s instead of ≈ 5.5 s per reset: same placements and first frames,
            physics equal up to the contact solver's last bits) and a smaller ``camera_size`` the data was
            recorded at. Its instruction convention, when not given, is the one the training data declares.
        worker_timeout_s: a worker silent this long while working is killed and its episode retried once.
        env_factory: advanced / tests: ``(suite, task_id, protocol) -> env`` instead of the LIBERO env.
    """

    def __init__(
        self,
        suites: list[str] = ["libero_spatial"],  # noqa: B006 (jsonargparse shows list defaults)
        task_ids: list[int] | None = None,
        episodes_per_task: int = 2,
        every_n_epochs: int = 1,
        num_workers: int = 1,
        record_video: bool = False,
        max_videos: int = 4,
        protocol: RolloutProtocol | None = None,
        worker_timeout_s: float = 600.0,
        env_factory: EnvFactory | None = None,
    ):
        validate_selection(list(suites), task_ids, episodes_per_task)
        if every_n_epochs < 1:
            raise ValueError(f"every_n_epochs must be >= 1, got {every_n_epochs}")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.suites, self.task_ids, self.episodes_per_task = list(suites), task_ids, episodes_per_task
        self.every_n_epochs, self.num_workers = every_n_epochs, num_workers
        self.record_video, self.max_videos = record_video, max_videos
        self.configured = protocol if protocol is not None else RolloutProtocol()
        self.protocol = self.configured.for_policy(None)  # settled per rollout from the module's metadata
        self.worker_timeout_s = worker_timeout_s
        self.env_factory = env_factory or libero_env
        self.last_results: list[EpisodeResult] = []
        self.last_metrics: dict[str, float] = {}

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or (trainer.current_epoch + 1) % self.every_n_epochs:
            return
        if not hasattr(pl_module, "as_policy"):
            raise TypeError(
                f"LiberoRolloutCallback needs {type(pl_module).__name__}.as_policy() returning a policy"
            )
        all_keys = episode_keys(self.suites, self.task_ids, self.episodes_per_task)
        keys = shard(all_keys, trainer.global_rank, trainer.world_size)
        video_keys = self._video_keys(keys) if self.record_video and trainer.global_rank == 0 else set()
        was_training = pl_module.training
        pl_module.eval()
        try:
            from clap_lightning.sim.workers import run_episodes

            policy = pl_module.as_policy()
            self._set_instruction(policy)
            # a bar where the trainer shows one (rank 0; not when its progress bar is off)
            shown = getattr(trainer, "progress_bar_callback", None) is not None and trainer.global_rank == 0
            title = f"rollout at epoch {trainer.current_epoch}"
            with EpisodeProgress(len(keys), title, enabled=shown) as bar:
                self.last_results = run_episodes(
                    keys,
                    self.protocol,
                    policy=policy,
                    num_workers=self.num_workers,
                    env_factory=self.env_factory,
                    record_video=bool(video_keys),
                    video_keys=video_keys,
                    on_result=lambda result: bar.update(result.success),
                    worker_timeout_s=self.worker_timeout_s,
                )
        finally:
            pl_module.train(was_training)
        self._log(trainer, pl_module, all_keys)

    def _set_instruction(self, policy) -> None:
        """Prompt like the training data: its declared convention unless one was given (then it must agree)."""
        from clap_lightning.sim.evaluate import check_instruction_convention

        trained = getattr(getattr(policy, "metadata", None), "instruction", None)
        self.protocol = self.configured.for_policy(trained)
        check_instruction_convention(policy, self.protocol)

    def _video_keys(self, keys: list[tuple[str, int, int]]) -> set:
        chosen, tasks = set(), set()
        for key in keys:
            if len(chosen) < self.max_videos and key[:2] not in tasks:
                chosen.add(key)
                tasks.add(key[:2])
        return chosen

    def _log(self, trainer: pl.Trainer, pl_module: pl.LightningModule, all_keys: list) -> None:
        from torchmetrics import MeanMetric, SumMetric

        device = pl_module.device
        groups: dict[str, list[bool]] = {"rollout/success": []}
        tasks = sorted({key[:2] for key in all_keys})
        for suite in self.suites:
            groups[f"rollout/success/{suite}"] = []
        for suite, task_id in tasks:
            groups[f"rollout/success/{suite}/task_{task_id}"] = []
        for result in self.last_results:
            for name in ("rollout/success", f"rollout/success/{result.suite}"):
                groups[name].append(result.success)
            groups[f"rollout/success/{result.suite}/task_{result.task_id}"].append(result.success)
        # every rank updates and computes the same metrics in the same order (each compute all-reduces)
        metrics: dict[str, float] = {}
        counts: dict[str, float] = {}
        for name, successes in groups.items():
            mean, total = MeanMetric().to(device), SumMetric().to(device)
            values = torch.tensor([float(s) for s in successes] or [0.0], device=device)
            weights = torch.ones_like(values) if successes else torch.zeros_like(values)
            mean.update(values, weights)
            total.update(torch.tensor(float(len(successes)), device=device))
            counts[name] = float(total.compute())
            metrics[name] = float(mean.compute()) if counts[name] else float("nan")
        self.last_metrics = metrics
        pl_module.log_dict({k: v for k, v in metrics.items() if counts[k]}, on_epoch=True, sync_dist=False)
        from lightning.pytorch.utilities import rank_zero_info

        per_suite = ", ".join(
            f"{suite} {metrics[f'rollout/success/{suite}']:.0%}"
            for suite in self.suites
            if counts[f"rollout/success/{suite}"]
        )
        # The vision gap beside the success: a blind model (gap ≈ 0) explains a 0 % success at once.
        gap = trainer.callback_metrics.get("val/vision_gap")
        seen = f", val/vision_gap {float(gap):.3f}" if gap is not None else ""
        rank_zero_info(
            f"rollout at epoch {trainer.current_epoch}: success {metrics['rollout/success']:.0%} over "
            f"{int(counts['rollout/success'])} episodes ({per_suite}){seen}"
        )
        if trainer.is_global_zero:
            self._log_wandb(trainer, metrics, counts, tasks)

    def _log_wandb(self, trainer: pl.Trainer, metrics: dict, counts: dict, tasks: list) -> None:
        from lightning.pytorch.loggers import WandbLogger

        loggers = [lg for lg in trainer.loggers if isinstance(lg, WandbLogger)]
        if not loggers:
            return
        import wandb

        from clap_lightning.sim.video import write_episode_video

        instructions = {r.key[:2]: r.instruction for r in self.last_results}
        table = wandb.Table(columns=["suite", "task_id", "instruction", "episodes", "success_rate"])
        for suite, task_id in tasks:
            name = f"rollout/success/{suite}/task_{task_id}"
            table.add_data(
                suite, task_id, instructions.get((suite, task_id), ""), int(counts[name]), metrics[name]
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
