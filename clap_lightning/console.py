"""Third-party console noise, silenced or said once: robosuite's macro-file warnings, LIBERO's task-order line,
transformers' kernel-fallback warnings (one line with the hint to install the ``gpu`` extra), Lightning's
advertisement for its cloud logger and a deprecation inside Lightning that its users cannot act on."""

from __future__ import annotations

import contextlib
import io
import logging
import sys

ROBOSUITE_NOISE = (
    "No private macro file found",
    "It is recommended to use a private macro file",
    "setup_macros.py",
)
LIBERO_NOISE = "[info] Applying task order index"
LIGHTNING_NOISE = ("try installing [litlogger]",)
LIGHTNING_DEPRECATION = r"`isinstance\(treespec, LeafSpec\)` is deprecated"
KERNEL_FALLBACK = "is falling back to its reference PyTorch implementation"
KERNEL_HINT = (
    "Qwen3.5's DeltaNet layers run transformers' reference PyTorch path (flash-linear-attention / causal-conv1d "
    "are not installed or do not support this device); on a GPU install them: pip install -e '.[gpu]'"
)


class _DropMessages(logging.Filter):
    def __init__(self, fragments: tuple[str, ...]) -> None:
        super().__init__()
        self.fragments = fragments

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(fragment in message for fragment in self.fragments)


class _KernelFallbackOnce(logging.Filter):
    """Lets the first kernel-fallback warning through as :data:`KERNEL_HINT`, drops the others."""

    def __init__(self) -> None:
        super().__init__()
        self.said = False

    def filter(self, record: logging.LogRecord) -> bool:
        if KERNEL_FALLBACK not in record.getMessage():
            return True
        if self.said:
            return False
        self.said = True
        record.msg, record.args = KERNEL_HINT, ()
        return True


def _has_filter(logger: logging.Logger, kind: type) -> bool:
    return any(isinstance(existing, kind) for existing in logger.filters)


def quiet_robosuite() -> None:
    """Drop robosuite's three macro-file lines (printed at its import, in every process); call before importing it."""
    logger = logging.getLogger("robosuite_logs")
    if not _has_filter(logger, _DropMessages):
        logger.addFilter(_DropMessages(ROBOSUITE_NOISE))


def quiet_lightning() -> None:
    """Drop Lightning's cloud-logger tip (printed by every fit) and its internal pytree deprecation warning."""
    import warnings

    logger = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    if not _has_filter(logger, _DropMessages):
        logger.addFilter(_DropMessages(LIGHTNING_NOISE))
    warnings.filterwarnings("ignore", message=LIGHTNING_DEPRECATION)


def quiet_kernel_fallbacks() -> None:
    """Say transformers' DeltaNet kernel fallbacks once, with the install hint, instead of once per kernel."""
    logger = logging.getLogger("transformers.integrations.hub_kernels")
    if not _has_filter(logger, _KernelFallbackOnce):
        logger.addFilter(_KernelFallbackOnce())


class _LineFilter(io.TextIOBase):
    def __init__(self, target, prefix: str) -> None:
        self.target, self.prefix, self.pending = target, prefix, ""

    def write(self, text: str) -> int:
        self.pending += text
        *lines, self.pending = self.pending.split("\n")
        for line in lines:
            if not line.startswith(self.prefix):
                self.target.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        if self.pending and not self.pending.startswith(self.prefix):
            self.target.write(self.pending)
        self.pending = ""
        self.target.flush()


@contextlib.contextmanager
def without_libero_task_order_line():
    """Drop the ``[info] Applying task order index ...`` line LIBERO prints for every benchmark it builds."""
    stream = _LineFilter(sys.stdout, LIBERO_NOISE)
    with contextlib.redirect_stdout(stream):
        try:
            yield
        finally:
            stream.flush()
