"""Progress of the long offline commands (``pumhil compare``, ``--figures``, ``sweep-latency``).

On a terminal a rich progress bar; otherwise (a pipe, a CI log) one plain line per finished
item. Always on stderr: stdout keeps only the command's results (tables, markdown), so that
it can be piped or parsed as before.
"""

from __future__ import annotations

import sys
import time
from typing import IO, Any

__all__ = ["Reporter"]


def _is_tty(stream: IO[str]) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


class Reporter:
    """A ``progress(done, total, item)`` callback (``pumhil.offline.compare.Progress``) for
    one phase of work named ``what``. Use it as a context manager: the bar is closed on exit."""

    def __init__(self, what: str, stream: IO[str] | None = None, tty: bool | None = None):
        self.what = what
        self.stream = stream if stream is not None else sys.stderr
        self.tty = _is_tty(self.stream) if tty is None else tty
        self.t0 = time.monotonic()
        self._bar: Any = None
        self._task: Any = None

    def __call__(self, done: int, total: int, item: str) -> None:
        if self.tty:
            self._rich(done, total, item)
            return
        elapsed = time.monotonic() - self.t0
        if done == 0:
            line = f"{self.what}: {total} to do"
        else:
            line = f"{self.what}: {done}/{total} {item} ({elapsed:.0f} s)"
        print(line, file=self.stream, flush=True)

    def _rich(self, done: int, total: int, item: str) -> None:
        if self._bar is None:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                                 TextColumn("{task.fields[item]}"),
                                 console=Console(file=self.stream), transient=False)
            self._bar.start()
            self._task = self._bar.add_task(self.what, total=total, item="")
        self._bar.update(self._task, completed=done, total=total, item=item)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def __enter__(self) -> Reporter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

