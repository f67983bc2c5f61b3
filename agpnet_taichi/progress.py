"""A progress bar on stderr (rich's), or nothing, shared by the rollouts and the learners."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class ProgressBar:
    """A rich progress bar of ``total`` steps (episodes, epochs, updates) on stderr, or nothing when ``show`` is
    false; the context gives ``advance()``."""

    def __init__(self, show: bool, description: str, total: int):
        self.show, self.description, self.total = bool(show), description, total
        self._progress = None

    def __enter__(self):
        if not self.show:
            return lambda: None
        self._progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                  TimeElapsedColumn(), TimeRemainingColumn(), console=Console(stderr=True))
        self._progress.__enter__()
        task = self._progress.add_task(self.description, total=self.total)
        return lambda: self._progress.advance(task)

    def __exit__(self, *exc):
        if self._progress is not None:
            self._progress.__exit__(*exc)
        return False
