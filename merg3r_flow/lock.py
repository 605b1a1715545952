"""A per-stage lock so two runs of one stage never write the same workspace at once.

The lock is an advisory ``flock`` on ``<stage>/.lock``. The kernel releases it when its owner
exits, however it exits (SIGKILL included), so a lock of a killed process is never in the way
and no liveness guess (pids, zombies, hostnames) is needed. The file stays in place and holds
the owner's host, pid and start time, only to name the owner in the error message.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from merg3r_flow.errors import READ_ONLY_ERRNOS, StageError


def _owner_text(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        owner = json.loads(os.read(fd, 4096).decode() or "{}")
    except (OSError, ValueError):
        owner = {}
    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(owner.get("since", 0)))
    return f"host {owner.get('host', '?')}, pid {owner.get('pid', '?')}, since {since}"


@contextlib.contextmanager
def stage_lock(path: Path, what: str, wait_s: float = 0.0) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` for the duration of the block.

    Args:
        path: the lock file (created when missing).
        what: names the locked thing in the error message.
        wait_s: how long to wait for another holder to let go (polling every 50 ms); 0 fails
            at once. Short critical sections that many processes enter together (the last
            step of a fanned-out stage, run by every job-array task) wait instead of failing.
    """
    writable = True
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        if exc.errno not in READ_ONLY_ERRNOS or not path.is_file():
            raise
        # a read-only workspace: a shared lock-free look is still possible (a fresh stage
        # needs no write); anything that writes fails later with the path named
        fd = os.open(path, os.O_RDONLY)
        writable = False
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise StageError(
                        f"{what} is already running on this workspace ({_owner_text(fd)}); "
                        "wait for it to finish"
                    ) from None
                time.sleep(0.05)
        if writable:
            os.ftruncate(fd, 0)
            info = {"host": socket.gethostname(), "pid": os.getpid(), "since": time.time()}
            os.pwrite(fd, json.dumps(info).encode(), 0)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
