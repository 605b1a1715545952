"""Wall time and accuracy of the ``colmap`` geometry backend on one subset.

Scenes: a 30-frame synthetic room orbit at 320 x 240 (made here in a temporary folder) and the
16-view ``temple_ring`` of ../shared/data (skipped when absent). For each scene and thread
setting, one ``Backend.predict`` call over the whole scene as a single subset, reporting:

- ``seconds``: wall time of ``predict`` (images + features + matching + mapping + conversion);
  ``extract_s``: image writing and SIFT extraction; ``match_s``: matching and verification;
- ``registered``: frames registered / frames;
- ``rot_med``, ``rot_max``: rotation errors (deg) after a Sim(3) fit of camera centres to the
  reference; ``depth_med``: median relative error of the Sim(3)-scaled sparse depth against the
  synthetic ground-truth depth (synthetic scenes only);
- ``k1``: largest |k1| when the camera model has radial distortion.

Usage: ``python benchmarks/bench_colmap_backend.py [--threads 1,-1] [--out FILE]``.
Prints a table and writes JSON (default benchmarks/results/bench_colmap_backend.json).
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from merg3r_flow.backends.base import SubsetInput, SubsetPrediction
from merg3r_flow.backends.colmap_sfm import Backend, Options
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.geometry.rotations import rotation_angle
from merg3r_flow.geometry.sim3 import umeyama
from merg3r_flow.io.reference import load_reference

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def _subset(root: Path, names: list[str]) -> SubsetInput:
    from PIL import Image

    paths = tuple(root / "images" / n for n in names)
    sizes = []
    for p in paths:
        with Image.open(p) as im:
            sizes.append(im.size)
    return SubsetInput(0, np.arange(len(names)), paths, np.asarray(sizes), tuple(names), root)


def _errors(pred: SubsetPrediction, cameras: CameraSet) -> tuple[np.ndarray, float]:
    """Rotation errors (deg) of registered frames after a Sim(3) fit, and the fit's scale."""
    reg = pred.registered
    R = pred.cam_from_world[reg, :, :3]
    C = -np.einsum("nji,nj->ni", R, pred.cam_from_world[reg, :, 3])
    s, Ra, _t = umeyama(C, cameras.centers()[reg])
    rel = R @ Ra.T @ np.transpose(cameras.R[reg], (0, 2, 1))
    return np.degrees(rotation_angle(rel)), s


def _depth_error(pred: SubsetPrediction, root: Path, names: list[str], s: float) -> float:
    import zarr

    group = zarr.open_group(str(root / "gt" / "depth.zarr"), mode="r")
    row_of = {n: i for i, n in enumerate(group.attrs["image_names"])}
    rel = []
    for i in np.flatnonzero(pred.registered):
        rows, cols = np.nonzero(pred.depth[i])
        inv = np.linalg.inv(np.vstack([pred.pred_from_orig[i], [0, 0, 1]]))
        xy = inv[:2] @ np.stack([cols, rows, np.ones_like(cols)])
        gt = np.asarray(group["depth"][row_of[names[i]]])
        c = np.clip(np.round(xy[0]).astype(int), 0, gt.shape[1] - 1)
        r = np.clip(np.round(xy[1]).astype(int), 0, gt.shape[0] - 1)
        ok = gt[r, c] > 0
        rel.append(np.abs(s * pred.depth[i, rows, cols][ok] / gt[r, c][ok] - 1.0))
    return float(np.median(np.concatenate(rel))) if rel else float("nan")


def _scenes(tmp: Path) -> list[tuple[str, Path, bool]]:
    from merg3r_flow.synth import SynthOptions, generate

    room = tmp / "room30"
    generate(
        SynthOptions(
            scene="room", num_frames=30, width=320, height=240, texture_size=256, cloud_points=2000
        ),
        room,
    )
    scenes = [("synth room 30 @320x240", room, True)]
    if (SHARED / "temple_ring" / "images").is_dir():
        scenes.append(("temple_ring 16 @640x480", SHARED / "temple_ring", False))
    return scenes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", default="1,-1", help="comma-separated num_threads values")
    parser.add_argument(
        "--out", type=Path, default=REPO / "benchmarks" / "results" / "bench_colmap_backend.json"
    )
    args = parser.parse_args()
    threads = [int(v) for v in args.threads.split(",")]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-colmap-") as tmp:
        for label, root, synthetic in _scenes(Path(tmp)):
            ref = load_reference(root)
            names = list(ref.video_order or sorted(ref.cameras.names))
            subset = _subset(root, names)
            cameras = ref.cameras.select(names)
            for n in threads:
                start = time.perf_counter()
                pred = Backend(Options(num_threads=n)).predict(subset)
                seconds = time.perf_counter() - start
                rot, s = _errors(pred, cameras)
                rows.append(
                    {
                        "scene": label,
                        "num_threads": n,
                        "seconds": round(seconds, 2),
                        "extract_s": round(float(pred.info["extract_seconds"]), 2),
                        "match_s": round(float(pred.info["match_seconds"]), 2),
                        "registered": f"{int(pred.registered.sum())}/{len(names)}",
                        "rot_med": round(float(np.median(rot)), 3),
                        "rot_max": round(float(rot.max()), 3),
                        "depth_med": round(_depth_error(pred, root, names, s), 4)
                        if synthetic
                        else None,
                        "k1": pred.info.get("k1_max_abs"),
                    }
                )
                print(rows[-1], flush=True)
    keys = list(rows[0])
    print(" | ".join(keys))
    for row in rows:
        print(" | ".join(str(row[k]) for k in keys))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"machine": platform.processor() or platform.machine(), "rows": rows}, indent=2)
        + "\n"
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
