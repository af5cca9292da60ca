"""``python -m clap_lightning record``: scripted-expert demonstrations recorded in LIBERO as LIBERO-format HDF5
files (``clap_lightning.recording.record``)."""

from __future__ import annotations

from clap_lightning.recording.config import DemoRecording


def record(
    output: str, recording: DemoRecording | None = None, overwrite: bool = False, progress: bool = True
) -> list[str]:
    """Record scripted-expert demonstrations in LIBERO, one LIBERO-format HDF5 file per task
    (``<output>/<suite>/<task_name>_demo.hdf5``); a file recorded with the same config is reused.

    Args:
        output: root folder of the dataset.
        recording: which demos and how (``--recording.suite``, ``--recording.init_states``,
            ``--recording.replay_bins``, ...; ``--recording.help`` lists them); None records the defaults.
        overwrite: record again even when a matching file exists.
        progress: show a progress bar over the episodes (expert passes and replays).

    Returns:
        The paths of the files, one per task.
    """
    from clap_lightning.recording.record import record_demos

    return record_demos(output, recording, overwrite=overwrite, progress=progress)
