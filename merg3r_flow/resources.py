"""Measure a stage's wall time, peak resident memory and peak GPU memory."""

from __future__ import annotations

import os
import resource
import sys
import threading
import time
from dataclasses import dataclass, field
from types import TracebackType

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def current_rss_bytes() -> int:
    """Resident set size of this process now (Linux /proc; falls back to the lifetime peak)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * _PAGE
    except OSError:
        return peak_rss_bytes_lifetime()


def peak_rss_bytes_lifetime() -> int:
    """Peak RSS of this process since it started."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024


@dataclass
class ResourceMonitor:
    """Context manager sampling RSS every ``interval`` seconds in a daemon thread.

    ``peak_rss_bytes`` is the largest sample (and at least the RSS at start and end), which
    measures the stage alone even when several stages run in one process.
    """

    interval: float = 0.05
    peak_rss_bytes: int = 0
    wall_time_s: float = 0.0
    peak_gpu_bytes: int | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _t0: float = 0.0

    def _sample(self) -> None:
        while not self._stop.wait(self.interval):
            self.peak_rss_bytes = max(self.peak_rss_bytes, current_rss_bytes())

    def __enter__(self) -> ResourceMonitor:
        self._t0 = time.perf_counter()
        self.peak_rss_bytes = current_rss_bytes()
        torch = sys.modules.get("torch")
        if torch is not None and torch.cuda.is_available() and torch.cuda.is_initialized():
            torch.cuda.reset_peak_memory_stats()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.peak_rss_bytes = max(self.peak_rss_bytes, current_rss_bytes())
        self.wall_time_s = time.perf_counter() - self._t0
        torch = sys.modules.get("torch")
        if torch is not None and torch.cuda.is_available() and torch.cuda.is_initialized():
            self.peak_gpu_bytes = int(torch.cuda.max_memory_allocated())
