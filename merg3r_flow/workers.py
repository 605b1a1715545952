"""Worker processes that do not outlive the process that started them."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from collections.abc import Iterator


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


@contextlib.contextmanager
def main_module_hidden() -> Iterator[None]:
    """For the block, a process started with multiprocessing's ``spawn`` does not run this
    process's main module again.

    ``spawn`` runs the parent's ``__main__`` (as ``__mp_main__``) in every child, so that
    functions defined there can be unpickled; for the ``merg3r`` console script that is the
    whole CLI (the stage specs and their pydantic models: about 0.3 s of imports per child, on
    the cores the parent and the other children need), which a worker whose functions all live
    in importable modules never uses. The child reads what to run from the main module's
    ``__file__`` and ``__spec__`` when it is started, so only processes started inside the
    block are affected: use it only for those whose targets, initializers and arguments are
    importable by module name.
    """
    main = sys.modules.get("__main__")
    if main is None:
        yield
        return
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if k in main.__dict__}
    main.__dict__.pop("__file__", None)
    main.__spec__ = None  # read as an attribute by multiprocessing: None, not absent
    try:
        yield
    finally:
        main.__dict__.pop("__file__", None)
        main.__dict__.update(saved)
