"""Demonstrations recorded in the LIBERO simulator by the scripted expert, recorded once and cached."""

from __future__ import annotations

from pathlib import Path

from clap_lightning.data.libero_hdf5 import LiberoHdf5Source
from clap_lightning.plugins import records_init_args
from clap_lightning.sim.instruction import TASK_LANGUAGE
from clap_lightning.template import ActionUnits


@records_init_args
class SimulatorDemoSource(LiberoHdf5Source):
    """LIBERO-format HDF5 files recorded here by the scripted expert (no dataset download needed).

    The first use records the episodes (minutes: rendering dominates); later uses find the files cached
    under ``root`` with a matching recording config and start at once.

    Args:
        root: folder of the recorded dataset.
        suite: LIBERO suite to record from.
        task_ids: tasks to record.
        init_states: init-state indices to record (one episode each; failed episodes are dropped).
        camera_size: camera frame height and width.
        max_steps: step limit of an expert episode.
        seed: env seed.
        instruction: ``task_language`` (LIBERO's ``task.language``, as the standard evaluation prompts) or
            ``bddl`` (the ``problem_info`` text the files store); see `LiberoHdf5Source`.
        action_noise: DART noise on the executed translation (see ``record_demos``); 0 records the expert as is.
        after_success: steps recorded after each demo's success (the expert's release and retreat; see
            ``record_demos``); 0 ends the demos at success.
        replay_bins: K > 0 re-records each demo by executing its actions binned to K bins (see
            ``record_demos``), so a policy writing K-bin integers (the representation's ``num_bins``) that
            reproduces them meets exactly the recorded observations; 0 stores the expert's actions.
        num_workers: processes recording the rendered episodes (see ``record_demos``); not part of the
            recording's identity.
    """

    def __init__(
        self,
        root: str = "data/simulator_demos",
        suite: str = "libero_spatial",
        task_ids: list[int] = [0],  # noqa: B006 - shown as the default by jsonargparse; never mutated
        init_states: list[int] = [0, 1],  # noqa: B006
        camera_size: int = 128,
        max_steps: int = 300,
        seed: int = 7,
        instruction: str = TASK_LANGUAGE,
        action_noise: float = 0.0,
        after_success: int = 0,
        replay_bins: int = 0,
        num_workers: int = 1,
    ) -> None:
        self.root, self.suite, self.task_ids, self.init_states = (
            root,
            suite,
            list(task_ids),
            list(init_states),
        )
        self.camera_size, self.max_steps, self.seed = camera_size, max_steps, seed
        self.action_noise, self.after_success, self.replay_bins = action_noise, after_success, replay_bins
        self.num_workers = num_workers
        super().__init__([str(Path(root) / suite)], units=ActionUnits(), instruction=instruction)

    def check(self) -> None:
        """Validate the suite, task ids and init states (no env is built; the recording happens in training)."""
        from clap_lightning.sim.record import _task_info

        if self.after_success < 0:
            raise ValueError(f"data.source.after_success must be >= 0, got {self.after_success}")
        if self.replay_bins < 0:
            raise ValueError(f"data.source.replay_bins must be >= 0, got {self.replay_bins}")
        _task_info(self.suite, self.task_ids, self.init_states)

    def resolved_files(self) -> list[Path]:
        if getattr(self, "_recorded", None) is None:
            self._recorded = self._record()
        return self._recorded

    def _record(self) -> list[Path]:
        from clap_lightning.sim.record import record_demos

        paths = record_demos(
            self.root,
            suite=self.suite,
            task_ids=self.task_ids,
            init_states=self.init_states,
            camera_size=self.camera_size,
            max_steps=self.max_steps,
            seed=self.seed,
            action_noise=self.action_noise,
            after_success=self.after_success,
            replay_bins=self.replay_bins,
            num_workers=self.num_workers,
        )
        return [Path(p) for p in paths]
