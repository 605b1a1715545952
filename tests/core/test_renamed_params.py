"""A renamed stage parameter (``StageSpec.renamed_params``): embed's ``backend`` is now
``descriptor``. The old name still works as an option, in merg3r.yaml and with ``--set``, with
a one-line warning; giving both is refused; a run recorded under the old name stays fresh."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.hashing import hash_json
from tests.conftest import tiny_turntable


def cli(*argv: object) -> int:
    return run_cli(build_app(), [str(a) for a in argv])


@pytest.fixture(scope="module")
def images(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_turntable(tmp_path_factory.mktemp("renamed")) / "images"


def _params(w: Path) -> dict:
    return json.loads((w / "embed" / "manifest.json").read_text())["params"]


def test_the_old_option_name_works_with_a_warning(
    images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    w = tmp_path / "w"
    assert cli("embed", w, "--images", images, "--backend", "tiny", "--features", "sift") == 0
    err = capsys.readouterr().err
    assert "embed.backend is now descriptor" in err
    params = _params(w)
    assert params["descriptor"] == "tiny" and "backend" not in params
    # the new name, same value: fresh, no warning
    assert cli("embed", w, "--images", images, "--descriptor", "tiny", "--features", "sift") == 0
    out, err = capsys.readouterr()
    assert "fresh" in out and "is now" not in err
    # --set with the old name, through merg3r run
    assert cli("run", images, "-w", w, "--upto", "embed", "--set", "embed.backend=tiny",
               "--set", "embed.features=sift") == 0  # fmt: skip
    err = capsys.readouterr().err
    assert err.count("embed.backend is now descriptor") == 1 and "plan: embed fresh" in err


def test_the_old_name_in_the_file_and_both_names_refused(
    images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    w = tmp_path / "w"
    w.mkdir()
    (w / "merg3r.yaml").write_text("embed:\n  backend: histogram\n  features: sift\n")
    assert cli("embed", w, "--images", images) == 0
    assert "embed.backend is now descriptor" in capsys.readouterr().err
    assert _params(w)["descriptor"] == "histogram"
    (w / "merg3r.yaml").write_text("embed:\n  backend: histogram\n  descriptor: tiny\n")
    assert cli("embed", w, "--images", images) == 2
    err = capsys.readouterr().err
    assert "both 'backend' and its new name 'descriptor'" in err and "merg3r.yaml" in err


def test_a_run_recorded_under_the_old_name_stays_fresh(
    images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    w = tmp_path / "w"
    args = ("embed", w, "--images", images, "--descriptor", "tiny", "--features", "sift")
    assert cli(*args) == 0
    stamp = tmp_path / "embed.stamp"
    assert cli(*args, "--write-stamp", stamp) == 0
    os.utime(stamp, ns=(1, 1))
    path = w / "embed" / "manifest.json"
    manifest = json.loads(path.read_text())
    old = {("backend" if k == "descriptor" else "backend_options" if k == "descriptor_options"
            else k): v for k, v in manifest["params"].items()}  # fmt: skip
    manifest.update(params=old, params_hash=hash_json(old))
    path.write_text(json.dumps(manifest))
    capsys.readouterr()
    assert cli("embed", w, "--images", images, "--descriptor", "tiny", "--features", "sift") == 0
    assert "fresh" in capsys.readouterr().out
    assert json.loads(path.read_text())["params"] == old  # not rerun
    # nor does Make see it as drifted: the stamp is left as it was
    assert cli(*args, "--write-stamp", stamp) == 0
    assert stamp.stat().st_mtime_ns == 1
    assert cli("embed", w, "--images", images, "--descriptor", "histogram",
               "--features", "sift") == 0  # fmt: skip
    assert "parameters changed: descriptor: 'tiny' -> 'histogram'" in capsys.readouterr().out
