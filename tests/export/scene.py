"""A tiny synthetic workspace up to ``track``, and bundle-adjust-like tables fabricated from it.

The fabricated "bundle adjustment" moves nothing: its cameras are align's (optionally with one
shared K, a radial distortion k1, and one image left unregistered), its points are the track
points, and each observation's ``error_after`` is the reprojection error computed here with
the test's own projection (:func:`project`), so a reloaded COLMAP model can be checked
against it independently of the code under test.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.export.inputs import BundleAdjusted
from merg3r_flow.pipeline import Pipeline, StageContext, StageResult, StageSpec
from merg3r_flow.schemas.artifacts import AlignedCameraRow
from merg3r_flow.schemas.bundle import BACameraRow, BAObservationRow, BAPointRow
from merg3r_flow.schemas.matching import ObservationRow, TrackRow
from merg3r_flow.store import read_table, write_table

#: largest fabricated error kept by the fake bundle adjustment, pixels.
KEEP_PX = 6.0


def project(X: np.ndarray, pose: np.ndarray, K: np.ndarray, k1: float) -> np.ndarray:
    """[M, 2] OpenCV pixels of world points X [M, 3] (SIMPLE_RADIAL with ``k1``)."""
    cam = X @ pose[:, :3].T + pose[:, 3]
    n = cam[:, :2] / cam[:, 2:3]
    n = n * (1.0 + k1 * np.sum(n * n, axis=1, keepdims=True))
    return n * np.diag(K)[:2] + K[:2, 2]


class FakeBAParams(BaseModel):
    """Options of the fabricated bundle adjustment."""

    model_config = ConfigDict(extra="forbid")

    shared: bool = False
    k1: float = 0.0
    drop_image: int | None = None


def fabricate(
    align_dir: Path, track_dir: Path, out_dir: Path, params: FakeBAParams | None = None
) -> dict[str, int]:
    """Write ``cameras``/``points``/``observations.parquet`` of a BA that changed nothing."""
    params = params or FakeBAParams()
    rows = read_table(align_dir / "cameras.parquet", AlignedCameraRow).to_pylist()
    reg = [r for r in rows if r["registered"] and r["image_id"] != params.drop_image]
    K_mean = np.mean([np.reshape(r["K"], (3, 3)) for r in reg], axis=0)
    f = 0.5 * (K_mean[0, 0] + K_mean[1, 1])
    K_mean[0, 0] = K_mean[1, 1] = f
    cams: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for r in reg:
        K = K_mean if params.shared else np.reshape(r["K"], (3, 3))
        cams[r["image_id"]] = (np.reshape(r["cam_from_world"], (3, 4)), K)

    tracks = read_table(track_dir / "tracks.parquet", TrackRow).to_pydict()
    obs = read_table(track_dir / "observations.parquet", ObservationRow).to_pydict()
    X = np.stack([tracks["x"], tracks["y"], tracks["z"]], axis=1)
    tid = np.asarray(obs["track_id"], np.int64)
    image = np.asarray(obs["image_id"], np.int64)
    xy = np.stack([obs["x"], obs["y"]], axis=1).astype(np.float64)
    error = np.full(len(tid), np.inf)
    for image_id, (pose, K) in cams.items():
        sel = image == image_id
        error[sel] = np.linalg.norm(project(X[tid[sel]], pose, K, params.k1) - xy[sel], axis=1)
    kept = error < KEEP_PX
    counts = np.bincount(tid[kept], minlength=len(X))
    point = counts >= 2
    kept &= point[tid]
    counts = np.bincount(tid[kept], minlength=len(X))
    sums = np.bincount(tid[kept], weights=error[kept], minlength=len(X))
    write_table(
        out_dir / "observations.parquet",
        BAObservationRow,
        {
            "track_id": tid, "image_id": image,
            "keypoint_id": np.asarray(obs["keypoint_id"], np.int32),
            "x": xy[:, 0].astype(np.float32), "y": xy[:, 1].astype(np.float32),
            "error_before": np.where(np.isfinite(error), error, -1).astype(np.float32),
            "error_after": np.where(np.isfinite(error), error, -1).astype(np.float32),
            "kept": kept,
        },
    )  # fmt: skip
    ids = np.flatnonzero(point)
    write_table(
        out_dir / "points.parquet",
        BAPointRow,
        {
            "track_id": ids, "x": X[ids, 0], "y": X[ids, 1], "z": X[ids, 2],
            "confidence": np.asarray(tracks["confidence"], np.float32)[ids],
            "length": counts[ids], "mean_error": (sums[ids] / counts[ids]).astype(np.float32),
            "r": np.asarray(tracks["r"])[ids], "g": np.asarray(tracks["g"])[ids],
            "b": np.asarray(tracks["b"])[ids],
        },
    )  # fmt: skip
    columns: dict[str, list] = {k: [] for k in BACameraRow.model_fields}
    per_image = np.bincount(image[kept], minlength=max(r["image_id"] for r in rows) + 1)
    for r in rows:
        i = r["image_id"]
        on = i in cams
        sel = kept & (image == i)
        for key, value in (
            ("image_id", i), ("registered", on),
            ("cam_from_world", cams[i][0].ravel().tolist() if on else None),
            ("K", cams[i][1].ravel().tolist() if on else None),
            ("k1", params.k1 if on else 0.0),
            ("model", "SIMPLE_RADIAL" if params.k1 else "PINHOLE"),
            ("camera_id", (0 if params.shared else i) if on else None),
            ("width", r["width"]), ("height", r["height"]),
            ("observations", int(per_image[i])),
            ("mean_error", float(error[sel].mean()) if sel.any() else None),
        ):  # fmt: skip
            columns[key].append(value)
    write_table(out_dir / "cameras.parquet", BACameraRow, columns)
    return {"points": int(point.sum()), "kept": int(kept.sum()), "images": len(cams)}


def _fake_ba_run(ctx: StageContext) -> StageResult:
    summary = fabricate(ctx.inputs["align"], ctx.inputs["track"], ctx.out_dir, ctx.params)
    return StageResult(
        outputs=["cameras.parquet", "points.parquet", "observations.parquet"], summary=summary
    )


FAKE_BA = StageSpec(
    name="bundle-adjust",
    help="test stand-in: align cameras and track points as a bundle adjustment's tables",
    params=FakeBAParams,
    upstream=("align", "track"),
    run=_fake_ba_run,
)


def pipeline(real_bundle_adjust: bool = False) -> Pipeline:
    """The project's stages up to track, a bundle-adjust stage (the fake one unless
    ``real_bundle_adjust``), and export."""
    from merg3r_flow.stages import STAGES, export

    base = [s for s in STAGES if s.name not in ("bundle-adjust", "export")]
    ba = next((s for s in STAGES if s.name == "bundle-adjust"), None)
    return Pipeline((*base, ba if real_bundle_adjust and ba else FAKE_BA, export.SPEC))


def real_bundle_adjust_registered() -> bool:
    from merg3r_flow.stages import STAGES

    return any(s.name == "bundle-adjust" for s in STAGES)


def cli(pipe: Pipeline, *argv: object) -> int:
    return run_cli(build_app(lambda: pipe), [str(a) for a in argv])


def make_scene(root: Path, frames: int = 20, depth_max_side: int = 80) -> tuple[Path, Path]:
    """(dataset, workspace): a room orbit through ``track`` (simulated backend, SIFT)."""
    from merg3r_flow.synth import SynthOptions, generate

    data = root / "data"
    generate(
        SynthOptions(
            scene="room", num_frames=frames, width=160, height=120, texture_size=128, seed=0
        ),
        data,
    )
    w = root / "w"
    pipe = pipeline()
    assert (
        cli(
            pipe,
            "embed",
            w,
            "--images",
            data / "images",
            "--backend",
            "histogram",
            "--features",
            "sift",
        )
        == 0
    )
    assert cli(pipe, "order", w) == 0
    assert cli(pipe, "partition", w, "--subset-size", "10", "--overlap", "3") == 0
    noise = {
        "rotation_noise_deg": 0.3,
        "translation_noise": 0.003,
        "depth_max_side": depth_max_side,  # prediction grid coarser than the images
    }
    (w / "merg3r.yaml").write_text(json.dumps({"infer-subset": {"backend_options": noise}}))
    assert cli(pipe, "infer-subset", w, "--backend", "simulated") == 0
    assert cli(pipe, "align", w) == 0
    assert cli(pipe, "match", w) == 0
    assert cli(pipe, "track", w) == 0
    return data, w


def check_model_against_bundle(
    rec: Any, bundle: BundleAdjusted, names: dict[int, str], absent: int | None = None
) -> None:
    """A reloaded COLMAP model against the BA tables: cameras (intrinsics less the +0.5),
    poses, names, points, tracks, point2D links, and COLMAP's own reprojection of every
    observation against its stored ``error_after``; image ``absent`` must not be written."""
    cams, pts, obs = bundle.cameras, bundle.points, bundle.observations
    assert rec.num_reg_images() == rec.num_images() == len(cams)
    if absent is not None:
        assert names[absent] not in {im.name for im in rec.images.values()}
    for n, image_id in enumerate(cams.image_ids.tolist()):
        image = rec.images[image_id + 1]
        assert image.name == names[image_id] and image.has_pose
        np.testing.assert_allclose(
            image.cam_from_world().matrix(), cams.cam_from_world[n], atol=1e-9
        )
        camera = rec.cameras[image.camera_id]
        assert (camera.width, camera.height) == (cams.width[n], cams.height[n])
        K = cams.K[n]
        p = np.asarray(camera.params)
        if camera.model.name == "PINHOLE":
            np.testing.assert_allclose(p, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
        else:
            assert camera.model.name == "SIMPLE_RADIAL"
            f = 0.5 * (K[0, 0] + K[1, 1])
            np.testing.assert_allclose(p, [f, K[0, 2] + 0.5, K[1, 2] + 0.5, cams.k1[n]])

    assert rec.num_points3D() == len(pts)
    by_track = {}
    for t, i, xy, e in zip(obs.track_id, obs.image_id, obs.xy, obs.error_after, strict=True):
        by_track.setdefault(int(t), []).append((int(i), xy, float(e)))
    linked = 0
    errors, stored = [], []
    for p in range(len(pts)):
        point = rec.points3D[int(pts.track_id[p]) + 1]
        np.testing.assert_allclose(point.xyz, pts.xyz[p], atol=1e-12)
        assert np.array_equal(point.color, pts.rgb[p])
        assert point.error == pytest.approx(float(pts.mean_error[p]), rel=1e-6)
        elements = point.track.elements
        expected = sorted(by_track[int(pts.track_id[p])], key=lambda o: o[0])
        assert sorted(el.image_id - 1 for el in elements) == [o[0] for o in expected]
        for el in sorted(elements, key=lambda el: el.image_id):
            image = rec.images[el.image_id]
            point2d = image.points2D[el.point2D_idx]
            assert point2d.point3D_id == int(pts.track_id[p]) + 1
            linked += 1
            _, xy, err = next(o for o in expected if o[0] == el.image_id - 1)
            np.testing.assert_allclose(np.asarray(point2d.xy) - 0.5, xy, atol=1e-9)
            cam = image.cam_from_world().matrix()
            in_cam = cam[:, :3] @ point.xyz + cam[:, 3]
            uv = rec.cameras[image.camera_id].img_from_cam(in_cam[None])
            errors.append(float(np.linalg.norm(np.asarray(uv)[0] - 0.5 - xy)))
            stored.append(err)
    assert linked == len(obs) == sum(im.num_points3D for im in rec.images.values())
    # COLMAP's own projection reproduces the BA's per-observation errors (float32 storage)
    np.testing.assert_allclose(errors, stored, rtol=1e-4, atol=1e-4)
