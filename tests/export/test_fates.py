"""``export/images.parquet``: the fate of every catalogued image.

Unit tests of :func:`merg3r_flow.export.fates.image_fates` on small hand-made tables (one image
per way of being lost), the store round trip of :func:`read_fate_inputs`, and one run of the
whole pipeline through the CLI on a tiny turntable with a zero-byte file, a duplicate and a
distractor frame added.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from merg3r_flow.export.fates import (
    FateInputs,
    fate_counts,
    image_fates,
    read_fate_inputs,
    write_fates,
)
from merg3r_flow.schemas.artifacts import (
    AlignedCameraRow,
    AlignedSubsetRow,
    CatalogRow,
    OrderRow,
    SubsetPredictionGroup,
    SubsetRow,
)
from merg3r_flow.schemas.bundle import BACameraRow, BAObservationRow, ImageFateRow
from merg3r_flow.store import read_table, to_table, write_rows, write_table, write_zarr

# image ids of the hand-made scene, one per fate
OK, BAD, DUP, OUTLIER, NO_SUBSET, REFUSED, NO_PRED, OTHER_COMP, BA_DROP, NOT_WRITTEN, NO_OBS = (
    range(11)
)
N = 11


def _catalog() -> list[dict[str, Any]]:
    rows = []
    for i in range(N):
        bad = i == BAD
        dup = OK if i == DUP else None
        rows.append({
            "image_id": i, "relpath": f"img_{i:02d}.png", "width": 0 if bad else 64,
            "height": 0 if bad else 48, "channels": 0 if bad else 3, "bit_depth": 0 if bad else 8,
            "size_bytes": 0 if bad else 100, "sha256": "" if bad else f"{i % 10}" * 64,
            "duplicate_of": dup, "status": "bad" if bad else "ok",
            "reason": "zero-byte file" if bad else None, "usable": not bad and dup is None,
        })  # fmt: skip
    return rows


def _scene() -> FateInputs:
    """Subsets: 0 {OK, REFUSED, BA_DROP, NOT_WRITTEN, NO_OBS}, 1 {REFUSED, OK}, 2 {NO_PRED} (no
    prediction), 3 {OTHER_COMP} (its own component). Align placed 0 and 1 (component 0)."""
    catalog = _catalog()
    usable = [r["image_id"] for r in catalog if r["usable"]]
    order = [
        {"rank": k, "image_id": i, "similarity_to_next": 0.9, "is_outlier": False,
         "outlier_reason": None, "group": 0}
        for k, i in enumerate(i for i in usable if i != OUTLIER)
    ] + [{"rank": None, "image_id": OUTLIER, "similarity_to_next": None, "is_outlier": True,
          "outlier_reason": "isolated: mean top-5 similarity 0.31 < threshold 0.5",
          "group": None}]  # fmt: skip
    members = {0: [OK, REFUSED, BA_DROP, NOT_WRITTEN, NO_OBS], 1: [REFUSED, OK], 2: [NO_PRED],
               3: [OTHER_COMP]}  # fmt: skip
    memberships = [
        {"subset_id": s, "position": p, "image_id": i, "is_overlap": i in (OK, REFUSED), "group": 0}
        for s, ids in members.items()
        for p, i in enumerate(ids)
    ]
    predictions = {
        0: {i: i != REFUSED for i in members[0]},
        1: {REFUSED: False, OK: True},
        3: {OTHER_COMP: True},
    }
    aligned_subsets = [
        {"subset_id": s, "aligned": s in (0, 1), "scale": 1.0 if s in (0, 1) else None,
         "rotation": None, "translation": None, "is_reference": s == 0,
         "component": {0: 0, 1: 0, 3: 1}[s], "registered_frames": 1}
        for s in (0, 1, 3)
    ]  # fmt: skip
    placed = {OK: 0, BA_DROP: 0, NOT_WRITTEN: 0, NO_OBS: 0}
    pose = np.eye(3, 4).ravel().tolist()
    K = [50.0, 0, 32, 0, 50, 24, 0, 0, 1]
    aligned_cameras = [
        {"image_id": i, "registered": i in placed, "cam_from_world": pose if i in placed else None,
         "K": K if i in placed else None, "width": 64, "height": 48,
         "source_subsets": [placed[i]] if i in placed else [],
         "primary_subset": placed.get(i)}
        for i in usable
    ]  # fmt: skip
    kept = {OK: (7, 0.25), NOT_WRITTEN: (2, 0.5), NO_OBS: (0, None)}
    ba_cameras = [
        {"image_id": i, "registered": i in kept, "cam_from_world": pose if i in kept else None,
         "K": K if i in kept else None, "k1": 0.0, "model": "PINHOLE",
         "camera_id": 1 if i in kept else None, "width": 64, "height": 48,
         "observations": kept[i][0] if i in kept else 0,
         "mean_error": kept[i][1] if i in kept else None}
        for i in usable
    ]  # fmt: skip
    return FateInputs(
        catalog=catalog,
        order=order,
        memberships=memberships,
        predictions=predictions,
        aligned_subsets=aligned_subsets,
        aligned_cameras=aligned_cameras,
        ba_cameras=ba_cameras,
        track_observations={OK: (9, 7), BA_DROP: (3, 0), NOT_WRITTEN: (2, 2)},
        exported=frozenset({OK, NO_OBS}),
    )


def _by_id(rows: list[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    return {r["image_id"]: r for r in rows}


def test_each_way_of_being_lost_has_its_stage_and_reason() -> None:
    rows = image_fates(_scene())
    assert [r["image_id"] for r in rows] == list(range(N))
    fate = {i: (r["stage"], r["reason"]) for i, r in _by_id(rows).items()}
    assert fate[BAD] == ("embed", "zero-byte file")
    assert fate[DUP] == ("embed", "duplicate of img_00.png")
    assert fate[OUTLIER] == ("order", "isolated: mean top-5 similarity 0.31 < threshold 0.5")
    assert fate[NO_SUBSET] == ("partition", "in no subset of partition/subsets.parquet")
    assert fate[REFUSED] == ("infer-subset", "not registered by subsets 0, 1")
    assert fate[NO_PRED] == ("infer-subset", "no prediction for subset 2")
    assert fate[OTHER_COMP] == (
        "align",
        "registered only by subset 3 (component 1), which is not in the largest aligned component",
    )
    assert fate[BA_DROP] == (
        "bundle-adjust",
        "camera not kept by the bundle adjustment (0 of 3 track observations kept)",
    )
    assert fate[NOT_WRITTEN] == ("export", "not written to the exported COLMAP model")
    assert fate[OK] == fate[NO_OBS] == (None, None)
    # the table's contract accepts the rows (types, nullability)
    table = to_table(ImageFateRow, {k: [r[k] for r in rows] for k in ImageFateRow.model_fields})
    assert table.num_rows == N


def test_numbers_are_given_for_registered_images_only() -> None:
    by = _by_id(image_fates(_scene()))
    ok = by[OK]
    assert ok["registered"] and ok["observations"] == 7 and ok["mean_error_px"] == 0.25
    assert ok["subsets"] == [0, 1] and ok["registered_in"] == [0, 1]
    assert ok["primary_subset"] == 0 and ok["track_observations"] == 9
    # registered without a kept observation: 0 observations, no mean error
    assert by[NO_OBS]["registered"] and by[NO_OBS]["observations"] == 0
    assert by[NO_OBS]["mean_error_px"] is None and by[NO_OBS]["track_observations"] == 0
    for i in (BAD, DUP, OUTLIER, NO_SUBSET, REFUSED, NO_PRED, OTHER_COMP, BA_DROP, NOT_WRITTEN):
        row = by[i]
        assert not row["registered"] and row["observations"] is None, i
        assert row["mean_error_px"] is None, i
    # the BA was given the aligned ones: their track observations are counted
    assert by[BA_DROP]["track_observations"] == 3 and by[BA_DROP]["primary_subset"] == 0
    assert by[NOT_WRITTEN]["track_observations"] == 2
    assert by[OTHER_COMP]["track_observations"] is None
    assert by[OTHER_COMP]["registered_in"] == [3] and by[OTHER_COMP]["primary_subset"] is None
    assert by[REFUSED]["subsets"] == [0, 1] and by[REFUSED]["registered_in"] == []


def test_counts_per_stage() -> None:
    counts = fate_counts(image_fates(_scene()))
    assert counts == {
        "catalogued": N,
        "registered": 2,
        "lost": N - 2,
        "unregistered_by_stage": {
            "embed": 2, "order": 1, "partition": 1, "infer-subset": 2, "align": 1,
            "bundle-adjust": 1, "export": 1,
        },
    }  # fmt: skip
    # stages that lost nothing are left out, the others keep pipeline order
    one = FateInputs(catalog=_catalog()[:2], exported=frozenset({OK}))
    assert fate_counts(image_fates(one))["unregistered_by_stage"] == {"embed": 1}


def test_a_registered_image_is_the_one_in_the_model_whatever_the_tables_say() -> None:
    scene = _scene()
    exported = replace(scene, exported=frozenset({OK, NO_OBS, NOT_WRITTEN}))
    row = _by_id(image_fates(exported))[NOT_WRITTEN]
    assert row["registered"] and row["stage"] is None and row["observations"] == 2
    lost = replace(scene, exported=frozenset({NO_OBS}))
    assert _by_id(image_fates(lost))[OK]["stage"] == "export"


def test_several_reasons_of_one_stage_are_joined() -> None:
    scene = _scene()
    # REFUSED is refused by subset 0 and subset 1 has no prediction at all
    predictions = {k: v for k, v in scene.predictions.items() if k != 1}
    row = _by_id(image_fates(replace(scene, predictions=predictions)))
    assert row[REFUSED]["reason"] == "not registered by subset 0; no prediction for subset 1"
    # OTHER_COMP also registered by a subset align does not list
    predictions = {**scene.predictions, 2: {NO_PRED: False, OTHER_COMP: True}}
    memberships = [*scene.memberships, {"subset_id": 2, "position": 1, "image_id": OTHER_COMP,
                                        "is_overlap": True}]  # fmt: skip
    row = _by_id(image_fates(replace(scene, predictions=predictions, memberships=memberships)))
    assert row[OTHER_COMP]["reason"] == (
        "registered only by subset 3 (component 1), which is not in the largest aligned "
        "component; subset 2 not in align/subsets.parquet"
    )


def test_an_aligned_camera_that_track_dropped_is_lost_at_track() -> None:
    scene = _scene()
    why = "its aligned pose (subset 0) agrees with 3 of 40 correspondences ..."
    localised = {
        BA_DROP: {"image_id": BA_DROP, "aligned": True, "agreed": 3, "registered": False,
                  "cam_from_world": None, "K": None, "width": 64, "height": 48,
                  "correspondences": 40, "inliers": 0, "round": None, "reason": why},
        # a re-localised aligned camera stays registered (the BA kept it)
        OK: {"image_id": OK, "aligned": True, "agreed": 20, "registered": True,
             "cam_from_world": np.eye(3, 4).ravel().tolist(), "K": [50.0] * 9, "width": 64,
             "height": 48, "correspondences": 40, "inliers": 38, "round": None, "reason": None},
    }  # fmt: skip
    rows = _by_id(image_fates(replace(scene, localised=localised)))
    assert rows[BA_DROP]["stage"] == "track"
    assert rows[BA_DROP]["reason"] == f"aligned camera dropped: {why}"
    assert rows[OK]["registered"] and rows[OK]["stage"] is None
    assert fate_counts(list(rows.values()))["unregistered_by_stage"]["track"] == 1


def _write_scene(root: Path, scene: FateInputs) -> dict[str, Path]:
    """The hand-made scene as artifacts (through the store, with the real schemas)."""
    dirs = {s: root / s for s in ("embed", "order", "partition", "infer-subset", "align",
                                  "bundle-adjust")}  # fmt: skip
    write_rows(dirs["embed"] / "catalog.parquet", CatalogRow, scene.catalog)
    write_rows(dirs["order"] / "order.parquet", OrderRow, scene.order)
    write_rows(dirs["partition"] / "subsets.parquet", SubsetRow, scene.memberships)
    for s, flags in scene.predictions.items():
        T = len(flags)
        attrs = SubsetPredictionGroup(
            subset_id=s, backend="test", backend_options={}, model="test", version="0",
            weights_hash="", info={},
        )  # fmt: skip
        arrays = {
            "image_ids": np.array(list(flags), np.int64),
            "cam_from_world": np.zeros((T, 3, 4)), "K": np.zeros((T, 3, 3)),
            "K_original": np.zeros((T, 3, 3)), "pred_from_orig": np.zeros((T, 2, 3)),
            "original_size": np.zeros((T, 2), np.int64),
            "depth": np.zeros((T, 1, 1), np.float32),
            "confidence": np.zeros((T, 1, 1), np.float32),
            "registered": np.array(list(flags.values()), bool),
        }  # fmt: skip
        path = dirs["infer-subset"] / f"subset_{s:04d}" / "prediction.zarr"
        write_zarr(path, SubsetPredictionGroup, attrs, arrays)
    write_rows(dirs["align"] / "subsets.parquet", AlignedSubsetRow, scene.aligned_subsets)
    write_rows(dirs["align"] / "cameras.parquet", AlignedCameraRow, scene.aligned_cameras)
    write_rows(dirs["bundle-adjust"] / "cameras.parquet", BACameraRow, scene.ba_cameras)
    image = [i for i, (total, _) in scene.track_observations.items() for _ in range(total)]
    kept = [k < scene.track_observations[i][1] for i in scene.track_observations
            for k in range(scene.track_observations[i][0])]  # fmt: skip
    n = len(image)
    write_table(
        dirs["bundle-adjust"] / "observations.parquet",
        BAObservationRow,
        {
            "track_id": np.arange(n), "image_id": image,
            "keypoint_id": np.zeros(n, np.int32), "x": np.zeros(n, np.float32),
            "y": np.zeros(n, np.float32), "error_before": np.ones(n, np.float32),
            "error_after": np.ones(n, np.float32), "kept": kept,
        },
    )  # fmt: skip
    return dirs


def test_read_and_write_through_the_store(tmp_path: Path) -> None:
    scene = _scene()
    dirs = _write_scene(tmp_path, scene)
    read = read_fate_inputs(dirs, scene.exported)
    assert dict(read.track_observations) == dict(scene.track_observations)
    assert {k: dict(v) for k, v in read.predictions.items()} == scene.predictions
    rows = image_fates(read)
    assert rows == image_fates(scene)
    write_fates(tmp_path / "images.parquet", rows)
    back = read_table(tmp_path / "images.parquet", ImageFateRow).to_pylist()
    assert back == rows


# --------------------------------------------------------------------------- end to end


def _run_scene(root: Path) -> tuple[Path, Path]:
    """(data, workspace): the tiny turntable plus one distractor frame, a zero-byte .png and a
    copy of an image, through all nine stages (outlier removal off, so that the distractor
    reaches a subset that cannot register it)."""
    from merg3r_flow.cli.app import build_app, run_cli
    from merg3r_flow.synth import SynthOptions, generate

    data = root / "data"
    generate(
        SynthOptions(
            scene="turntable", num_frames=12, width=64, height=48, texture_size=32,
            cloud_points=2000, seed=3, distractors=1,
        ),
        data,
    )  # fmt: skip
    images = data / "images"
    (images / "zz_empty.png").write_bytes(b"")
    shutil.copy(sorted(images.glob("*.png"))[0], images / "zz_copy.png")
    w = root / "w"
    sets = {
        "embed.descriptor": "histogram", "embed.skip_bad": "true", "order.outliers": "false",
        "partition.subset_size": "6", "partition.overlap": "2",
        "infer-subset.backend": "simulated", "embed.features": "sift",
        "bundle-adjust.iterations": "30",
    }  # fmt: skip
    argv = ["run", str(images), "-w", str(w)]
    for key, value in sets.items():
        argv += ["--set", f"{key}={value}"]
    assert run_cli(build_app(), argv) == 0
    return data, w


def test_pipeline_writes_the_fate_of_every_catalogued_image(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import pycolmap

    from merg3r_flow.cli.app import build_app, run_cli

    data, w = _run_scene(tmp_path)
    catalog = read_table(w / "embed" / "catalog.parquet", CatalogRow).to_pylist()
    rows = read_table(w / "export" / "images.parquet", ImageFateRow).to_pylist()
    assert [r["image_id"] for r in rows] == [r["image_id"] for r in catalog]
    assert [r["relpath"] for r in rows] == [r["relpath"] for r in catalog]

    rec = pycolmap.Reconstruction(str(w / "export" / "sparse" / "0"))
    in_model = {image.name for image in rec.images.values()}
    assert {r["relpath"] for r in rows if r["registered"]} == in_model
    assert len(in_model) > 5
    by_name = {r["relpath"]: r for r in rows}
    for r in rows:
        if r["registered"]:
            assert r["stage"] is None and r["reason"] is None
            assert r["observations"] is not None and r["registered_in"], r
        else:
            assert r["stage"] is not None and r["reason"], r

    assert by_name["zz_empty.png"]["stage"] == "embed"
    assert by_name["zz_empty.png"]["reason"] == "zero-byte file"
    original = sorted(p.name for p in (data / "images").glob("img_*.png"))[0]
    assert by_name["zz_copy.png"]["stage"] == "embed"
    assert by_name["zz_copy.png"]["reason"] == f"duplicate of {original}"
    scene = json.loads((data / "gt" / "scene.json").read_text())
    (distractor,) = [f["name"] for f in scene["frames"] if f["role"] == "distractor"]
    row = by_name[distractor]
    assert row["stage"] == "infer-subset" and row["subsets"] and not row["registered_in"]
    subsets = ", ".join(str(s) for s in row["subsets"])
    first, _, track_note = row["reason"].partition("; ")
    assert first == f"not registered by subset{'s' if len(row['subsets']) > 1 else ''} {subsets}"
    assert track_note.startswith("track could not register it: "), row["reason"]

    manifest = json.loads((w / "export" / "manifest.json").read_text())
    assert "images.parquet" in manifest["outputs"]
    counts = fate_counts(rows)
    summary = manifest["summary"]
    assert summary["unregistered_by_stage"] == counts["unregistered_by_stage"]
    assert summary["catalogued"] == len(catalog)
    assert counts["unregistered_by_stage"]["embed"] == 2
    # `unregistered` counts the usable images without a camera (not the bad files)
    lost_usable = sum(n for s, n in counts["unregistered_by_stage"].items() if s != "embed")
    assert summary["unregistered"] == lost_usable

    # `merg3r inspect W export` shows the counts and the lost images
    capsys.readouterr()
    assert run_cli(build_app(), ["inspect", str(w), "export", "--json"]) == 0
    (stage,) = json.loads(capsys.readouterr().out)["stages"]
    assert stage["summary"]["unregistered_by_stage"] == counts["unregistered_by_stage"]
    assert stage["summary"]["registered"] == len(in_model)
    lost = {r["relpath"]: r["stage"] for r in stage["summary"]["unregistered_images"]}
    assert lost == {r["relpath"]: r["stage"] for r in rows if not r["registered"]}
    assert run_cli(build_app(), ["inspect", str(w), "export"]) == 0
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())  # rich wraps cells
    assert "unregistered_by_stage" in text and "embed: 2" in text
    assert "reason: zero-byte file" in text
