"""The project's user-facing errors.

A ``UserError`` is something the user can fix (a missing file, a bad parameter, an artifact of
the wrong schema). The CLI prints its message as one line and exits non-zero; ``--verbose``
adds the traceback. Anything else is a bug and is shown with its traceback.
"""

from __future__ import annotations

import errno
from contextvars import ContextVar
from typing import Any


class UserError(Exception):
    """An error the user can fix. The message names the culprit and the fix, in one line."""

    exit_code: int = 2


class ConfigError(UserError):
    """A configuration file or parameter is invalid."""


class InputError(UserError):
    """Input data (images, reference cameras, datasets) is missing or unreadable."""


class ArtifactError(UserError):
    """An artifact is missing, truncated, tampered with, or of an unknown schema."""


class StageError(UserError):
    """A stage cannot run (missing upstream, locked workspace, ...)."""


#: the kind of command being run: ``stage`` (``merg3r embed ...``: options are ``--skip-bad``)
#: or ``run`` (``merg3r run`` / ``demo``: stage options are ``--set embed.skip_bad=true``)
_COMMAND: ContextVar[str] = ContextVar("merg3r_command", default="stage")


def set_hint_style(kind: str) -> None:
    """Make :func:`option_hint` spell options for ``kind`` (``stage`` or ``run``) commands."""
    if kind not in ("stage", "run"):
        raise ValueError(f"unknown hint style {kind!r}")
    _COMMAND.set(kind)


def option_hint(stage: str, key: str, value: Any = True) -> str:
    """A stage parameter as the running command takes it, for a fix in an error message.

    ``option_hint("embed", "skip_bad")`` is ``--skip-bad`` for ``merg3r embed`` and ``--set
    embed.skip_bad=true`` for ``merg3r run``; a value other than True/False is appended
    (``--voxel-size V``, ``--set export.voxel_size=V``).
    """
    if _COMMAND.get() == "run":
        text = (
            {True: "true", False: "false"}.get(value, value) if isinstance(value, bool) else value
        )
        return f"--set {stage}.{key}={text}"
    flag = "--" + key.replace("_", "-")
    if value is True:
        return flag
    if value is False:
        return f"--no-{flag[2:]}"
    return f"{flag} {value}"


#: errno values that mean "the disk is full" and "this path cannot be written"
_FULL = (errno.ENOSPC, errno.EDQUOT)
READ_ONLY_ERRNOS = (errno.EROFS, errno.EACCES, errno.EPERM)


def os_error_message(exc: OSError) -> str | None:
    """One line for an OSError the user can fix (full disk, read-only or forbidden path),
    naming the path; None for any other OSError (a bug: shown with its traceback)."""
    path = exc.filename or "the workspace"
    if exc.errno in _FULL:
        return (
            f"{path}: no space left on the device; free some space (or point -w at a workspace "
            "on another disk) and rerun the same command: finished stages are kept, nothing "
            "half-written was"
        )
    if exc.errno in READ_ONLY_ERRNOS:
        return (
            f"{path}: cannot be written ({exc.strerror}); make the workspace writable, or "
            "point -w at a writable folder"
        )
    return None
