"""The error of a file that exists but cannot be read as what it should be (truncated, corrupt): the CLI prints
its message, which names the file and what to do, instead of the reading library's traceback."""

from __future__ import annotations


class UnreadableFileError(ValueError):
    """A checkpoint, results file or demonstration file that is truncated or corrupt.

    Args:
        path: the file.
        what: what it should be (``checkpoint``, ``results file``, ``HDF5 demonstration file``).
        error: what the reading library said (its first line is kept).
        remedy: what to do about it.
    """

    def __init__(self, path, what: str, error: BaseException, remedy: str) -> None:
        said = (str(error).strip().splitlines() or [type(error).__name__])[0]
        super().__init__(
            f"{what} {str(path)!r} cannot be read, it is truncated or corrupt ({said}); {remedy}"
        )
        self.path = str(path)
