"""Hostile inputs: nothing read is executed, unpickled or used as a path out of its folder.

- the source never unpickles (pickle, dill, joblib, shelve, marshal, ``allow_pickle=True``),
  loads torch checkpoints only with ``weights_only=True``, never calls ``eval``/``exec`` and
  reads YAML only with ``yaml.safe_load``;
- configuration is data: a YAML tag that would run code (in ``merg3r.yaml`` or in ``--set``) is
  a one-line error and runs nothing;
- a catalogue whose image path leaves the image folder (``..``, absolute) is refused where the
  images are read, even when the artifact's manifest has been forged to match.

(The catalogue refusing symlinks that leave the folder, and ``check_relpath`` itself, are in
tests/embed/test_catalog.py.)
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from benchmarks import bench_crash as bc
from merg3r_flow.cli.app import build_app, run_cli

REPO = Path(__file__).resolve().parents[2]
SOURCE_DIRS = ("merg3r_flow", "stages")

_FORBIDDEN = [
    (re.compile(r"^\s*(import|from)\s+(c?pickle|dill|joblib|shelve|marshal)\b", re.M), "unpickler"),
    (re.compile(r"\b(c?pickle|dill|joblib|marshal)\.(load|loads|Unpickler)\b"), "unpickler"),
    (re.compile(r"allow_pickle\s*=\s*True"), "allow_pickle=True"),
    (re.compile(r"(?<![\w.])(eval|exec)\s*\("), "eval/exec"),
    (re.compile(r"\byaml\.(load|load_all|full_load|unsafe_load|unsafe_load_all)\s*\("), "yaml"),
    (re.compile(r"\b(Unsafe|Full)?Loader\s*=\s*yaml\.(Unsafe|Full)?Loader\b"), "yaml"),
    (re.compile(r"\bshell\s*=\s*True"), "shell=True"),
]
_TORCH_LOAD = re.compile(r"\btorch\.load\s*\(")


def _call_text(text: str, start: int) -> str:
    """The text of a call from its opening parenthesis to the matching one."""
    depth, i = 0, text.index("(", start)
    for j in range(i, len(text)):
        depth += {"(": 1, ")": -1}.get(text[j], 0)
        if depth == 0:
            return text[i : j + 1]
    return text[i:]


def scan(text: str) -> list[str]:
    """What in ``text`` (Python source) could execute data; empty when nothing."""
    found = []
    for pattern, what in _FORBIDDEN:
        for m in pattern.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            found.append(f"line {line}: {what}: {m.group(0).strip()}")
    for m in _TORCH_LOAD.finditer(text):
        if not re.search(r"weights_only\s*=\s*True", _call_text(text, m.start())):
            line = text.count("\n", 0, m.start()) + 1
            found.append(f"line {line}: torch.load without weights_only=True")
    return found


def test_the_scanner_flags_each_hazard() -> None:
    bad = {
        "import pickle\n": 1,
        "from joblib import load\n": 1,
        "x = np.load(p, allow_pickle=True)\n": 1,
        "y = eval(s)\n": 1,
        "exec(code)\n": 1,
        "d = yaml.load(text)\n": 1,
        "d = yaml.load(text, Loader=yaml.Loader)\n": 2,
        "subprocess.run(cmd, shell=True)\n": 1,
        "s = torch.load(path)\n": 1,
        "s = torch.load(\n    path, map_location=f(x),\n)\n": 1,
    }
    for text, n in bad.items():
        assert len(scan(text)) == n, text
    good = (
        "m = model.eval()\n"
        "d = yaml.safe_load(text)\n"
        "s = torch.load(str(p), map_location=dev(x), weights_only=True)\n"
        "pickled = 'never'\n"
        "np.load(p)\n"
    )
    assert scan(good) == []


def test_source_never_executes_or_unpickles_what_it_reads() -> None:
    problems = []
    files = [p for d in SOURCE_DIRS for p in sorted((REPO / d).rglob("*.py"))]
    assert len(files) > 50
    for path in files:
        problems += [f"{path.relative_to(REPO)}: {p}" for p in scan(path.read_text())]
    assert problems == []


def cli(*argv: object) -> int:
    return run_cli(build_app(), [str(a) for a in argv])


def test_yaml_tags_in_the_configuration_run_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = tmp_path / "pwned"
    w = tmp_path / "w"
    w.mkdir()
    payload = f'!!python/object/apply:os.system ["touch {marker}"]'
    (w / "merg3r.yaml").write_text(f"order:\n  k: {payload}\n")
    assert cli("status", w) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "merg3r.yaml" in err
    (w / "merg3r.yaml").unlink()
    images = tmp_path / "images"
    images.mkdir()
    assert cli("run", images, "-w", w, "--set", f"order.k={payload}") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "order.k" in err
    assert not marker.exists()


@pytest.fixture(scope="module")
def front(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A workspace of a tiny synthetic scene, run through partition."""
    base = tmp_path_factory.mktemp("front")
    images = bc.make_dataset(base / "data", frames=10)
    assert cli("run", images, "-w", base / "w", *bc.FAST, "--upto", "partition") == 0
    return base / "w"


@pytest.mark.parametrize("relpath", ["../outside.png", "/etc/hostname"])
def test_a_forged_catalogue_path_is_refused_before_any_read(
    front: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], relpath: str
) -> None:
    """A catalogue rewritten with an escaping path, its manifest forged to match (so it passes
    every freshness and hash check): the stage that reads images refuses it by name."""
    from merg3r_flow.hashing import hash_json, hash_tree
    from merg3r_flow.schemas.artifacts import CatalogRow
    from merg3r_flow.staleness import tree_size
    from merg3r_flow.store import read_table, write_table

    w = tmp_path / "w"
    shutil.copytree(front, w)
    catalog = w / "embed" / "catalog.parquet"
    rows = read_table(catalog, CatalogRow).to_pylist()
    rows[0]["relpath"] = relpath
    write_table(catalog, CatalogRow, {k: [r[k] for r in rows] for k in rows[0]})
    mpath = w / "embed" / "manifest.json"
    manifest = json.loads(mpath.read_text())
    manifest["outputs"]["catalog.parquet"] = {
        "hash": hash_tree(catalog),
        "bytes": tree_size(catalog),
    }
    outputs = manifest["outputs"]
    manifest["output_hash"] = hash_json({k: v["hash"] for k, v in sorted(outputs.items())})
    mpath.write_text(json.dumps(manifest))
    for stage in ("order", "partition"):  # downstream records follow the forged embed
        path = w / stage / "manifest.json"
        m = json.loads(path.read_text())
        m["inputs"]["embed"] = manifest["output_hash"]
        path.write_text(json.dumps(m))
    capsys.readouterr()
    assert cli("infer-subset", w, "--backend", "simulated") == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"unsafe image path {relpath!r}" in err
    assert not (w / "infer-subset" / "manifest.json").exists()


def test_the_report_reads_no_image_outside_the_image_folder(
    front: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A catalogue path leaving the image folder never pulls that file into the report."""
    import base64

    import numpy as np
    from PIL import Image

    from merg3r_flow.inspect.plots import thumbnail_jpeg
    from merg3r_flow.schemas.artifacts import CatalogRow
    from merg3r_flow.store import read_table, write_table

    secret = tmp_path / "secret.png"
    Image.fromarray(np.full((40, 40, 3), (200, 10, 30), np.uint8)).save(secret)
    leaked = base64.b64encode(thumbnail_jpeg(secret) or b"").decode()
    w = tmp_path / "w"
    shutil.copytree(front, w)
    catalog = w / "embed" / "catalog.parquet"
    rows = read_table(catalog, CatalogRow).to_pylist()
    rows[0]["relpath"] = str(secret)  # absolute
    rows[1]["relpath"] = "../" * 20 + str(secret)[1:]  # climbing out
    write_table(catalog, CatalogRow, {k: [r[k] for r in rows] for k in rows[0]})
    assert cli("report", w) == 0
    html = (w / "report" / "index.html").read_text()
    assert len(leaked) > 100 and leaked not in html
