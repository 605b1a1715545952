"""How a command is given its workspace: the one rule of the CLI.

Every command that works on a scene workspace takes it either as its first argument
(``merg3r embed W``) or as ``-w/--workspace W`` (``merg3r embed -w W``); ``merg3r run``, whose
first argument is the images, takes ``-w`` only. Images are always ``--images`` (or the first
argument of ``run``), and option names are the stage parameter names.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from merg3r_flow.errors import UserError

#: the positional form: ``merg3r CMD W``
WorkspaceArgument = Annotated[
    Path | None,
    typer.Argument(help="scene workspace directory (or -w W)", show_default=False),
]
#: the option form: ``merg3r CMD -w W``
WorkspaceOption = Annotated[
    Path | None,
    typer.Option(
        "--workspace", "-w", help="scene workspace directory (or as the first argument)",
        show_default=False,
    ),
]  # fmt: skip


def workspace_of(command: str, positional: Path | None, option: Path | None) -> Path:
    """The workspace given to ``merg3r command`` as its argument or with ``-w``.

    Raises:
        UserError: neither form, or both naming different folders.
    """
    if positional is not None and option is not None and Path(positional) != Path(option):
        raise UserError(
            f"merg3r {command}: two workspaces given ({positional} and -w {option}); give one"
        )
    chosen = option if option is not None else positional
    if chosen is None:
        raise UserError(
            f"merg3r {command}: no workspace given; pass it as `merg3r {command} W` or "
            f"`merg3r {command} -w W`"
        )
    return Path(chosen)


__all__ = ["WorkspaceArgument", "WorkspaceOption", "workspace_of"]
