"""The project's user-facing errors.

A ``UserError`` is something the user can fix (a missing file, a bad parameter, an artifact of
the wrong schema). The CLI prints its message as one line and exits non-zero; ``--verbose``
adds the traceback. Anything else is a bug and is shown with its traceback.
"""

from __future__ import annotations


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
