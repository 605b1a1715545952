"""A per-stage lock file so two runs of one stage never write the same workspace at once.

The lock is created with O_EXCL and holds the owner's host, pid and start time. A lock whose
owner process is gone (same host, pid not alive) is stale: it is cleared and taken over.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from merg3r_flow.errors import StageError


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _try_create(path: Path) -> bool:
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        json.dump({"host": socket.gethostname(), "pid": os.getpid(), "since": time.time()}, f)
    return True


@contextlib.contextmanager
def stage_lock(path: Path, what: str) -> Iterator[None]:
    """Hold ``path`` as an exclusive lock for the duration of the block."""
    path.parent.mkdir(parents=True, exist_ok=True)
    for _attempt in range(3):
        if _try_create(path):
            break
        try:
            owner = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            owner = None  # being written this instant, or truncated by a crash
        if owner is None:
            if path.exists() and time.time() - path.stat().st_mtime > 5:
                path.unlink(missing_ok=True)
            else:
                time.sleep(0.2)
            continue
        same_host = owner.get("host") == socket.gethostname()
        if same_host and not _alive(int(owner.get("pid", -1))):
            path.unlink(missing_ok=True)  # stale lock of a killed process
            continue
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(owner.get("since", 0)))
        raise StageError(
            f"{what} is already running on this workspace (host {owner.get('host')}, pid "
            f"{owner.get('pid')}, since {since}); wait for it, or delete {path} if that process "
            "is gone"
        )
    else:
        raise StageError(f"could not take the lock {path}; delete it if no run is in progress")
    try:
        yield
    finally:
        path.unlink(missing_ok=True)
