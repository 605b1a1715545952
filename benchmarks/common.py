"""What the benchmark scripts share: the stage list and how to call the CLI.

The scripts run as ``python benchmarks/NAME.py``, so this folder is on ``sys.path`` and they
import this module as ``common``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from merg3r_flow.pipeline import default_pipeline

#: the pipeline's stages in run order (the registry, not a copy of it)
STAGES: list[str] = list(default_pipeline().names)


def merg3r() -> list[str]:
    """The CLI, as the interpreter running this benchmark sees it."""
    exe = Path(sys.executable).with_name("merg3r")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "merg3r_flow.cli"]
