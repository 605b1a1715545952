"""Ctrl-C and SIGTERM to the whole process group while embed's extraction processes run: exit
code 130 with the one interrupt line, no traceback or C stack dump from any process, no
extraction process left behind, nothing half-written; the rerun completes embed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("pycolmap")

EXE = Path(sys.executable).with_name("merg3r")


def _default_signals() -> None:
    """SIGINT and SIGTERM at their default actions in the child (a test run started as a
    background job inherits SIGINT ignored, which the command would rightly keep)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)


def _processes_tagged(tag: str) -> list[int]:
    """Pids of live processes whose environment holds ``MERG3R_TEST_TAG=tag``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            environ = (entry / "environ").read_bytes()
            state = (entry / "stat").read_text().split()[2]
        except OSError:
            continue
        if f"MERG3R_TEST_TAG={tag}".encode() in environ.split(b"\0") and state != "Z":
            found.append(int(entry.name))
    return found


@pytest.fixture(scope="module")
def images(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """8 noise images at 640 x 480: SIFT keeps its full budget, about 1.5 s each, so the two
    extraction processes are still busy a second after they start (and the rerun is short)."""
    root = tmp_path_factory.mktemp("noise") / "images"
    root.mkdir()
    rng = np.random.default_rng(0)
    for i in range(8):
        small = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
        Image.fromarray(small).resize((640, 480), Image.BILINEAR).save(root / f"{i:03d}.png")
    return root


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
@pytest.mark.parametrize("wait", [0.0, 1.0], ids=["while-workers-import", "while-extracting"])
def test_interrupting_parallel_extraction(
    images: Path, tmp_path: Path, sig: signal.Signals, wait: float
) -> None:
    ws, tag = tmp_path / "w", uuid.uuid4().hex
    env = {**os.environ, "MERG3R_TEST_TAG": tag, "MERG3R_PROGRESS_SECONDS": "0.2"}
    argv = [
        str(EXE), "embed", str(ws), "--images", str(images), "--features", "sift",
        "--descriptor", "histogram", "--num-workers", "2",
    ]  # fmt: skip
    proc = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        start_new_session=True, preexec_fn=_default_signals,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(_processes_tagged(tag)) < 3:
        time.sleep(0.05)  # the run and its two extraction processes
    assert len(_processes_tagged(tag)) >= 3, "the extraction processes never started"
    time.sleep(wait)  # 0: the workers are still importing; 1 s: inside the extraction
    os.killpg(proc.pid, sig)  # the whole group: a terminal's Ctrl-C, SLURM's SIGTERM
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted: " in err and "rerun the same command to resume" in err
    assert "Traceback" not in err + out and "*** " not in err, err[-2000:]
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _processes_tagged(tag):
        time.sleep(0.1)
    assert _processes_tagged(tag) == []
    assert not (ws / "embed" / "manifest.json").exists()
    assert not list(ws.rglob(".tmp*"))
    again = subprocess.run(argv, capture_output=True, text=True, env=env, check=False)
    assert again.returncode == 0, again.stderr[-2000:]
    assert (ws / "embed" / "manifest.json").is_file()


def test_a_signal_while_the_workers_start_is_held_then_handled_not_lost() -> None:
    """While the pool starts its processes the parent holds SIGINT/SIGTERM back; a process it
    starts then begins with them blocked, and one that reaches the parent then is handled when
    the block ends, not lost (a Ctrl-C at that moment once let the run go on to exit 0)."""
    import threading

    from merg3r_flow.features.store import _signals_held

    got: list[int] = []
    previous = signal.signal(signal.SIGTERM, lambda signum, _frame: got.append(signum))
    probe = "import signal; print(sorted(int(s) for s in signal.pthread_sigmask(0, [])))"
    try:
        with _signals_held():
            child = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
            signal.pthread_kill(threading.main_thread().ident, signal.SIGTERM)
            time.sleep(0.05)
            assert got == []  # held back during the block
        deadline = time.monotonic() + 2
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        assert got == [signal.SIGTERM]
        assert {int(signal.SIGINT), int(signal.SIGTERM)} <= set(json.loads(child.stdout))
    finally:
        signal.signal(signal.SIGTERM, previous)
