"""A small finished workspace shared by the inspection tests, and headless Chromium."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from benchmarks.bench_crash import FAST  # the project's tiny, fast pipeline settings
from merg3r_flow.cli.app import build_app, run_cli
from tests.conftest import apt_lock

FRAMES = 12


def cli(*argv: object) -> int:
    return run_cli(build_app(), [str(a) for a in argv])


@pytest.fixture(scope="session")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Every stage run on a 12-frame synthetic turntable (about 15 s on 2 cores)."""
    from merg3r_flow.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("inspect")
    data = root / "data"
    generate(
        SynthOptions(
            scene="turntable",
            num_frames=FRAMES,
            width=96,
            height=72,
            texture_size=64,
            seed=1,
            texture_tiling="mirrored",  # the renders (and ordering outlier) before 5be7a13
        ),
        data,
    )
    w = root / "w"
    # outlier detection below its default 32 images and at the old contrast, so that this small
    # scene has an ordering outlier for the report and the viewer to draw
    sensitive = ["--set", "order.outlier={min_images: 8, min_contrast: 0.5}"]
    assert cli("run", data / "images", "-w", w, *FAST, *sensitive) == 0
    assert cli("eval", w, "--reference", data) == 0
    return w


@pytest.fixture()
def workspace_copy(workspace: Path, tmp_path: Path) -> Path:
    """A private copy of the shared workspace, free to damage."""
    out = tmp_path / "w"
    shutil.copytree(workspace, out, symlinks=True)
    return out


def _install_chromium() -> str | None:
    """Install Debian's chromium with apt-get; returns why not when impossible."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "chromium is missing and the tests are not root (apt-get install -y chromium)"
    if shutil.which("apt-get") is None:
        return "chromium is missing and there is no apt-get (install Debian's chromium)"
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    with apt_lock():
        if shutil.which("chromium") is not None:  # another test process installed it
            return None
        for cmd in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", "chromium"]):
            try:
                done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
            except (OSError, subprocess.TimeoutExpired) as exc:
                return f"could not install chromium ({' '.join(cmd)}: {exc})"
            if done.returncode != 0:
                tail = " ".join(done.stderr.split()[-20:])
                return f"could not install chromium ({' '.join(cmd)} failed: {tail})"
    return None


@pytest.fixture(scope="session")
def chromium() -> str:
    """Path of a headless-capable chromium, installed with apt-get when missing."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        why = _install_chromium()
        if why is not None:
            pytest.skip(why)
        found = shutil.which("chromium")
        if found is None:
            pytest.skip("apt-get installed chromium but it is not on PATH")
    return found


class Browser:
    """Headless Chromium with a private profile and software WebGL (SwiftShader)."""

    def __init__(self, binary: str, profile: Path) -> None:
        self.binary = binary
        self.profile = profile

    def _run(self, url: str, *extra: str) -> subprocess.CompletedProcess[str]:
        cmd = [
            self.binary,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--use-gl=angle",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--no-first-run",
            "--disable-extensions",
            f"--user-data-dir={self.profile}",
            "--virtual-time-budget=5000",
            *extra,
            url,
        ]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr[-2000:]
        return done

    def dump_dom(self, page: Path) -> str:
        return self._run(page.resolve().as_uri(), "--dump-dom").stdout

    def screenshot(self, page: Path, png: Path, width: int, height: int) -> Path:
        self._run(
            page.resolve().as_uri(),
            "--hide-scrollbars",
            f"--window-size={width},{height}",
            f"--screenshot={png}",
        )
        assert png.is_file(), "chromium wrote no screenshot"
        return png


@pytest.fixture()
def browser(chromium: str) -> Iterator[Browser]:
    with tempfile.TemporaryDirectory(prefix="merg3r-chromium-") as profile:
        yield Browser(chromium, Path(profile))
