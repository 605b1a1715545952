"""Ours against COLMAP (pycolmap) on the same images: accuracy, wall time and peak memory.

For every scene, in this one script (so the numbers are ratios from one run on one machine):

- ``ours``: the true defaults, ``merg3r run IMAGES -w W`` with no ``--set`` (on a CPU: SIFT
  local features extracted once by embed, ``local-vlad`` global descriptors, partition
  ``auto`` (``sliding`` for the colmap backend) with the default ``subset_size = 100`` and
  overlap 5, infer-subset with the
  ``colmap`` backend, align, match, track, bundle-adjust, export). Scenes of at most 100 images
  are therefore one subset. Per-stage time and peak
  memory come from the stages' manifests (``W/<stage>/manifest.json``); the total is the wall
  time and the process peak RSS of the ``merg3r run`` subprocess.
- ``colmap-global``: COLMAP's own pipeline through pycolmap 4: SIFT extraction (defaults:
  SIMPLE_RADIAL, ``CameraMode.AUTO``, 8192 features, images up to 3200 px), exhaustive
  matching with two-view verification, ``pycolmap.global_mapping`` (GLOMAP).
- ``colmap-incremental``: the same features and matches, ``pycolmap.incremental_mapping``.
- ``colmap-global-ourpairs``: COLMAP SIFT and global mapping, but matching only the candidate
  pairs of our ``match`` stage (``W/match/pairs.parquet`` of the ``ours`` run, so it needs it).
- optional ``colmap-hierarchical-ourpairs``: the same matches, ``pycolmap.hierarchical_mapping``
  (COLMAP's own divide and conquer: the scene clustered, each cluster mapped incrementally,
  the clusters merged).
- optional ``colmap-bound``: a lower bound on the time of both COLMAP pipelines above, for
  scenes where their exhaustive matching does not fit a session (about 75 ms per pair of
  8,192-feature 640x480 images on 2 cores: 2.6 hours at 500 images): SIFT extraction of every
  image (measured), plus exhaustive matching of ``--colmap-sample-images`` images drawn at
  random (measured, the same ``match_exhaustive`` call) scaled by the ratio of the scene's pairs
  to the sample's; no mapping (its time counts as zero). Random images give on average the
  scene's share of overlapping pairs, so the matching part is an estimate and the whole a lower
  bound of what COLMAP global or incremental would take. No accuracy: nothing is mapped.
- optional ``ours-split``: ours with ``subset_size = max(8, min(100, N // 3 + 4))`` (the
  rule of ``merg3r demo``), so that small scenes are split too and align runs across subsets;
  a scene spec ending in ``@T`` (``fox@25``) sets that subset size instead.

Each COLMAP run is a fresh subprocess of this script (``--worker``), each stage measured with
:class:`merg3r_flow.resources.ResourceMonitor` (wall time, peak RSS sampled every 50 ms); the
largest reconstruction is written as a COLMAP model and scored by ``merg3r eval`` exactly as
ours. Metrics: registered fraction, RRA/RTA@30, AUC@30 (percent), ATE (reference units, after
a Sim(3) fit), and on synthetic scenes point accuracy / completion (mean NN distance; ours:
``export/dense.ply``, COLMAP: its sparse points, since COLMAP has no CPU dense stereo).

Scenes: ``--quick`` = temple_ring, fountain_p11 (from ../shared/data) and a synthetic room
orbit of 100 frames at 160x120; full = every scene of ../shared/data and synthetic rooms of
100, 500 and 1000 frames at 320x240 (COLMAP exhaustive matching is quadratic in N: hours at
1000 images on 2 cores). ``--scenes`` picks any list: a shared scene name or
``synth:SCENE:N:WxH`` (``synth:SCENE/TRAJECTORY:N:WxH`` for another trajectory, and
``synth:turntable/internet:300:640x480`` for the internet-like collection), each optionally with
``@T`` (the subset size of ``ours-split``). With ``--resume`` the rows already in ``--out``
(same scene and method) are kept and not rerun.

Usage:
    .venv/bin/python benchmarks/bench_peers.py --quick
    .venv/bin/python benchmarks/bench_peers.py [--scenes temple_ring synth:room:500:320x240]
        [--peers ours colmap-global colmap-incremental colmap-global-ourpairs]
        [--colmap-threads -1] [--colmap-map-limit SECONDS] [--keep DIR] [--out FILE]

``--colmap-map-limit``: each COLMAP mapping then runs in a process of its own and is stopped
after that many seconds; its row says so and its time (extraction + matching + the limit) is a
lower bound, like ``colmap-bound``'s.

Prints a table and writes JSON (default benchmarks/results/bench_peers.json).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common import STAGES, merg3r, write_results

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
RESULTS = REPO / "benchmarks" / "results" / "bench_peers.json"
MIB = 2**20
PEERS = ["ours", "colmap-global", "colmap-incremental", "colmap-global-ourpairs"]
#: optional: ours with the demo's subset rule (small scenes split into about three subsets)
EXTRA_PEERS = ["ours-split", "colmap-bound", "colmap-hierarchical-ourpairs"]
QUICK_SCENES = ["temple_ring", "fountain_p11", "synth:room:100:160x120"]
FULL_SCENES = [
    "temple_ring",
    "fountain_p11",
    "rgbd_5",
    "lego_synthetic",
    "fox",
    "synth:room:100:320x240",
    "synth:room:500:320x240",
    "synth:room:1000:320x240",
]


def run_measured(cmd: list[str], log: Path) -> tuple[float, int]:
    """Run ``cmd`` in a fresh process (output to ``log``); return (wall s, peak RSS bytes).

    Peak RSS is the child's ``ru_maxrss`` from ``os.wait4``. Raises ``RuntimeError`` with the
    log's tail when the command fails.
    """
    start = time.perf_counter()
    with log.open("w") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
        _pid, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    rc = os.waitstatus_to_exitcode(status)
    if rc != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({rc}):\n{log.read_text()[-3000:]}")
    return wall, int(usage.ru_maxrss) * 1024


# --------------------------------------------------------------------------------------------
# scenes


def split_spec(spec: str) -> tuple[str, int | None]:
    """(scene spec, subset size of ``ours-split`` or None) of ``SPEC[@T]``."""
    scene, sep, size = spec.rpartition("@")
    if not sep:
        return spec, None
    if not size.isdigit() or int(size) < 2:
        raise SystemExit(f"{spec}: the subset size after '@' must be a whole number >= 2")
    return scene, int(size)


def prepare_scene(spec: str, root: Path) -> tuple[str, Path, int]:
    """(label, dataset folder with images/ and gt/, number of images) of a scene spec.

    ``spec`` is a folder name of ../shared/data or ``synth:SCENE[/TRAJECTORY]:N:WxH``
    (rendered into ``root``, shuffled names, seed 0).
    """
    if spec.startswith("synth:"):
        _, scene_traj, n, size = spec.split(":")
        scene, _, trajectory = scene_traj.partition("/")
        collection = "internet" if trajectory == "internet" else "video"
        if collection == "internet":
            trajectory = ""  # its own default: random viewpoints
        width, height = (int(v) for v in size.lower().split("x"))
        tag = "_".join(v for v in (scene, trajectory, collection) if v and v != "video")
        data = root / f"data_{tag}_{n}_{width}x{height}"
        if not (data / "gt" / "scene.json").is_file():
            from merg3r_flow.synth import SynthOptions, generate

            generate(
                SynthOptions(
                    scene=scene,
                    trajectory=trajectory or None,
                    collection=collection,
                    num_frames=int(n),
                    width=width,
                    height=height,
                    texture_size=256,
                    cloud_points=20000,
                ),
                data,
                overwrite=True,
            )
        kind = "/" + (trajectory or collection) if (trajectory or collection != "video") else ""
        label = f"synth {scene}{kind} {n} @{width}x{height}"
        return label, data, int(n)
    data = SHARED / spec
    if not (data / "images").is_dir():
        raise SystemExit(f"{data}: missing; shared scenes need ../shared/data/{spec}/images")
    n = sum(1 for p in (data / "images").iterdir() if p.is_file())
    return spec, data, n


def subset_size(n: int) -> int:
    """The demo's rule: subsets of about a third of the images, 8 to 100."""
    return max(8, min(100, n // 3 + 4))


# --------------------------------------------------------------------------------------------
# runs


def read_stage_manifests(ws: Path) -> dict[str, dict[str, float]]:
    """Per stage: ``{"s": wall_time_s, "peak_mib": peak RSS MiB}`` from the manifests."""
    out: dict[str, dict[str, float]] = {}
    for stage in STAGES:
        path = ws / stage / "manifest.json"
        if path.is_file():
            m = json.loads(path.read_text())
            out[stage] = {
                "s": round(float(m.get("wall_time_s", 0.0)), 2),
                "peak_mib": round(float(m.get("peak_rss_bytes", 0)) / MIB, 1),
            }
    return out


def evaluate(ws: Path, data: Path, model: Path | None, points: Path | None) -> dict[str, Any]:
    """``merg3r eval`` in a subprocess; returns the metrics we tabulate."""
    cmd = [*merg3r(), "eval", str(ws), "-r", str(data)]
    if model is not None:
        cmd += ["-p", str(model)]
    has_ref_points = (data / "gt" / "points.ply").is_file()
    if points is not None and points.is_file() and has_ref_points:
        cmd += ["--points", str(points)]
    run_measured(cmd, ws / "eval.log")
    m = json.loads((ws / "eval" / "metrics.json").read_text())
    cam = m["cameras"]
    traj = cam.get("trajectory") or {}
    pts = m.get("points") or {}
    return {
        "registered": m["num_registered"],
        "images": m["num_reference_images"],
        "registered_fraction": round(m["registered_fraction"], 4),
        "rra30": round(cam["rra"]["RRA@30"], 2),
        "rta30": round(cam["rta"]["RTA@30"], 2),
        "rra5": round(cam["rra"]["RRA@5"], 2),
        "rta5": round(cam["rta"]["RTA@5"], 2),
        "auc30": round(cam["auc"]["AUC@30"], 2),
        "ate": traj.get("ate"),
        "rre_deg": traj.get("rre"),
        "rte": traj.get("rte"),
        "accuracy": pts.get("accuracy_mean"),
        "completion": pts.get("completion_mean"),
    }


def run_ours(
    data: Path, n: int, ws: Path, split: bool = False, size: int | None = None
) -> dict[str, Any]:
    """The default offline pipeline with SIFT matching; see the module docstring.

    ``split``: ``partition.subset_size`` = ``size``, or by the demo's rule
    (:func:`subset_size`) when None, instead of the default 100, so that small scenes are split.
    """
    settings: dict[str, Any] = {}  # the true defaults of `merg3r run`
    if split:
        settings["partition.subset_size"] = size or subset_size(n)
    # a partial model is a result to score, not a failure of the benchmark
    cmd = [*merg3r(), "run", str(data / "images"), "-w", str(ws), "--accept-partial"]
    for key, value in settings.items():
        cmd += ["--set", f"{key}={value}"]
    ws.mkdir(parents=True, exist_ok=True)
    wall, peak = run_measured(cmd, ws.parent / f"{ws.name}.run.log")
    row: dict[str, Any] = {
        "settings": settings,
        "total_s": round(wall, 2),
        "peak_mib": round(peak / MIB, 1),
        "stages": read_stage_manifests(ws),
    }
    row.update(evaluate(ws, data, None, ws / "export" / "dense.ply"))
    return row


def our_pairs(ws: Path) -> list[tuple[str, str]]:
    """Candidate pairs of our ``match`` stage as image names (relative paths)."""
    import pyarrow.parquet as pq

    cat = pq.read_table(ws / "embed" / "catalog.parquet", columns=["image_id", "relpath"])
    name = dict(zip(cat["image_id"].to_pylist(), cat["relpath"].to_pylist(), strict=True))
    pairs = pq.read_table(ws / "match" / "pairs.parquet", columns=["image_a", "image_b"])
    return [
        (name[a], name[b])
        for a, b in zip(pairs["image_a"].to_pylist(), pairs["image_b"].to_pylist(), strict=True)
    ]


def run_colmap(
    data: Path,
    out: Path,
    variants: list[str],
    threads: int,
    pairs: list[tuple[str, str]] | None,
    sample_images: int = 64,
    resume: bool = False,
    map_limit_s: float | None = None,
) -> list[dict[str, Any]]:
    """The COLMAP ``variants`` of one scene in one fresh worker process, each scored by
    ``merg3r eval``; one row per variant (``colmap-bound``: a time only, see the module
    docstring; ``sample_images``: the size of its random sample). ``resume``: keep the stages
    that an earlier worker in ``out`` finished (see :func:`colmap_worker`). ``map_limit_s``:
    a mapping still running after that many seconds is stopped; its row then has
    ``unfinished: True``, no accuracy, and a ``total_s`` that is a lower bound.

    SIFT extraction runs once; exhaustive matching once for ``colmap-global`` and
    ``colmap-incremental`` (on a copy of the database holding the features), matching of our
    pairs once for ``colmap-global-ourpairs``. A variant's ``total_s`` is the sum of the
    stages it used (extraction + its matching + its mapping), its ``peak_mib`` the largest
    peak of those stages; ``worker_peak_mib`` is the worker process's peak (all variants).
    """
    out.mkdir(parents=True, exist_ok=True)
    job = {
        "images": str(data / "images"),
        "out": str(out),
        "variants": variants,
        "threads": threads,
        "pairs": pairs,
        "sample_images": sample_images,
        "resume": resume,
        "map_limit_s": map_limit_s,
    }
    (out / "job.json").write_text(json.dumps(job))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(out / "job.json")]
    _wall, peak = run_measured(cmd, out / "worker.log")
    res = json.loads((out / "result.json").read_text())
    rows = []
    for variant in variants:
        v = res["variants"][variant]
        stages = {k: res["stages"][k] for k in v["stages"]}
        if variant == "colmap-bound":
            rows.append(
                {
                    "method": variant,
                    "bound": True,
                    "settings": {"num_threads": threads, **v["sample"]},
                    "total_s": v["total_s"],
                    "peak_mib": max(st["peak_mib"] for st in stages.values()),
                    "worker_peak_mib": round(peak / MIB, 1),
                    "stages": stages,
                }
            )
            continue
        row: dict[str, Any] = {
            "method": variant,
            "settings": {
                "mapper": v["mapper"],
                "matching": v["matching"],
                "num_pairs": v["num_pairs"],
                "num_threads": threads,
            },
            "total_s": round(sum(st["s"] for st in stages.values()), 2),
            "peak_mib": max(st["peak_mib"] for st in stages.values()),
            "worker_peak_mib": round(peak / MIB, 1),
            "stages": stages,
            "num_models": v["num_models"],
        }
        if v.get("unfinished"):
            row.update({"unfinished": True, "map_limit_s": v["map_limit_s"]})
        elif v["model"] is None:
            row.update({"registered": 0, "registered_fraction": 0.0, "auc30": 0.0})
        else:
            ev = out / variant
            row.update(evaluate(ev, data, Path(v["model"]), Path(v["points"])))
        rows.append(row)
    return rows


def _stage_numbers(mon: Any) -> dict[str, float]:
    """Seconds and peak MiB of a finished :class:`~merg3r_flow.resources.ResourceMonitor`."""
    return {"s": round(mon.wall_time_s, 2), "peak_mib": round(mon.peak_rss_bytes / MIB, 1)}


def colmap_worker(job_path: Path) -> None:
    """COLMAP SIFT, matching and mapping of every requested variant in this process; writes
    ``result.json`` (per stage seconds and peak MiB, per variant its model).

    With ``job["resume"]``, a stage that an earlier worker of the same job finished (listed in
    ``progress.json`` with its database or model still there) is not run again and keeps its
    recorded time: a long scene can be completed in several sittings. A stage stopped midway
    starts over.
    """
    import pycolmap

    from merg3r_flow.resources import ResourceMonitor

    job = json.loads(job_path.read_text())
    out = Path(job["out"])
    image_dir = Path(job["images"])
    threads = int(job["threads"])
    variants: list[str] = job["variants"]
    pycolmap.set_random_seed(0)
    pycolmap.logging.minloglevel = 2
    names = sorted(p.name for p in image_dir.iterdir() if p.is_file())
    key = {k: job[k] for k in ("images", "threads", "pairs", "sample_images")}
    progress_path = out / "progress.json"
    progress: dict[str, Any] = {"job": key, "stages": {}, "variants": {}}
    if job.get("resume") and progress_path.is_file():
        earlier = json.loads(progress_path.read_text())
        if earlier.get("job") == key:
            progress = earlier
    stages: dict[str, dict[str, float]] = progress["stages"]

    def save() -> None:
        tmp = progress_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(progress, indent=1))
        tmp.replace(progress_path)

    def record(stage: str, mon: ResourceMonitor) -> None:
        stages[stage] = _stage_numbers(mon)
        save()

    def done(stage: str, path: Path) -> bool:
        if stage in stages and path.exists():
            print(f"{stage}: done in an earlier sitting ({stages[stage]['s']} s)", flush=True)
            return True
        stages.pop(stage, None)
        return False

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.use_gpu = False
    features_db = out / "features.db"
    if not done("extract", features_db):
        features_db.unlink(missing_ok=True)
        with ResourceMonitor() as mon:
            _extract(features_db, image_dir, names, extraction)
        record("extract", mon)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    matching.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    databases: dict[str, tuple[Path, int]] = {}
    if any(v in variants for v in ("colmap-global", "colmap-incremental")):
        db = out / "exhaustive.db"
        if not done("match-exhaustive", db):
            shutil.copyfile(features_db, db)
            with ResourceMonitor() as mon:
                _match_exhaustive(db, matching, verification)
            record("match-exhaustive", mon)
        databases["exhaustive"] = (db, len(names) * (len(names) - 1) // 2)
    if any(VARIANTS[v][1] == "ourpairs" for v in variants if v in VARIANTS):
        db = out / "ourpairs.db"
        if not done("match-ourpairs", db):
            shutil.copyfile(features_db, db)
            pairs_file = out / "pairs.txt"
            pairs_file.write_text("".join(f"{a} {b}\n" for a, b in job["pairs"]))
            imported = pycolmap.ImportedPairingOptions()
            imported.match_list_path = str(pairs_file)
            with ResourceMonitor() as mon:
                pycolmap.match_image_pairs(
                    db,
                    matching_options=matching,
                    pairing_options=imported,
                    verification_options=verification,
                    device=pycolmap.Device.cpu,
                )
            record("match-ourpairs", mon)
        databases["ourpairs"] = (db, len(job["pairs"]))
    result: dict[str, Any] = {"stages": stages, "variants": progress["variants"]}
    if "colmap-bound" in variants:
        result["variants"]["colmap-bound"] = _colmap_bound(
            out,
            image_dir,
            names,
            int(job["sample_images"]),
            extraction,
            matching,
            verification,
            stages,
            record,
        )
    for variant in (v for v in variants if v != "colmap-bound"):
        mapper, matched = VARIANTS[variant]
        db, num_pairs = databases[matched]
        map_stage = f"{mapper}-mapping-{matched}"
        entry = progress["variants"].get(variant)
        model_dir = out / variant / "best"
        if entry is not None and done(map_stage, model_dir if entry["model"] else db):
            continue
        limit = job.get("map_limit_s")
        if limit is None:
            entry = _colmap_map(out / variant, db, image_dir, mapper, threads, map_stage, record)
        else:
            entry = _colmap_map_limited(
                out / variant, db, image_dir, mapper, threads, map_stage, float(limit)
            )
            stages[map_stage] = entry.pop("stage")
        progress["variants"][variant] = entry
        progress["variants"][variant].update(
            {
                "matching": matched,
                "num_pairs": num_pairs,
                "stages": ["extract", f"match-{matched}", map_stage],
            }
        )
        save()
    (out / "result.json").write_text(json.dumps(result, indent=1))


#: variant -> (mapper, matching) of the COLMAP peers that map
VARIANTS = {
    "colmap-global": ("global", "exhaustive"),
    "colmap-incremental": ("incremental", "exhaustive"),
    "colmap-global-ourpairs": ("global", "ourpairs"),
    "colmap-hierarchical-ourpairs": ("hierarchical", "ourpairs"),
}


def _colmap_map(
    out: Path, db: Path, image_dir: Path, mapper: str, threads: int, stage: str, record: Any
) -> dict[str, Any]:
    """One COLMAP mapping (``global``, ``incremental`` or ``hierarchical``) of database ``db``;
    the largest model written to ``out/best`` with its points in ``out/points.ply``."""
    import numpy as np
    import pycolmap

    from merg3r_flow.io.ply import write_ply
    from merg3r_flow.resources import ResourceMonitor

    sparse = out / "sparse"
    shutil.rmtree(sparse, ignore_errors=True)
    sparse.mkdir(parents=True)
    with ResourceMonitor() as mon:
        if mapper == "global":
            gopts = pycolmap.GlobalPipelineOptions()
            gopts.num_threads = threads
            gopts.random_seed = 0
            gopts.mapper.num_threads = threads
            gopts.mapper.random_seed = 0
            gopts.mapper.global_positioning.use_gpu = False
            gopts.mapper.bundle_adjustment.ceres.use_gpu = False
            models = pycolmap.global_mapping(db, image_dir, sparse, options=gopts)
        elif mapper == "incremental":
            iopts = pycolmap.IncrementalPipelineOptions()
            iopts.num_threads = threads
            iopts.random_seed = 0
            iopts.mapper.num_threads = threads
            iopts.mapper.random_seed = 0
            models = pycolmap.incremental_mapping(db, image_dir, sparse, options=iopts)
        else:  # COLMAP's own divide and conquer: clusters mapped incrementally, then merged
            hopts = pycolmap.HierarchicalPipelineOptions()
            hopts.num_threads = threads
            hopts.num_workers = 1  # one cluster at a time; each mapping uses every thread
            hopts.incremental_options.num_threads = threads
            hopts.incremental_options.random_seed = 0
            models = pycolmap.hierarchical_mapping(db, image_dir, sparse, options=hopts)
    record(stage, mon)
    entry: dict[str, Any] = {
        "mapper": mapper,
        "num_models": len(models),
        "model": None,
        "points": None,
    }
    if models:
        rec = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
        model_dir = out / "best"
        shutil.rmtree(model_dir, ignore_errors=True)
        model_dir.mkdir()
        rec.write(model_dir)
        xyz = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
        write_ply(out / "points.ply", xyz)
        entry.update({"model": str(model_dir), "points": str(out / "points.ply")})
    return entry


def _colmap_map_limited(
    out: Path, db: Path, image_dir: Path, mapper: str, threads: int, stage: str, limit_s: float
) -> dict[str, Any]:
    """:func:`_colmap_map` in a fresh process (``--map-worker``), stopped after ``limit_s``
    seconds. Returns its entry plus ``"stage"`` (seconds and peak MiB of the mapping: the
    child's own, or for a stopped one the limit and ``unfinished``)."""
    out.mkdir(parents=True, exist_ok=True)
    job = out / f"{stage}.job.json"
    answer = out / f"{stage}.result.json"
    answer.unlink(missing_ok=True)
    job.write_text(
        json.dumps(
            {
                "out": str(out),
                "db": str(db),
                "images": str(image_dir),
                "mapper": mapper,
                "threads": threads,
                "stage": stage,
                "answer": str(answer),
            }
        )
    )
    cmd = [sys.executable, str(Path(__file__).resolve()), "--map-worker", str(job)]
    start = time.perf_counter()
    with (out / f"{stage}.log").open("w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        try:
            rc = proc.wait(timeout=limit_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            waited = round(time.perf_counter() - start, 2)
            print(f"{stage}: stopped after {waited} s (limit {limit_s:g} s)", flush=True)
            return {
                "mapper": mapper,
                "num_models": 0,
                "model": None,
                "points": None,
                "unfinished": True,
                "map_limit_s": limit_s,
                "stage": {"s": waited, "peak_mib": 0.0, "unfinished": True},
            }
    if rc != 0:
        raise RuntimeError(f"{stage} failed ({rc}): see {out / f'{stage}.log'}")
    return json.loads(answer.read_text())


def map_worker(job_path: Path) -> None:
    """The child of :func:`_colmap_map_limited`: one mapping, its entry and stage record
    written to the job's ``answer`` file."""
    import pycolmap

    job = json.loads(job_path.read_text())
    pycolmap.set_random_seed(0)
    pycolmap.logging.minloglevel = 2
    recorded: dict[str, dict[str, float]] = {}

    def record(stage: str, mon: Any) -> None:
        recorded[stage] = _stage_numbers(mon)

    entry = _colmap_map(
        Path(job["out"]),
        Path(job["db"]),
        Path(job["images"]),
        job["mapper"],
        int(job["threads"]),
        job["stage"],
        record,
    )
    entry["stage"] = recorded[job["stage"]]
    tmp = Path(job["answer"]).with_suffix(".tmp")
    tmp.write_text(json.dumps(entry))
    tmp.replace(job["answer"])


def _extract(db: Path, image_dir: Path, names: list[str], extraction: Any) -> None:
    """COLMAP SIFT of ``names`` into database ``db`` (one camera per image size, CPU)."""
    import pycolmap

    pycolmap.extract_features(
        db,
        image_dir,
        image_names=names,
        camera_mode=pycolmap.CameraMode.AUTO,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )


def _match_exhaustive(db: Path, matching: Any, verification: Any) -> None:
    """COLMAP's exhaustive matching and two-view verification of every pair in ``db`` (CPU)."""
    import pycolmap

    pycolmap.match_exhaustive(
        db, matching_options=matching, verification_options=verification, device=pycolmap.Device.cpu
    )


def _colmap_bound(
    out: Path,
    image_dir: Path,
    names: list[str],
    sample_images: int,
    extraction: Any,
    matching: Any,
    verification: Any,
    stages: dict[str, dict[str, float]],
    record: Any,
) -> dict[str, Any]:
    """``colmap-bound`` (see the module docstring): exhaustive matching of a random sample of
    the images (their features extracted again, untimed, into a database of their own), its
    time scaled to all pairs, plus the measured extraction of every image."""
    import numpy as np

    from merg3r_flow.resources import ResourceMonitor

    m = min(len(names), sample_images)
    rng = np.random.default_rng(0)
    sample = sorted(names[i] for i in rng.choice(len(names), m, replace=False))
    db = out / "sample.db"
    db.unlink(missing_ok=True)
    _extract(db, image_dir, sample, extraction)
    with ResourceMonitor() as mon:
        _match_exhaustive(db, matching, verification)
    record("match-exhaustive-sample", mon)
    sample_pairs = m * (m - 1) // 2
    all_pairs = len(names) * (len(names) - 1) // 2
    match_s = stages["match-exhaustive-sample"]["s"] * all_pairs / max(sample_pairs, 1)
    return {
        "stages": ["extract", "match-exhaustive-sample"],
        "sample": {
            "sample_images": m,
            "sample_pairs": sample_pairs,
            "num_pairs": all_pairs,
            "match_exhaustive_estimate_s": round(match_s, 1),
        },
        "total_s": round(stages["extract"]["s"] + match_s, 1),
    }


# --------------------------------------------------------------------------------------------
# tables


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def run_scene(
    label: str,
    data: Path,
    n: int,
    root: Path,
    peers: list[str],
    threads: int,
    size: int | None = None,
    sample_images: int = 64,
    save: Any = None,
    resume: bool = False,
    map_limit_s: float | None = None,
) -> list[dict[str, Any]]:
    """Every requested peer on one scene; failures become rows with an ``error``.
    ``size``: the subset size of ``ours-split`` (None: the demo's rule); ``sample_images``: that
    of ``colmap-bound``; ``save(rows)`` is called after each of our runs (a long scene keeps
    them when the COLMAP worker after them is stopped); ``resume``: the COLMAP worker keeps the
    stages an earlier one finished in ``root``; ``map_limit_s``: see :func:`run_colmap`."""
    base: dict[str, Any] = {"scene": label, "images": n}
    rows: list[dict[str, Any]] = []
    pairs = None
    if "ours" in peers:
        ws = root / "ours"
        try:
            rows.append({**base, "method": "ours", **run_ours(data, n, ws)})
            pairs = our_pairs(ws)
        except RuntimeError as exc:
            print(str(exc)[-2000:], flush=True)
            rows.append({**base, "method": "ours", "error": str(exc).splitlines()[0]})
        if save is not None:
            save(rows)
    if "ours-split" in peers:
        ws = root / "ours-split"
        try:
            res = run_ours(data, n, ws, split=True, size=size)
            rows.append({**base, "method": "ours-split", **res})
        except RuntimeError as exc:
            print(str(exc)[-2000:], flush=True)
            rows.append({**base, "method": "ours-split", "error": str(exc).splitlines()[0]})
        if save is not None:
            save(rows)
    variants = [p for p in peers if p not in ("ours", "ours-split")]
    if pairs is None and (root / "ours" / "match" / "pairs.parquet").is_file():
        pairs = our_pairs(root / "ours")  # resumed: the 'ours' run of an earlier sitting
    for v in [v for v in variants if v.endswith("-ourpairs")] if pairs is None else []:
        variants.remove(v)
        rows.append({**base, "method": v, "error": "needs the 'ours' run"})
    if variants:
        try:
            rows.extend(
                {**base, **r}
                for r in run_colmap(
                    data, root, variants, threads, pairs, sample_images, resume, map_limit_s
                )
            )
        except RuntimeError as exc:
            print(str(exc)[-2000:], flush=True)
            rows.extend({**base, "method": v, "error": str(exc).splitlines()[0]} for v in variants)
    for r in rows:
        r.setdefault("total_s", 0.0)
        r.setdefault("peak_mib", 0.0)
    return rows


def print_tables(rows: list[dict[str, Any]]) -> str:
    """Markdown tables (accuracy/time and per-stage); returns the text printed."""
    lines = [
        "| scene | method | registered | AUC@30 | RRA@30 | RTA@30 | ATE | accuracy / completion "
        "| total s | peak MiB | s vs COLMAP global |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    # the time to divide by: COLMAP global's, else its lower bound (the ratio is then a bound)
    bound = {r["scene"]: r["total_s"] for r in rows if r.get("bound") and "error" not in r}
    glob = {r["scene"]: r["total_s"] for r in rows if r["method"] == "colmap-global"}
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['scene']} | {r['method']} | failed: {r['error'][:80]} |")
            continue
        if r.get("bound"):
            st = r["settings"]
            lines.append(
                f"| {r['scene']} | {r['method']} | - (no mapping) | - | - | - | - | - | "
                f">= {r['total_s']:.1f} (matching estimated from {st['sample_pairs']:,} of "
                f"{st['num_pairs']:,} pairs) | {r['peak_mib']:.0f} | - |"
            )
            continue
        if r.get("unfinished"):
            lines.append(
                f"| {r['scene']} | {r['method']} | not finished: mapping stopped after "
                f"{r['map_limit_s']:g} s | - | - | - | - | - | >= {r['total_s']:.1f} | "
                f"{r['peak_mib']:.0f} | - |"
            )
            continue
        if r["scene"] in glob:
            ratio: Any = r["total_s"] / glob[r["scene"]]
        elif r["scene"] in bound:
            ratio = f"<= {r['total_s'] / bound[r['scene']]:.3g} (bound)"
        else:
            ratio = None
        pts = (
            f"{_fmt(r.get('accuracy'), 3)} / {_fmt(r.get('completion'), 3)}"
            if r.get("accuracy") is not None
            else "-"
        )
        lines.append(
            f"| {r['scene']} | {r['method']} | {r.get('registered', 0)}/{r['images']} | "
            f"{_fmt(r.get('auc30'))} | {_fmt(r.get('rra30'))} | {_fmt(r.get('rta30'))} | "
            f"{_fmt(r.get('ate'), 3)} | {pts} | {r['total_s']:.1f} | {r['peak_mib']:.0f} | "
            f"{_fmt(ratio, 3)} |"
        )
    lines += ["", "| scene | method | stage: seconds (peak MiB) |", "|---|---|---|"]
    for r in rows:
        if "stages" in r:
            stages = ", ".join(
                f"{k} {v['s']:.1f} ({v['peak_mib']:.0f})" for k, v in r["stages"].items()
            )
            lines.append(f"| {r['scene']} | {r['method']} | {stages} |")
    text = "\n".join(lines)
    print(text)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the 3 small scenes (~6 min)")
    parser.add_argument("--scenes", nargs="+", default=None, help="scene specs (see above)")
    parser.add_argument("--peers", nargs="+", default=PEERS, choices=PEERS + EXTRA_PEERS)
    parser.add_argument(
        "--colmap-threads", type=int, default=-1, help="COLMAP num_threads (-1: all cores)"
    )
    parser.add_argument(
        "--colmap-sample-images",
        type=int,
        default=64,
        help="colmap-bound: images drawn at random and matched exhaustively (default 64)",
    )
    parser.add_argument(
        "--colmap-map-limit",
        type=float,
        default=None,
        help="stop a COLMAP mapping after this many seconds (its row: a lower bound)",
    )
    parser.add_argument("--keep", type=Path, default=None, help="keep workspaces in DIR")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument(
        "--resume", action="store_true", help="keep the rows already in --out, run the rest"
    )
    parser.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--map-worker", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        colmap_worker(args.worker)
        return
    if args.map_worker is not None:
        map_worker(args.map_worker)
        return
    scenes = args.scenes or (QUICK_SCENES if args.quick else FULL_SCENES)
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_peers_"))
    root.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    if args.resume and args.out.is_file():
        rows = [r for r in json.loads(args.out.read_text())["rows"] if "error" not in r]
        print(f"resuming: {len(rows)} rows from {args.out}", flush=True)
    start = time.perf_counter()
    try:
        for full_spec in scenes:
            spec, size = split_spec(full_spec)
            label, data, n = prepare_scene(spec, root)
            if size is not None:
                label = f"{label} (T={size})"
            done = {r["method"] for r in rows if r["scene"] == label}
            todo = [p for p in args.peers if p not in done]
            if not todo:
                continue
            key = full_spec.replace(":", "_").replace("/", "_").replace("@", "_T")
            load = [round(v, 2) for v in os.getloadavg()]

            def save(
                new: list[dict[str, Any]], load: list[float] = load, size: int | None = size
            ) -> None:
                # after every run: a crash or a stop keeps what finished (rerun with --resume)
                for r in new:
                    r["load_at_start"] = load  # 1, 5, 15 min load averages at the scene's start
                    if size is not None and r["method"] == "ours-split":
                        r["subset_size"] = size
                write_results(
                    args.out, args, skip=("worker", "map_worker"), rows=rows + new, table=""
                )

            new = run_scene(
                label,
                data,
                n,
                root / key,
                todo,
                args.colmap_threads,
                size,
                sample_images=args.colmap_sample_images,
                save=save,
                resume=args.resume,
                map_limit_s=args.colmap_map_limit,
            )
            save(new)
            rows.extend(new)
            for r in new:
                print(
                    f"    {r['method']}: registered {r.get('registered', '-')}/{n} AUC@30 "
                    f"{r.get('auc30')} ATE {r.get('ate')} {r['total_s']:.1f} s "
                    f"{r['peak_mib']:.0f} MiB (load {load[0]})",
                    flush=True,
                )
            print(f"[{time.perf_counter() - start:6.0f} s] {label} done", flush=True)
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    total = time.perf_counter() - start
    text = print_tables(rows)
    write_results(
        args.out,
        args,
        skip=("worker", "map_worker"),
        total_seconds=round(total, 1),
        rows=rows,
        table=text,
    )
    print(f"total {total:.0f} s; wrote {args.out}")


if __name__ == "__main__":
    main()
