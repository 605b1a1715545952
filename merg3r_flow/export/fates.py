"""The fate of every catalogued image: registered in the export, or where and why it was lost.

One row per row of ``embed/catalog.parquet`` (:class:`~merg3r_flow.schemas.bundle.ImageFateRow`).
An image is *registered* when it has a camera in the exported COLMAP model. Otherwise the first
stage that lost it is named, with a one-line reason taken from that stage's artifact:

- ``embed``: the catalogue's ``reason`` of a bad file, or ``duplicate of <relpath>``;
- ``order``: order's ``outlier_reason`` (the image was pushed out of the pseudo-video);
- ``partition``: the image is in no subset;
- ``infer-subset``: no subset holding it registered it (``not registered by subset(s) 3, 7``),
  or a subset holding it has no prediction, and ``track`` could not register it against the
  tracks either (its reason is appended: ``; track could not register it: ...``);
- ``align``: only subsets outside the largest aligned component registered it (``subset 4
  (component 1) is not in the largest aligned component``), or align gave it no camera, and
  ``track`` could not register it (reason appended as above);
- ``track``: the aligned camera disagreed with the other images' tracks and could not be
  re-localised (``aligned camera dropped: ...``, from ``track/cameras.parquet``);
- ``bundle-adjust``: align's camera was not kept by the BA (with its kept / total track
  observations);
- ``export``: the BA kept its camera but the model does not hold it.

The rules follow the artifacts only: nothing is inferred that the artifacts do not record.
:func:`image_fates` is pure (the artifacts' rows in, the table's rows out);
:func:`read_fate_inputs` reads them through :mod:`merg3r_flow.store` (schema-validated).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from merg3r_flow.schemas.bundle import FATE_STAGES

#: rows of one artifact table, as ``to_pylist()`` returns them (keys: the schema's columns).
Rows = Sequence[Mapping[str, Any]]


@dataclass(frozen=True)
class FateInputs:
    """What the fates are derived from: the upstream artifacts' rows (dicts keyed by the columns
    of the named schema) and the exported model's images.

    Attributes:
        catalog: ``embed/catalog.parquet`` (:class:`CatalogRow`), every catalogued image.
        order: ``order/order.parquet`` (:class:`OrderRow`).
        memberships: ``partition/subsets.parquet`` (:class:`SubsetRow`).
        predictions: subset id -> (image id -> registered flag) of each
            ``infer-subset/subset_KKKK/prediction.zarr`` found.
        aligned_subsets: ``align/subsets.parquet`` (:class:`AlignedSubsetRow`).
        aligned_cameras: ``align/cameras.parquet`` (:class:`AlignedCameraRow`).
        ba_cameras: ``bundle-adjust/cameras.parquet`` (:class:`BACameraRow`).
        localised: image id -> row of ``track/cameras.parquet`` (:class:`LocalisedCameraRow`):
            the images align left without a camera, and whether ``track`` registered them, and
            the aligned cameras ``track`` re-localised or dropped.
        track_observations: image id -> (rows, kept rows) of
            ``bundle-adjust/observations.parquet``; images without a row may be left out.
        exported: image ids that have an image (a camera) in the exported COLMAP model.
    """

    catalog: Rows
    order: Rows = ()
    memberships: Rows = ()
    predictions: Mapping[int, Mapping[int, bool]] = field(default_factory=dict)
    aligned_subsets: Rows = ()
    aligned_cameras: Rows = ()
    ba_cameras: Rows = ()
    localised: Mapping[int, Mapping[str, Any]] = field(default_factory=dict)
    track_observations: Mapping[int, tuple[int, int]] = field(default_factory=dict)
    exported: frozenset[int] = frozenset()


def _ids(values: Iterable[int]) -> str:
    return ", ".join(str(v) for v in values)


def _plural(word: str, values: Sequence[int]) -> str:
    return f"{word}s {_ids(values)}" if len(values) > 1 else f"{word} {_ids(values)}"


def _subset_loss(
    image_id: int, subsets: list[int], predictions: Mapping[int, Mapping[int, bool]]
) -> str:
    """Why no subset registered ``image_id`` (it is in ``subsets``, none registered it)."""
    missing = [s for s in subsets if s not in predictions]
    refused = [s for s in subsets if s in predictions]
    parts = []
    if refused:
        parts.append(f"not registered by {_plural('subset', refused)}")
    if missing:
        parts.append(f"no prediction for {_plural('subset', missing)}")
    return "; ".join(parts)


def _align_loss(registered_in: list[int], aligned: Mapping[int, Mapping[str, Any]]) -> str:
    """Why align placed none of the subsets that registered the image (``registered_in``)."""
    unknown = [s for s in registered_in if s not in aligned]
    outside = [s for s in registered_in if s in aligned]
    parts = []
    if outside:
        listed = ", ".join(f"{s} (component {aligned[s]['component']})" for s in outside)
        verb = "are" if len(outside) > 1 else "is"
        noun = "subsets" if len(outside) > 1 else "subset"
        parts.append(
            f"registered only by {noun} {listed}, which {verb} not in the largest aligned component"
        )
    if unknown:
        parts.append(f"{_plural('subset', unknown)} not in align/subsets.parquet")
    return "; ".join(parts)


def image_fates(inputs: FateInputs) -> list[dict[str, Any]]:
    """The rows of ``export/images.parquet``: one per catalogued image, by ascending image id.

    Args:
        inputs: the upstream artifacts' rows and the exported image ids (:class:`FateInputs`).

    Returns:
        dicts keyed by the columns of :class:`~merg3r_flow.schemas.bundle.ImageFateRow`.
        ``stage``/``reason`` are None for registered images; ``observations`` and
        ``mean_error_px`` (the BA camera row's kept observations and mean error after BA,
        pixels) are None for unregistered ones; ``track_observations`` is None for images the
        BA was not given (no aligned camera).
    """
    catalog = sorted(inputs.catalog, key=lambda r: int(r["image_id"]))
    relpath = {int(r["image_id"]): str(r["relpath"]) for r in catalog}
    order = {int(r["image_id"]): r for r in inputs.order}
    subsets_of: dict[int, list[int]] = {}
    for r in inputs.memberships:
        subsets_of.setdefault(int(r["image_id"]), []).append(int(r["subset_id"]))
    aligned = {int(r["subset_id"]): r for r in inputs.aligned_subsets}
    world = {s for s, r in aligned.items() if r["aligned"]}
    align_cam = {int(r["image_id"]): r for r in inputs.aligned_cameras}
    ba_cam = {int(r["image_id"]): r for r in inputs.ba_cameras}

    rows = []
    for r in catalog:
        image_id = int(r["image_id"])
        subsets = sorted(set(subsets_of.get(image_id, [])))
        registered_in = [s for s in subsets if inputs.predictions.get(s, {}).get(image_id, False)]
        acam = align_cam.get(image_id)
        aligned_ok = acam is not None and bool(acam["registered"])
        bcam = ba_cam.get(image_id)
        ba_ok = bcam is not None and bool(bcam["registered"])
        obs_total, obs_kept = inputs.track_observations.get(image_id, (0, 0))
        registered = image_id in inputs.exported
        lrow = inputs.localised.get(image_id)
        localised = lrow is not None and bool(lrow["registered"])
        # why track could not register it against the tracks, appended to the first loss
        tried = (
            ""
            if lrow is None or localised or not lrow["reason"]
            else (f"; track could not register it: {lrow['reason']}")
        )

        stage: str | None = None
        reason: str | None = None
        if registered:
            pass
        elif r["status"] == "bad":
            stage, reason = "embed", str(r["reason"] or "catalogued as a bad file")
        elif r["duplicate_of"] is not None:
            dup = int(r["duplicate_of"])
            stage, reason = "embed", f"duplicate of {relpath.get(dup, f'image {dup}')}"
        elif not r["usable"]:
            stage, reason = "embed", "not usable (catalogue)"
        elif image_id not in order:
            stage, reason = "order", "not in order/order.parquet"
        elif order[image_id]["is_outlier"]:
            stage = "order"
            reason = str(order[image_id]["outlier_reason"] or "outlier (no reason recorded)")
        elif not subsets:
            stage, reason = "partition", "in no subset of partition/subsets.parquet"
        elif not registered_in and not localised:
            stage = "infer-subset"
            reason = _subset_loss(image_id, subsets, inputs.predictions) + tried
        elif not localised and not any(s in world for s in registered_in):
            stage, reason = "align", _align_loss(registered_in, aligned) + tried
        elif not aligned_ok and not localised:
            stage = "align"
            reason = (
                "no camera in align/cameras.parquet (registered by "
                f"{_plural('subset', registered_in)})"
            )
        elif lrow is not None and lrow["aligned"] and not localised:
            stage = "track"
            reason = f"aligned camera dropped: {lrow['reason'] or 'no reason recorded'}"
        elif bcam is None:
            stage, reason = "bundle-adjust", "not in bundle-adjust/cameras.parquet"
        elif not ba_ok:
            stage = "bundle-adjust"
            reason = (
                f"camera not kept by the bundle adjustment ({obs_kept} of {obs_total} track "
                "observations kept)"
            )
        else:
            stage, reason = "export", "not written to the exported COLMAP model"

        mean_error = None
        if registered and bcam is not None and bcam["mean_error"] is not None:
            mean_error = float(bcam["mean_error"])
        rows.append({
            "image_id": image_id,
            "relpath": relpath[image_id],
            "registered": registered,
            "stage": stage,
            "reason": reason,
            "subsets": subsets,
            "registered_in": registered_in,
            "primary_subset": acam["primary_subset"] if acam is not None and aligned_ok else None,
            "track_observations": int(obs_total) if aligned_ok or localised else None,
            "observations": int(bcam["observations"]) if registered and bcam else None,
            "mean_error_px": mean_error,
        })  # fmt: skip
    return rows


def fate_counts(rows: Rows) -> dict[str, Any]:
    """Counts of :func:`image_fates` rows (or of ``export/images.parquet``).

    Returns:
        ``{"catalogued": N, "registered": R, "lost": N - R, "unregistered_by_stage": {stage:
        count}}``, the stages in pipeline order, only those that lost an image.
    """
    by_stage = {s: 0 for s in FATE_STAGES}
    registered = 0
    for r in rows:
        if r["registered"]:
            registered += 1
        elif r["stage"] is not None:
            by_stage[str(r["stage"])] += 1
    return {
        "catalogued": len(rows),
        "registered": registered,
        "lost": len(rows) - registered,
        "unregistered_by_stage": {s: n for s, n in by_stage.items() if n},
    }


def _observation_counts(path: Path) -> dict[int, tuple[int, int]]:
    from merg3r_flow.schemas.bundle import BAObservationRow
    from merg3r_flow.store import column_numpy, read_table

    table = read_table(path, BAObservationRow, columns=("image_id", "kept"))
    image = np.asarray(column_numpy(table.column("image_id")), np.int64)
    kept = np.asarray(column_numpy(table.column("kept")), bool)
    if image.size == 0:
        return {}
    ids, inverse = np.unique(image, return_inverse=True)
    total = np.bincount(inverse, minlength=ids.size)
    kept_n = np.bincount(inverse, weights=kept, minlength=ids.size)
    return {
        int(i): (int(t), int(k))
        for i, t, k in zip(ids, total, kept_n.astype(np.int64), strict=True)
    }


def read_fate_inputs(dirs: Mapping[str, Path], exported: Iterable[int]) -> FateInputs:
    """Read the artifacts the fates need, validated against their schemas.

    Args:
        dirs: stage name -> stage directory, for ``embed``, ``order``, ``partition``,
            ``infer-subset``, ``align``, ``track`` (optional) and ``bundle-adjust``.
        exported: image ids that have a camera in the exported model.

    Raises:
        ArtifactError: an artifact is missing or does not match its schema.
    """
    from merg3r_flow.artifacts import artifact_path, unit_dirs
    from merg3r_flow.schemas.artifacts import (
        AlignedCameraRow,
        AlignedSubsetRow,
        CatalogRow,
        OrderRow,
        SubsetPredictionGroup,
        SubsetRow,
    )
    from merg3r_flow.schemas.bundle import BACameraRow
    from merg3r_flow.schemas.matching import LocalisedCameraRow
    from merg3r_flow.store import open_zarr, read_table

    def rows(stage: str, name: str, schema: Any) -> list[dict[str, Any]]:
        return read_table(artifact_path(dirs[stage], stage, name), schema).to_pylist()

    predictions: dict[int, dict[int, bool]] = {}
    for unit in unit_dirs(dirs["infer-subset"], "infer-subset", holding="prediction"):
        path = artifact_path(unit, "infer-subset", "prediction")
        group, attrs = open_zarr(path, SubsetPredictionGroup)
        ids = np.asarray(group["image_ids"][:], np.int64).tolist()
        flags = np.asarray(group["registered"][:], bool).tolist()
        predictions[attrs.subset_id] = dict(zip(ids, flags, strict=True))
    return FateInputs(
        catalog=rows("embed", "catalog", CatalogRow),
        order=rows("order", "order", OrderRow),
        memberships=rows("partition", "subsets", SubsetRow),
        predictions=predictions,
        aligned_subsets=rows("align", "subsets", AlignedSubsetRow),
        aligned_cameras=rows("align", "cameras", AlignedCameraRow),
        ba_cameras=rows("bundle-adjust", "cameras", BACameraRow),
        localised={
            int(r["image_id"]): r
            for r in (
                rows("track", "cameras", LocalisedCameraRow)
                if "track" in dirs and artifact_path(dirs["track"], "track", "cameras").is_file()
                else []
            )
        },
        track_observations=_observation_counts(
            artifact_path(dirs["bundle-adjust"], "bundle-adjust", "observations")
        ),
        exported=frozenset(int(i) for i in exported),
    )


def write_fates(path: Path, rows: Rows) -> None:
    """Write :func:`image_fates` rows as ``export/images.parquet`` (atomic, validated)."""
    from merg3r_flow.schemas.bundle import ImageFateRow
    from merg3r_flow.store import write_rows

    write_rows(path, ImageFateRow, rows)
