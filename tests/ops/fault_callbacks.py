"""A callback that signals its own training process at a chosen step, for the fault tests' subprocesses."""

from __future__ import annotations

import os
import signal as signals

from lightning.pytorch.callbacks import Callback


class SignalAt(Callback):
    """Sends ``signal`` (``SIGKILL``, ``SIGTERM``) to this process before step ``step + 1`` starts, i.e. after step
    ``step``'s checkpoint was written, as a scheduler's kill or preemption notice would land mid-epoch.

    Args:
        step: the last optimizer step before the signal.
        signal: the signal's name.
    """

    def __init__(self, step: int, signal: str = "SIGKILL") -> None:
        self.step, self.signal = step, getattr(signals, signal)
        self.sent = False

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step == self.step and not self.sent:
            self.sent = True
            os.kill(os.getpid(), self.signal)
