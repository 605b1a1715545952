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


def rerun_track_with(w: Path, dst: Path, track: dict) -> Path:
    """A copy of workspace ``w`` at ``dst`` whose ``track`` section is ``track``, rerun from
    ``track`` to ``export``."""
    import shutil

    import yaml

    shutil.copytree(w, dst)
    config = yaml.safe_load((dst / "merg3r.yaml").read_text())
    config["track"] = track
    (dst / "merg3r.yaml").write_text(yaml.safe_dump(config))
    for stage in ("track", "bundle-adjust", "export"):
        assert cli(stage, dst) == 0, stage
    return dst
