"""Crash safety: SIGKILL `merg3r run` at many moments, rerun it, compare with an uninterrupted run.

A tiny synthetic scene (turntable, 12-16 frames at 96x72) runs through all nine stages with the
fast offline backends (histogram descriptors, simulated subset model, SIFT) as a subprocess.
Each trial kills the run (SIGKILL to its process group) and then reruns ``merg3r run`` to
completion. Three kinds of kill moment:

- ``random``: a uniform delay in [0, T) where T is the uninterrupted run's wall time (imports
  included), from outside the process;
- ``stage``: from outside, when the stage's folder appears, plus a uniform delay within that
  stage's recorded wall time (targets each stage, ``infer-subset`` = the per-subset fan-out);
- ``inject``: from inside, the process kills itself with SIGKILL right before or right after
  ``os.replace`` publishes a chosen artifact or manifest (the exact moments of artifact writes:
  a fully written temporary not yet published, a published artifact whose manifest is not
  written yet).

After the kill it checks that every manifest on disk is readable and that its outputs hash to
what it records (no corrupt artifact under a final name). After the rerun: exit 0, no
temporaries left in the workspace, every stage (and subset) manifest written before the kill
kept its ``finished_at`` (the rerun redid only the unfinished stages), and each stage's
outputs hash equal to the uninterrupted run's, bitwise, except ``bundle-adjust/stats.json``,
which records the solver's wall time: it is compared as JSON with ``wall_time_s`` removed
(every other value exact).

Usage: ``python benchmarks/bench_crash.py [--random 40] [--stage 1] [--inject 20|all]
[--frames 12] [--seed 0] [--out FILE]``. Prints a table and writes JSON (default
benchmarks/results/bench_crash.json).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from merg3r_flow.pipeline import default_pipeline

STAGES = list(default_pipeline().names)
REPO = Path(__file__).resolve().parents[1]
FAST = [
    "--backend", "simulated",
    "--set", "embed.descriptor=histogram",
    "--set", "partition.subset_size=6",
    "--set", "partition.overlap=2",
    "--set", "embed.features=sift",
]  # fmt: skip
#: outputs that are not bitwise deterministic, with the JSON keys ignored when comparing them
TOLERANT = {"bundle-adjust/stats.json": ("wall_time_s",)}
CRASH_ENV = "MERG3R_CRASH_AT"

# Runs the CLI with os.replace wrapped: SIGKILL itself right before or right after publishing
# a path (relative to the workspace) that matches the glob in $MERG3R_CRASH_AT ("before:GLOB",
# "after:GLOB"), SIGSTOP itself right before it ("stop:GLOB", for tests that need a run
# held in the middle of a stage; SIGCONT resumes it), or send itself SIGINT there and swallow the
# KeyboardInterrupt, as a library's callback or a finalizer may ("swallow:GLOB").
_INJECT = r"""
import fnmatch, os, signal, sys
spec = os.environ.get("MERG3R_CRASH_AT", "")
root = os.path.realpath(sys.argv[1])
when, _, pattern = spec.partition(":")
_real = os.replace
def _replace(src, dst, *a, **k):
    rel = os.path.relpath(os.path.realpath(os.fspath(dst)), root)
    hit = pattern and fnmatch.fnmatchcase(rel, pattern)
    if hit and when == "before":
        os.kill(os.getpid(), signal.SIGKILL)
    if hit and when == "stop":
        os.kill(os.getpid(), signal.SIGSTOP)
    if hit and when == "swallow":
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            pass
    _real(src, dst, *a, **k)
    if hit and when == "after":
        os.kill(os.getpid(), signal.SIGKILL)
os.replace = _replace
from merg3r_flow.cli import main
sys.exit(main(sys.argv[2:]))
"""


def make_dataset(folder: Path, frames: int = 12, seed: int = 1) -> Path:
    """Render the tiny turntable scene into ``folder``; returns its images folder."""
    from merg3r_flow.synth import SynthOptions, generate

    generate(
        SynthOptions(
            scene="turntable",
            num_frames=frames,
            width=96,
            height=72,
            texture_size=64,
            seed=seed,
        ),
        folder,
    )
    return folder / "images"


def cli_argv(ws: Path, args: list[str]) -> list[str]:
    """The command line of ``merg3r ARGS`` under the crash wrapper (``ws``: its path root)."""
    return [sys.executable, "-c", _INJECT, str(ws), *args]


def run_argv(images: Path, ws: Path) -> list[str]:
    """The command line of one (possibly crashing) ``merg3r run`` of the tiny pipeline."""
    return cli_argv(ws, ["run", str(images), "-w", str(ws), *FAST])


def _env(crash_at: str | None) -> dict[str, str]:
    env = dict(os.environ)
    env.pop(CRASH_ENV, None)
    if crash_at:
        env[CRASH_ENV] = crash_at
    return env


def start(images: Path, ws: Path, crash_at: str | None = None) -> subprocess.Popen[str]:
    """Start a ``merg3r run`` of the tiny pipeline (see :func:`start_argv`)."""
    return start_argv(run_argv(images, ws), crash_at)


def default_signals() -> None:
    """In the child before exec: SIGINT and SIGTERM back to their default actions. A job that
    a non-interactive shell starts in the background (``cmd &``, some CI runners) inherits
    SIGINT ignored, and a program rightly keeps an ignored SIGINT; the command under test must
    still see the Ctrl-C that the harness sends."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)


def start_argv(argv: list[str], crash_at: str | None = None) -> subprocess.Popen[str]:
    """Start a command in its own process group (so a kill reaches every child), with
    ``$MERG3R_CRASH_AT`` set to ``crash_at`` (or unset) and default signal actions
    (:func:`default_signals`)."""
    return subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(crash_at),
        start_new_session=True,
        cwd=REPO,
        preexec_fn=default_signals,
    )


def kill(proc: subprocess.Popen[str]) -> None:
    """SIGKILL the run's process group (the run and any worker it started)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)


def finish(proc: subprocess.Popen[str], timeout: float = 600.0) -> tuple[int, str]:
    """Wait for the process; returns (exit code, stderr)."""
    _out, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def run_to_end(images: Path, ws: Path) -> tuple[int, str, float]:
    """An uninterrupted run: (exit code, stderr, wall seconds)."""
    t0 = time.perf_counter()
    code, err = finish(start(images, ws))
    return code, err, time.perf_counter() - t0


# --------------------------------------------------------------------------- workspace checks


def _manifest_paths(ws: Path) -> dict[str, Path]:
    """Every manifest in the workspace, keyed 'stage' or 'stage/unit'."""
    found = {}
    for stage in STAGES:
        path = ws / stage / "manifest.json"
        if path.is_file():
            found[stage] = path
        sdir = ws / stage
        if sdir.is_dir():
            for unit in sorted(sdir.iterdir()):
                if unit.is_dir() and (unit / "manifest.json").is_file():
                    found[f"{stage}/{unit.name}"] = unit / "manifest.json"
    return found


def snapshot(ws: Path) -> dict[str, str]:
    """``finished_at`` of every readable manifest (stage or unit), keyed as in _manifest_paths."""
    from merg3r_flow.schemas.manifest import Manifest
    from merg3r_flow.store import read_json

    return {
        key: read_json(path, Manifest).finished_at.isoformat()
        for key, path in _manifest_paths(ws).items()
    }


def check_consistent(ws: Path) -> list[str]:
    """Problems with the artifacts under final names: every manifest must be readable and its
    outputs must hash to what it records. Empty when all is well."""
    from merg3r_flow.errors import UserError
    from merg3r_flow.hashing import hash_tree
    from merg3r_flow.schemas.manifest import Manifest
    from merg3r_flow.store import read_json

    problems = []
    for key, path in _manifest_paths(ws).items():
        try:
            manifest = read_json(path, Manifest)
        except UserError as exc:
            problems.append(f"{key}: manifest unreadable: {exc}")
            continue
        for rel, record in manifest.outputs.items():
            target = path.parent / rel
            if not target.exists():
                problems.append(f"{key}: output {rel} missing")
            elif hash_tree(target) != record.hash:
                problems.append(f"{key}: output {rel} does not match its manifest")
    return problems


def leftovers(ws: Path) -> list[str]:
    """Temporaries left anywhere in the workspace (there should be none after a clean run)."""
    found = []
    for root, dirs, files in os.walk(ws):
        for name in [*dirs, *files]:
            if name.startswith((".tmp.", ".old.")) or name.endswith(".tmp"):
                found.append(os.path.relpath(os.path.join(root, name), ws))
    return sorted(found)


def _tolerant_equal(a: Path, b: Path, ignore: tuple[str, ...]) -> bool:
    da, db = json.loads(a.read_text()), json.loads(b.read_text())
    for key in ignore:
        da.pop(key, None)
        db.pop(key, None)
    return bool(da == db)


def compare_outputs(ws: Path, reference: Path) -> list[str]:
    """Stage by stage, outputs whose hash differs from the reference run's (tolerant outputs
    compared as described in the module docstring). Empty when equal."""
    diffs = []
    for stage in STAGES:
        ma = json.loads((ws / stage / "manifest.json").read_text())["outputs"]
        mb = json.loads((reference / stage / "manifest.json").read_text())["outputs"]
        if set(ma) != set(mb):
            diffs.append(f"{stage}: outputs {sorted(set(ma) ^ set(mb))} differ")
            continue
        for rel in sorted(ma):
            if ma[rel]["hash"] == mb[rel]["hash"]:
                continue
            key = f"{stage}/{rel}"
            if key in TOLERANT and _tolerant_equal(
                ws / stage / rel, reference / stage / rel, TOLERANT[key]
            ):
                continue
            diffs.append(f"{key}: differs from the uninterrupted run")
    return diffs


def check_resumed(before: dict[str, str], after: dict[str, str]) -> list[str]:
    """Manifests present before the kill must be untouched after the rerun."""
    return [
        f"{key}: finished before the kill but was redone"
        for key, stamp in before.items()
        if after.get(key) != stamp
    ]


# --------------------------------------------------------------------------- trials


@dataclass
class Trial:
    """One kill-and-rerun trial and what it found."""

    kind: str
    target: str
    killed: bool = False
    killed_in: str = ""
    done_before_kill: int = 0
    rerun_s: float = 0.0
    problems: list[str] = field(default_factory=list)


def _stage_in_progress(ws: Path) -> str:
    for stage in STAGES:
        if not (ws / stage / "manifest.json").is_file():
            return stage if (ws / stage).is_dir() else f"before {stage}"
    return "after export"


def _after_kill(trial: Trial, images: Path, ws: Path, reference: Path, code: int) -> Trial:
    trial.killed = code == -signal.SIGKILL
    trial.killed_in = _stage_in_progress(ws) if trial.killed else "(finished first)"
    trial.problems += check_consistent(ws)
    before = snapshot(ws)
    trial.done_before_kill = len(before)
    rc, err, trial.rerun_s = run_to_end(images, ws)
    if rc != 0:
        trial.problems.append(f"rerun exit {rc}: {err.strip().splitlines()[-1:]}")
        return trial
    trial.problems += check_resumed(before, snapshot(ws))
    trial.problems += [f"leftover {p}" for p in leftovers(ws)]
    trial.problems += compare_outputs(ws, reference)
    return trial


def trial_external(
    images: Path, ws: Path, reference: Path, kind: str, target: str, delay: float
) -> Trial:
    """Kill from outside after ``delay`` s (``target`` = a stage: counted from its folder's
    appearance; '' = from the start)."""
    trial = Trial(kind, target or f"{delay:.2f} s")
    proc = start(images, ws)
    if target:
        while proc.poll() is None and not (ws / target).is_dir():
            time.sleep(0.002)
        trial.target = f"{target} +{delay:.2f} s"
    deadline = time.monotonic() + delay
    while proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    kill(proc)
    code, _err = finish(proc)
    return _after_kill(trial, images, ws, reference, code)


def trial_inject(images: Path, ws: Path, reference: Path, crash_at: str) -> Trial:
    """The run kills itself at ``crash_at`` ('before:GLOB' / 'after:GLOB')."""
    trial = Trial("inject", crash_at)
    code, _err = finish(start(images, ws, crash_at))
    return _after_kill(trial, images, ws, reference, code)


def inject_points(reference: Path) -> list[str]:
    """Every publish of the reference run: each output and manifest, before and after."""
    paths = []
    for stage in STAGES:
        manifest = json.loads((reference / stage / "manifest.json").read_text())
        units = sorted({rel.split("/")[0] for rel in manifest["outputs"] if "/" in rel})
        if stage == "infer-subset":
            for unit in units:
                paths += [f"{stage}/{rel}" for rel in manifest["outputs"] if rel.startswith(unit)]
                paths.append(f"{stage}/{unit}/manifest.json")
        else:
            paths += [f"{stage}/{rel}" for rel in manifest["outputs"]]
        paths.append(f"{stage}/manifest.json")
    return [f"{when}:{p}" for p in paths for when in ("before", "after")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--random", type=int, default=40, help="trials with a random kill time")
    ap.add_argument("--stage", type=int, default=1, help="trials per stage, killed inside it")
    ap.add_argument("--inject", default="20", help="injected kill points: a count or 'all'")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks/results/bench_crash.json")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    trials: list[Trial] = []
    with tempfile.TemporaryDirectory(prefix="bench_crash_") as tmp:
        base = Path(tmp)
        images = make_dataset(base / "data", args.frames)
        reference = base / "reference"
        code, err, wall = run_to_end(images, reference)
        if code != 0:
            sys.exit(f"uninterrupted run failed: {err}")
        second = base / "second"
        run_to_end(images, second)
        nondeterministic = compare_outputs(second, reference)  # expected empty (TOLERANT aside)
        stage_s = {
            s: json.loads((reference / s / "manifest.json").read_text())["wall_time_s"]
            for s in STAGES
        }
        points = inject_points(reference)
        if args.inject != "all":
            points = sorted(rng.sample(points, min(int(args.inject), len(points))))
        plan: list[tuple[str, str, float]] = [
            ("random", "", rng.uniform(0.0, wall)) for _ in range(args.random)
        ]
        plan += [
            ("stage", s, rng.uniform(0.0, stage_s[s])) for s in STAGES for _ in range(args.stage)
        ]
        plan += [("inject", p, 0.0) for p in points]
        t0 = time.perf_counter()
        for i, (kind, target, delay) in enumerate(plan):
            ws = base / f"t{i:03d}"
            if kind == "inject":
                trial = trial_inject(images, ws, reference, target)
            else:
                trial = trial_external(images, ws, reference, kind, target, delay)
            trials.append(trial)
            status = "ok" if not trial.problems else "FAIL " + "; ".join(trial.problems[:3])
            print(
                f"{i + 1:3d}/{len(plan)} {trial.kind:6s} {trial.target:58s} "
                f"killed in {trial.killed_in:14s} {status}",
                flush=True,
            )
            if not trial.problems:
                shutil.rmtree(ws, ignore_errors=True)
        total = time.perf_counter() - t0

    by_kind: dict[str, dict[str, int]] = {}
    for t in trials:
        row = by_kind.setdefault(t.kind, {"trials": 0, "killed": 0, "failures": 0})
        row["trials"] += 1
        row["killed"] += int(t.killed)
        row["failures"] += int(bool(t.problems))
    stages_hit: dict[str, int] = {}
    for t in trials:
        if t.killed:
            stages_hit[t.killed_in] = stages_hit.get(t.killed_in, 0) + 1
    print(f"\nuninterrupted run: {wall:.1f} s; {len(trials)} trials in {total:.0f} s")
    print(f"{'kind':8s} {'trials':>7s} {'killed':>7s} {'failures':>9s}")
    for kind, row in by_kind.items():
        print(f"{kind:8s} {row['trials']:7d} {row['killed']:7d} {row['failures']:9d}")
    print("kills per stage in progress:", json.dumps(stages_hit))
    print("second uninterrupted run vs first:", nondeterministic or "identical")
    result = {
        "benchmark": "bench_crash",
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "frames": args.frames,
        "seed": args.seed,
        "uninterrupted_wall_s": round(wall, 2),
        "stage_wall_s": stage_s,
        "tolerant_outputs": {k: list(v) for k, v in TOLERANT.items()},
        "second_run_differences": nondeterministic,
        "total_s": round(total, 1),
        "by_kind": by_kind,
        "kills_per_stage": stages_hit,
        "failures": [asdict(t) for t in trials if t.problems],
        "trials": [asdict(t) for t in trials],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    if any(t.problems for t in trials):
        sys.exit(1)


if __name__ == "__main__":
    main()
