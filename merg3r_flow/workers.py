"""Worker processes that do not outlive the process that started them."""

from __future__ import annotations

import os
import threading
import time


def exit_with_parent(parent: int, every_s: float = 0.5) -> None:
    """In a worker process: end it (``os._exit(1)``) once ``parent`` is no longer its parent
    (killed, e.g. by SIGKILL or the OOM killer), checked every ``every_s`` seconds by a daemon
    thread. An idle pool worker waits on a task queue that it holds both ends of, and a busy one
    would finish a unit for nobody: neither would otherwise see the parent go. Whatever the
    worker was writing is abandoned, which the atomic store makes safe."""
    threading.Thread(target=_watch, args=(parent, every_s), daemon=True).start()


def _watch(parent: int, every_s: float) -> None:
    while os.getppid() == parent:
        time.sleep(every_s)
    os._exit(1)
