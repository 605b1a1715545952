"""The ``merg3r`` command line: a thin layer over the engine (see ``app.py``)."""

from __future__ import annotations

from merg3r_flow.cli.app import build_app, main

__all__ = ["build_app", "main"]
