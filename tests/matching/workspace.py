"""The CLI in-process and the AUC@30 of a workspace, for the track stage's end-to-end tests."""

from __future__ import annotations

import json
from pathlib import Path


def cli(*argv: object) -> int:
    """``merg3r ARGV`` in this process; its exit code."""
    from merg3r_flow.cli.app import build_app, run_cli
    from merg3r_flow.pipeline import Pipeline
    from merg3r_flow.stages import STAGES

    return run_cli(build_app(lambda: Pipeline(STAGES)), [str(a) for a in argv])


def auc30(w: Path, data: Path) -> float:
    """AUC@30 of workspace ``w`` against the synthetic dataset ``data`` (``merg3r eval``)."""
    assert cli("eval", w, "--reference", data) == 0
    metrics = json.loads((w / "eval" / "metrics.json").read_text())
    return float(metrics["cameras"]["auc"]["AUC@30"])
