"""Compare global-descriptor backends by ordering quality (the `embed` stage's default choice).

For every scene (a procedural panning "video" made here, the synthetic datasets of
``merg3r_flow.synth.generate`` when that exists, and the ../shared/data scenes with reference
cameras) and every backend, with descriptors compared by cosine similarity:

- ``nn_dist``: mean ground-truth camera-centre distance from each image to its descriptor
  nearest neighbour, divided by the mean distance between consecutive frames of the true order
  (scenes without a true order: divided by the mean distance to the true nearest camera).
- ``nn_oracle``: the same mean distance divided by the mean distance to the true nearest camera
  (1.0 is perfect, for every scene).
- ``r5_video``: recall@5 of the true video neighbours (order index +-1, +-2); ordered scenes only.
- ``r5_gtnn``: recall@5 of the 4 cameras nearest in ground truth.
- ``path`` (when ``merg3r_flow.ordering.order_images`` exists): mean GT distance between
  consecutive frames of the solved path / of the true order (random order shown for scale).

Usage: ``python benchmarks/bench_embed.py [--backends a,b] [--scenes x,y] [--out FILE]``.
Prints a table and writes JSON (default benchmarks/results/bench_embed.json).
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from merg3r_flow.descriptors import compute_descriptors, create_backend
from merg3r_flow.errors import UserError

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
ORDERED_SHARED = {"fox", "temple_ring", "fountain_p11", "rgbd_5"}  # name order = capture order


@dataclass
class Scene:
    """Image files with camera centres [N, 3]; ``ordered`` when file order is capture order."""

    name: str
    paths: list[Path]
    centers: np.ndarray
    ordered: bool


def pan_scene(folder: Path, n: int = 60, seed: int = 3) -> Scene:
    """A camera panning over a procedural wall: crops along a smooth random 2-D path.

    The "camera centre" is the crop centre (x, y) and a zoom-derived distance; frames are
    written in a shuffled file order so that names carry no ordering hint.
    """
    import cv2

    rng = np.random.default_rng(seed)
    H, W = 900, 2400
    wall = (rng.random((H // 30, W // 30, 3)) * 255).astype(np.uint8)
    wall = cv2.resize(wall, (W, H), interpolation=cv2.INTER_CUBIC)
    for _ in range(400):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, W)), int(rng.integers(0, H))
        if rng.random() < 0.5:
            cv2.circle(wall, (x, y), int(rng.integers(8, 60)), c, -1)
        else:
            w, h = rng.integers(10, 120, 2)
            cv2.rectangle(wall, (x, y), (x + int(w), y + int(h)), c, -1)
    t = np.linspace(0, 1, n)
    xs = 250 + t * (W - 500) + 60 * np.sin(7 * t)
    ys = H / 2 + 150 * np.sin(3 * t + 1)
    zoom = 1.0 + 0.25 * np.sin(5 * t)
    perm = rng.permutation(n)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(n):
        half = 200 / zoom[k]
        x0, y0 = xs[k] - 1.5 * half, ys[k] - half
        M = np.array([[1 / zoom[k], 0, x0], [0, 1 / zoom[k], y0]])
        crop = cv2.warpAffine(
            wall, M, ((3 * 200), (2 * 200)), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR
        )
        p = folder / f"img_{perm[k]:04d}.png"
        cv2.imwrite(str(p), crop)
        paths.append(p)
    centers = np.stack([xs, ys, 400 / zoom], 1)
    return Scene("pan_synthetic", paths, centers, ordered=True)


def shared_scene(name: str) -> Scene | None:
    import pycolmap

    root = SHARED / name
    if not (root / "gt" / "images.txt").is_file():
        return None
    rec = pycolmap.Reconstruction(str(root / "gt"))
    items = sorted((im.name, np.asarray(im.projection_center())) for im in rec.images.values())
    paths = [root / "images" / nm for nm, _ in items]
    return Scene(name, paths, np.stack([c for _, c in items]), ordered=name in ORDERED_SHARED)


def synth_scenes(tmp: Path) -> Iterator[Scene]:
    """Datasets from merg3r_flow.synth.generate, when that module exists."""
    try:
        synth = importlib.import_module("merg3r_flow.synth")
        generate = synth.generate
    except (ImportError, AttributeError):
        print("merg3r_flow.synth.generate not available: synthetic datasets skipped")
        return
    import pycolmap

    out = tmp / "synth"
    generate(synth.SynthOptions(scene="room", num_frames=60, texture_size=256), out)
    scene = json.loads((out / "gt" / "scene.json").read_text())
    rec = pycolmap.Reconstruction(str(out / "gt"))
    centre = {im.name: np.asarray(im.projection_center()) for im in rec.images.values()}
    frames = [
        f for f in scene["frames"] if f.get("role", "scene") == "scene" and f["name"] in centre
    ]
    frames.sort(key=lambda f: (f.get("video_index", 0), f["name"]))
    yield Scene(
        "synth",
        [out / "images" / f["name"] for f in frames],
        np.stack([centre[f["name"]] for f in frames]),
        ordered=True,
    )


def _recall(top: np.ndarray, truth: list[np.ndarray]) -> float:
    vals = [len(set(t).intersection(top[i])) / len(t) for i, t in enumerate(truth) if len(t)]
    return float(np.mean(vals)) if vals else float("nan")


def evaluate(desc: np.ndarray, scene: Scene) -> dict[str, float]:
    n = len(scene.paths)
    sim = desc @ desc.T
    np.fill_diagonal(sim, -np.inf)
    nn = sim.argmax(1)
    top5 = np.argsort(-sim, axis=1)[:, :5]
    d = np.linalg.norm(scene.centers[:, None] - scene.centers[None], axis=2)
    dd = d.copy()
    np.fill_diagonal(dd, np.inf)
    nn_d = float(d[np.arange(n), nn].mean())
    oracle_d = float(dd.min(1).mean())
    consec = float(np.linalg.norm(np.diff(scene.centers, axis=0), axis=1).mean())
    gtnn = [np.argsort(dd[i])[:4] for i in range(n)]
    res = {
        "nn_dist": nn_d / (consec if scene.ordered else oracle_d),
        "nn_oracle": nn_d / oracle_d,
        "r5_gtnn": _recall(top5, gtnn),
        "r5_video": float("nan"),
    }
    if scene.ordered:
        video = [
            np.array([j for j in (i - 2, i - 1, i + 1, i + 2) if 0 <= j < n]) for i in range(n)
        ]
        res["r5_video"] = _recall(top5, video)
    try:
        order_images = importlib.import_module("merg3r_flow.ordering").order_images
    except (ImportError, AttributeError):
        return res
    path = np.asarray(order_images(desc).path)
    step = lambda p: float(np.linalg.norm(np.diff(scene.centers[p], axis=0), axis=1).mean())  # noqa: E731
    rand = np.random.default_rng(0).permutation(n)
    res["path"] = step(path) / consec
    res["path_random"] = step(rand) / consec
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--backends", default="aliked-vlad,histogram,tiny,dinov2")
    ap.add_argument(
        "--scenes", default="pan_synthetic,synth,fox,temple_ring,fountain_p11,lego_synthetic,rgbd_5"
    )
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "bench_embed.json"))
    args = ap.parse_args(argv)
    wanted = args.scenes.split(",")
    backends = args.backends.split(",")
    rows = []
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        scenes: list[Scene] = []
        if "pan_synthetic" in wanted:
            scenes.append(pan_scene(tmp / "pan"))
        if "synth" in wanted:
            scenes.extend(synth_scenes(tmp))
        for name in wanted:
            if name not in ("pan_synthetic", "synth"):
                s = shared_scene(name)
                if s is None:
                    print(f"scene {name}: not found under {SHARED}, skipped")
                else:
                    scenes.append(s)
        for bname in backends:
            try:
                backend = create_backend(bname)
            except UserError as exc:
                print(f"backend {bname}: skipped ({exc})")
                rows.append({"backend": bname, "skipped": str(exc)})
                continue
            for scene in scenes:
                t0 = time.perf_counter()
                desc = compute_descriptors(scene.paths, backend)
                dt = time.perf_counter() - t0
                r = {"backend": bname, "scene": scene.name, "n": len(scene.paths)}
                r.update(evaluate(desc, scene))
                r["s_per_image"] = dt / len(scene.paths)
                rows.append(r)
                print(
                    f"{bname:12s} {scene.name:15s} n={r['n']:4d} nn_dist={r['nn_dist']:6.2f} "
                    f"nn_oracle={r['nn_oracle']:6.2f} r5_video={r['r5_video']:5.2f} "
                    f"r5_gtnn={r['r5_gtnn']:5.2f} s/img={r['s_per_image']:.3f}",
                    flush=True,
                )
    scored = [r for r in rows if "skipped" not in r]
    summary = {}
    for bname in backends:
        rs = [r for r in scored if r["backend"] == bname]
        if rs:
            summary[bname] = {
                k: float(np.nanmean([r[k] for r in rs]))
                for k in ("nn_oracle", "r5_video", "r5_gtnn", "s_per_image")
            }
    print("\nmean over scenes:")
    print(f"{'backend':12s} {'nn_oracle':>9s} {'r5_video':>9s} {'r5_gtnn':>9s} {'s/img':>7s}")
    for bname, s in summary.items():
        print(
            f"{bname:12s} {s['nn_oracle']:9.2f} {s['r5_video']:9.2f} {s['r5_gtnn']:9.2f} "
            f"{s['s_per_image']:7.3f}"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"python": sys.version.split()[0], "machine": platform.machine(), "cpu_only": True}
    out.write_text(json.dumps({"meta": meta, "rows": rows, "summary": summary}, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
