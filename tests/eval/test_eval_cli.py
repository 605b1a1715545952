"""`merg3r eval` command function: metrics.json, defaults and user errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from merg3r_flow.cli.eval import eval_command
from merg3r_flow.errors import UserError
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.geometry.sim3 import apply_sim3, transform_camera_set
from merg3r_flow.io.colmap import write_colmap_model
from merg3r_flow.io.ply import write_ply


def ring(n: int = 6) -> CameraSet:
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        c = np.array([3 * np.cos(a), 3 * np.sin(a), 0.3 * (k % 2)])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        poses.append(np.concatenate([R, (-R @ c)[:, None]], axis=1))
    K = np.tile([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1]], (n, 1, 1))
    return CameraSet([f"{k}.png" for k in range(n)], np.asarray(poses), K, [100] * n, [100] * n)


def make_case(tmp_path: Path) -> tuple[Path, Path]:
    truth = ring()
    u = np.linspace(-1, 1, 15)
    x, y = np.meshgrid(u, u)
    pts = np.stack([x.ravel(), y.ravel(), 0.2 * np.sin(2 * x.ravel())], axis=1)
    write_colmap_model(tmp_path / "data" / "gt", truth)
    write_ply(tmp_path / "data" / "gt" / "points.ply", pts)
    sim = (1.7, np.eye(3), np.array([0.5, 0.0, -1.0]))
    pred = transform_camera_set(truth.select(list(truth.names[:5])), sim)
    ws = tmp_path / "ws"
    write_colmap_model(ws / "export" / "sparse", pred, binary=True)
    write_ply(ws / "export" / "dense.ply", apply_sim3(sim, pts))
    return ws, tmp_path / "data"


def test_eval_writes_metrics_json(tmp_path: Path) -> None:
    ws, data = make_case(tmp_path)
    app = typer.Typer()
    app.command()(eval_command)
    result = CliRunner().invoke(
        app, [str(ws), "--reference", str(data), "--points", str(ws / "export" / "dense.ply")]
    )
    assert result.exit_code == 0, result.output
    assert "RRA@30" in result.output
    metrics = json.loads((ws / "eval" / "metrics.json").read_text())
    assert metrics["num_registered"] == 5 and metrics["num_reference_images"] == 6
    assert metrics["unregistered"] == ["5.png"]
    expected = 100.0 * (15 - 5) / 15
    assert metrics["cameras"]["rra"]["RRA@5"] == pytest.approx(expected)
    assert metrics["cameras"]["trajectory"]["ate"] == pytest.approx(0.0, abs=1e-9)
    assert metrics["points"]["accuracy_mean"] == pytest.approx(0.0, abs=1e-9)
    assert "relative_pose" in metrics["protocol"]


def test_missing_export_and_bad_options(tmp_path: Path) -> None:
    ws, data = make_case(tmp_path)
    empty = tmp_path / "empty_ws"
    empty.mkdir()
    with pytest.raises(UserError, match=r"no cameras yet .* run the pipeline up to `merg3r align`"):
        eval_command(empty, reference=data)
    with pytest.raises(UserError, match="thresholds"):
        eval_command(ws, reference=data, thresholds="5,abc")
    with pytest.raises(UserError, match="no COLMAP model"):
        eval_command(ws, reference=data, prediction=tmp_path / "nowhere")
    eval_command(ws, reference=data, prediction=ws / "export" / "sparse", icp=True)
    assert json.loads((ws / "eval" / "metrics.json").read_text())["icp_used"] is False
