"""Progress of loops that can take more than a few seconds: rich bars on a terminal, periodic
one-line reports in a log (SLURM, nohup, CI).

On a terminal :func:`progress_bar` draws a transient rich bar. When stderr is not a terminal
it prints, every ``MERG3R_PROGRESS_SECONDS`` seconds (default 10; 0 disables) and when the loop
ends, one line such as ``  match: 1,200/4,950 pairs (24%), 38.1/s, ETA 1 m 38 s`` — nothing
for a loop that ends before the first interval.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator
from typing import TextIO

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

#: environment variable: seconds between progress lines in a log (0: none)
INTERVAL_ENV = "MERG3R_PROGRESS_SECONDS"
DEFAULT_INTERVAL_S = 10.0


def log_interval() -> float:
    """Seconds between progress lines when stderr is not a terminal (0: no lines)."""
    text = os.environ.get(INTERVAL_ENV, "").strip()
    if not text:
        return DEFAULT_INTERVAL_S
    try:
        return max(0.0, float(text))
    except ValueError:
        return DEFAULT_INTERVAL_S


def format_duration(seconds: float) -> str:
    """``42 s``, ``3 m 05 s``, ``2 h 07 m``."""
    s = max(0, round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} m {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} m"


def progress_line(description: str, done: int, total: int, elapsed: float, unit: str) -> str:
    """One progress line: done/total, percentage, rate and ETA (rate and ETA once known)."""
    head = f"  {description}: {done:,}/{total:,}{' ' + unit if unit else ''}"
    if total > 0:
        head += f" ({100 * done / total:.0f}%)"
    if done > 0 and elapsed > 0:
        rate = done / elapsed
        head += f", {rate:.3g}/s" if rate >= 1 else f", {elapsed / done:.3g} s each"
        if 0 < done < total:
            head += f", ETA {format_duration((total - done) / rate)}"
        elif done >= total:
            head += f", done in {format_duration(elapsed)}"
    return head


class LogProgress:
    """``update(done, total)`` that writes :func:`progress_line` to ``stream`` at most every
    ``interval`` seconds, and once more at the end when it wrote any line before."""

    def __init__(
        self,
        description: str,
        total: int,
        stream: TextIO,
        interval: float,
        unit: str = "",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.description, self.total, self.stream = description, total, stream
        self.interval, self.unit, self.clock = interval, unit, clock
        self.start = clock()
        self.last = self.start
        self.done = 0
        self.lines = 0

    def __call__(self, done: int, total: int) -> None:
        self.done, self.total = done, total
        now = self.clock()
        if self.interval > 0 and now - self.last >= self.interval and done < total:
            self._write(now)

    def finish(self) -> None:
        if self.lines:
            self._write(self.clock())

    def _write(self, now: float) -> None:
        line = progress_line(self.description, self.done, self.total, now - self.start, self.unit)
        print(line, file=self.stream, flush=True)
        self.last = now
        self.lines += 1


@contextlib.contextmanager
def progress_bar(
    description: str, total: int, unit: str = ""
) -> Iterator[Callable[[int, int], None]]:
    """Yield ``update(done, total)``: a rich bar on a terminal, periodic lines in a log."""
    if not sys.stderr.isatty():
        report = LogProgress(description, total, sys.stderr, log_interval(), unit)
        yield report
        report.finish()
        return
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, transient=True) as bar:
        task = bar.add_task(description, total=total)
        yield lambda done, tot: bar.update(task, completed=done, total=tot)
