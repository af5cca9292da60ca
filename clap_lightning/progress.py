"""One rich progress bar for everything that runs episodes: evaluate, the rollout callback, recording."""

from __future__ import annotations


class EpisodeProgress:
    """Episodes done of a total, successes so far, elapsed and remaining time (a no-op when disabled).

    Args:
        total: episodes to run, those already done included.
        title: what runs (e.g. ``LIBERO eval``).
        done: episodes already done (a resumed run).
        successes: successes among them.
        enabled: show the bar.
    """

    def __init__(
        self, total: int, title: str, done: int = 0, successes: int = 0, enabled: bool = True
    ) -> None:
        self.total, self.title, self.done, self.successes, self.enabled = (
            total,
            title,
            done,
            successes,
            enabled,
        )
        self._bar = None

    def description(self) -> str:
        rate = f"{100 * self.successes / self.done:.1f} %" if self.done else "-"
        return f"{self.title} · success {self.successes}/{self.done} ({rate})"

    def __enter__(self) -> EpisodeProgress:
        if self.enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._bar = Progress(
                "{task.description}",
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
            )
            self._bar.start()
            self._task = self._bar.add_task(self.description(), total=self.total, completed=self.done)
        return self

    def update(self, success: bool, count: int = 1) -> None:
        """``count`` more episodes done, all with outcome ``success``."""
        self.done += count
        self.successes += count if success else 0
        if self._bar is not None:
            self._bar.update(self._task, advance=count, description=self.description())

    def extend(self, count: int) -> None:
        """``count`` more episodes to run than first thought (e.g. replays of the successful expert passes)."""
        self.total += count
        if self._bar is not None:
            self._bar.update(self._task, total=self.total)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.stop()
