"""Demonstrations recorded in the LIBERO simulator by the scripted expert, recorded once and cached."""

from __future__ import annotations

from pathlib import Path

from clap_lightning.data.libero_hdf5 import LiberoHdf5Source
from clap_lightning.plugins import records_init_args
from clap_lightning.recording.config import DemoRecording
from clap_lightning.sim.instruction import TASK_LANGUAGE
from clap_lightning.template import ActionUnits


@records_init_args
class SimulatorDemoSource(LiberoHdf5Source):
    """LIBERO-format HDF5 files recorded here by the scripted expert (no dataset download needed).

    The first use records the episodes (minutes: rendering dominates); later uses find the files cached
    under ``root`` with a matching recording config and start at once.

    Args:
        root: folder of the recorded dataset.
        recording: which demos and how (``DemoRecording``: suite, task ids, init states, camera size, step
            limit, seed, DART noise, steps after success, binned replays, processes), the ``record`` command's
            options; None records its defaults.
        instruction: ``task_language`` (LIBERO's ``task.language``, as the standard evaluation prompts) or
            ``bddl`` (the ``problem_info`` text the files store); see `LiberoHdf5Source`.
    """

    def __init__(
        self,
        root: str = "data/simulator_demos",
        recording: DemoRecording | None = None,
        instruction: str = TASK_LANGUAGE,
    ) -> None:
        self.root = root
        self.recording = recording if recording is not None else DemoRecording()
        super().__init__(
            [str(Path(root) / suite) for suite in self.recording.suites],
            units=ActionUnits(),
            instruction=instruction,
        )

    @property
    def replay_bins(self) -> int:
        """The recording's action grid (0: the expert's own actions), checked against the representation's."""
        return self.recording.replay_bins

    def check(self) -> None:
        """Validate the suite, task ids and init states (no env is built; the recording happens in training)."""
        self.recording.check()

    def resolved_files(self) -> list[Path]:
        if getattr(self, "_recorded", None) is None:
            from clap_lightning.recording.record import record_demos

            self._recorded = [Path(p) for p in record_demos(self.root, self.recording)]
        return self._recorded
