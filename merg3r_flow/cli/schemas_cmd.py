"""``merg3r schemas``: regenerate or check the committed JSON Schema files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from merg3r_flow.errors import UserError


def schemas_command(
    check: Annotated[
        bool, typer.Option("--check", help="fail if the files are out of date")
    ] = False,
    out: Annotated[
        Path | None, typer.Option("--out", help="directory (default: schemas/json)")
    ] = None,
) -> None:
    """Write the JSON Schema of every artifact and of merg3r.yaml (or --check them)."""
    from merg3r_flow.schemas.registry import JSON_DIR, stale_documents, write_documents

    directory = out or JSON_DIR
    if check:
        stale = stale_documents(directory)
        if stale:
            raise UserError(
                f"{directory}: out of date: {', '.join(stale)}; run `merg3r schemas` to regenerate"
            )
        typer.echo(f"{directory}: up to date")
        return
    names = write_documents(directory)
    typer.echo(f"wrote {len(names)} schema files to {directory}")
