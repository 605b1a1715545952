"""A corpus of hostile inputs and environments, each tried through the real console script.

For every case the runner asserts: the exit code; one ``error:`` line on stderr that names the
problem (a fragment of it is given per case); no traceback; no leftover temporaries, neither in
the workspace (``.tmp*``) nor in the system temporary folder (``TMPDIR`` is a fresh folder per
case); and a consistent workspace (``merg3r status`` reads it without error when it exists).

Add a case by appending to ``CASES``: a function that builds the input under a folder and
returns the command-line arguments (``{w}`` is the workspace), with the expected exit code and
message fragment.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

EXE = Path(sys.executable).with_name("merg3r")


def _image(path: Path, seed: int = 0, size: tuple[int, int] = (64, 48)) -> Path:
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(path)
    return path


def _folder(root: Path, n: int) -> Path:
    images = root / "images"
    images.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        _image(images / f"{i:03d}.png", seed=i)
    return images


@dataclass(frozen=True)
class Case:
    """One hostile input: ``build(root, w)`` makes it and returns the arguments."""

    name: str
    build: Callable[[Path, Path], list[str]]
    code: int
    says: str


def _missing_folder(root: Path, w: Path) -> list[str]:
    return ["run", str(root / "nope"), "-w", str(w)]


def _empty_folder(root: Path, w: Path) -> list[str]:
    (root / "images").mkdir()
    return ["run", str(root / "images"), "-w", str(w)]


def _one_image(root: Path, w: Path) -> list[str]:
    return ["run", str(_folder(root, 1)), "-w", str(w)]


def _truncated_jpeg(root: Path, w: Path) -> list[str]:
    images = _folder(root, 3)
    path = images / "cut.jpg"
    Image.fromarray(np.full((48, 64, 3), 90, np.uint8)).save(path, quality=90)
    path.write_bytes(path.read_bytes()[:300])
    return ["run", str(images), "-w", str(w)]


def _text_named_jpg(root: Path, w: Path) -> list[str]:
    images = _folder(root, 3)
    (images / "notes.jpg").write_text("not an image")
    return ["run", str(images), "-w", str(w)]


def _dangling_symlink(root: Path, w: Path) -> list[str]:
    images = _folder(root, 3)
    (images / "gone.png").symlink_to(root / "nowhere.png")
    return ["run", str(images), "-w", str(w)]


def _too_many_pixels(root: Path, w: Path) -> list[str]:
    return ["run", str(_folder(root, 3)), "-w", str(w), "--set", "embed.max_pixels=100"]


def _unknown_set_key(root: Path, w: Path) -> list[str]:
    return ["run", str(_folder(root, 3)), "-w", str(w), "--set", "partition.subset_sise=4"]


def _bad_set_value(root: Path, w: Path) -> list[str]:
    return ["run", str(_folder(root, 3)), "-w", str(w), "--set", "partition.subset_size=many"]


def _unknown_upto(root: Path, w: Path) -> list[str]:
    return ["run", str(_folder(root, 3)), "-w", str(w), "--upto", "alignn"]


def _broken_yaml(root: Path, w: Path) -> list[str]:
    w.mkdir()
    (w / "merg3r.yaml").write_text("embed: [unclosed\n")
    return ["run", str(_folder(root, 3)), "-w", str(w)]


def _workspace_is_a_file(root: Path, w: Path) -> list[str]:
    w.write_text("x")
    return ["run", str(_folder(root, 3)), "-w", str(w)]


def _cuda_without_cuda(root: Path, w: Path) -> list[str]:
    return ["run", str(_folder(root, 3)), "-w", str(w), "--device", "cuda"]


def _damaged_manifest(root: Path, w: Path) -> list[str]:
    (w / "embed").mkdir(parents=True)
    (w / "embed" / "manifest.json").write_text("{not json")
    return ["order", str(w)]


def _stage_before_its_upstream(root: Path, w: Path) -> list[str]:
    w.mkdir()
    return ["align", str(w)]


def _status_of_nothing(root: Path, w: Path) -> list[str]:
    return ["status", str(root / "absent")]


CASES = [
    Case("missing image folder", _missing_folder, 2, "nope"),
    Case("empty image folder", _empty_folder, 2, "no image files under"),
    Case("one image", _one_image, 2, "only 1 usable image"),
    Case("truncated jpeg", _truncated_jpeg, 2, "cut.jpg"),
    Case("text file named .jpg", _text_named_jpg, 2, "notes.jpg"),
    Case("dangling symlink", _dangling_symlink, 2, "gone.png"),
    Case("image over max_pixels", _too_many_pixels, 2, "max_pixels"),
    Case("unknown --set key", _unknown_set_key, 2, "subset_sise"),
    Case("bad --set value", _bad_set_value, 2, "subset_size"),
    Case("unknown --upto stage", _unknown_upto, 2, "alignn"),
    Case("broken merg3r.yaml", _broken_yaml, 2, "merg3r.yaml"),
    Case("workspace is a file", _workspace_is_a_file, 2, "not a directory"),
    Case("--device cuda without CUDA", _cuda_without_cuda, 2, "cuda"),
    Case("damaged upstream manifest", _damaged_manifest, 2, "manifest.json"),
    Case("stage before its upstream", _stage_before_its_upstream, 2, "embed"),
    Case("status of a missing workspace", _status_of_nothing, 2, "absent"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_hostile_input(case: Case, tmp_path: Path) -> None:
    root, w, scratch = tmp_path / "in", tmp_path / "w", tmp_path / "tmp"
    root.mkdir()
    scratch.mkdir()
    argv = case.build(root, w)
    env = {**os.environ, "TMPDIR": str(scratch), "COLUMNS": "200"}
    proc = subprocess.run(
        [str(EXE), *argv], capture_output=True, text=True, env=env, timeout=300, check=False
    )
    err = proc.stderr
    assert proc.returncode == case.code, (proc.returncode, err[-2000:])
    assert "Traceback" not in err and "Traceback" not in proc.stdout, err[-2000:]
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, err[-2000:]
    assert case.says.lower() in errors[0].lower(), errors[0]
    assert not list(scratch.iterdir()), sorted(p.name for p in scratch.iterdir())
    if w.is_dir():
        assert not [p for p in w.rglob(".tmp*")], sorted(map(str, w.rglob(".tmp*")))
        if case.name != "broken merg3r.yaml":  # status reads the workspace back
            status = subprocess.run(
                [str(EXE), "status", str(w)], capture_output=True, text=True, env=env,
                timeout=120, check=False,
            )  # fmt: skip
            assert status.returncode == 0 and "Traceback" not in status.stderr, status.stderr
