"""The SIFT keypoint budget (``embed.max_keypoints``): time and accuracy of the whole pipeline.

For every scene and budget, a fresh ``merg3r run IMAGES -w W --set embed.max_keypoints=K`` in
its own process (``default``: no ``--set``, the true defaults), then ``merg3r eval``. Per row:
features per image as extracted (COLMAP counts keypoints before their second orientations, so
an image holds up to about 1.6 K features), wall time of the run, per stage time from the
manifests, the observations of ``track``, registered images, AUC@30 and ATE. The budgets of a
scene run alternately (repeat 1 of every budget, then repeat 2, ...), so a change of the
machine's speed during the run spreads over all of them; the load average at each start is
in the row.

Scenes as in ``bench_peers.py``: a folder name of ../shared/data or ``synth:SCENE[/TRAJ]:N:WxH``.

    .venv/bin/python benchmarks/bench_keypoints.py --scenes temple_ring fox \\
        [--keypoints default 8192 2048] [--repeats 2] [--keep DIR] [--out FILE] [--resume]

Prints one line per run as it finishes and a table; writes JSON after every run (default
benchmarks/results/bench_keypoints.json); ``--resume`` keeps the rows already in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from bench_peers import evaluate, prepare_scene, read_stage_manifests, run_measured
from common import merg3r, write_results

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "bench_keypoints.json"


def run_one(data: Path, ws: Path, budget: str) -> dict[str, Any]:
    """One run of the pipeline at ``budget`` (``default`` or a keypoint count) and its row."""
    cmd = [*merg3r(), "run", str(data / "images"), "-w", str(ws), "--accept-partial"]
    if budget != "default":
        cmd += ["--set", f"embed.max_keypoints={int(budget)}"]
    load = os.getloadavg()[0]
    ws.mkdir(parents=True, exist_ok=True)
    wall, _peak = run_measured(cmd, ws.parent / f"{ws.name}.run.log")
    embed = json.loads((ws / "embed" / "manifest.json").read_text())["summary"]
    track = json.loads((ws / "track" / "manifest.json").read_text())["summary"]
    row: dict[str, Any] = {
        "load": round(load, 2),
        "total_s": round(wall, 2),
        # embed's summary counts the features it stored, over the images it could read
        "features_per_image": round(embed["keypoints"] / max(embed["usable"], 1), 1),
        "observations": track.get("observations"),
        "stages": read_stage_manifests(ws),
    }
    row.update(evaluate(ws, data, None, None))
    return row


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", nargs="+", required=True, help="scene specs")
    parser.add_argument("--keypoints", nargs="+", default=["default", "8192", "2048"])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--keep", type=Path, default=None, help="keep workspaces in DIR")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--resume", action="store_true", help="keep the rows in --out")
    args = parser.parse_args()
    for k in args.keypoints:
        if k != "default" and not (k.isdigit() and int(k) >= 8):
            raise SystemExit(f"--keypoints {k}: expected 'default' or a count >= 8")
    rows: list[dict[str, Any]] = []
    if args.resume and args.out.is_file():
        rows = json.loads(args.out.read_text()).get("rows", [])
    done = {(r["scene"], r["keypoints"], r["repeat"]) for r in rows}
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_keypoints_"))
    try:
        for spec in args.scenes:
            label, data, n = prepare_scene(spec, root)
            for rep in range(1, args.repeats + 1):
                for budget in args.keypoints:
                    if (label, budget, rep) in done:
                        continue
                    ws = root / f"ws_{data.name}_{budget}_{rep}"
                    shutil.rmtree(ws, ignore_errors=True)
                    row = {"scene": label, "images": n, "keypoints": budget, "repeat": rep}
                    row.update(run_one(data, ws, budget))
                    rows.append(row)
                    print(
                        f"{label:32s} K={budget:>7s} #{rep} load {row['load']:.2f}: "
                        f"{row['features_per_image']:.0f} features/image, "
                        f"{row['total_s']:.1f} s (infer-subset "
                        f"{row['stages'].get('infer-subset', {}).get('s', 0):.1f} s), "
                        f"{row['registered']}/{n}, AUC@30 {row['auc30']:.2f}, "
                        f"ATE {row['ate']:.5f}",
                        flush=True,
                    )
                    write_results(args.out, args, rows=rows)
                    if args.keep is None:
                        shutil.rmtree(ws, ignore_errors=True)
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    print("\n| scene | keypoints | repeat | features / image | total s | infer-subset s | "
          "observations | registered | AUC@30 | ATE | load |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scene']} | {r['keypoints']} | {r['repeat']} | "
              f"{r['features_per_image']:.0f} | {r['total_s']:.1f} | "
              f"{r['stages'].get('infer-subset', {}).get('s', 0):.1f} | {r['observations']} | "
              f"{r['registered']}/{r['images']} | {r['auc30']:.2f} | {r['ate']:.5f} | "
              f"{r['load']:.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
