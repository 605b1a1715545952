"""Stage ``infer-subset``: reconstruct every subset independently with a geometry backend.

One unit per subset (``--subset K``, ``--subset all``, or ``$SLURM_ARRAY_TASK_ID``), each with
its own manifest, so subsets fan out over devices (``--devices``) and cluster job arrays. A unit
loads only its subset's images: memory depends on the subset size and resolution, never on N.

Reads: ``partition/subsets.parquet``, ``embed/catalog.parquet``, ``embed/descriptors.zarr``
(the image root, and the subset's global descriptors for backends that pair images by
similarity), ``embed/features.zarr`` (the local features, for the colmap backend).
Writes: the artifacts of ``SPEC.outputs``, in one folder per unit (``subset_KKKK``): the
prediction, and for a backend that matched embed's features itself, its pairs and matches,
which ``match`` reuses.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from merg3r_flow.artifacts import ArtifactSpec
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec, Unit
from merg3r_flow.schemas.artifacts import SubsetPredictionGroup
from merg3r_flow.schemas.matching import SubsetMatchRow, SubsetPairRow

DEFAULT_BACKEND = "colmap"

#: the unit folders, one per subset: ``subset_KKKK`` (see :func:`list_units`)
UNIT_PATTERN = "subset_*"
PREDICTION = ArtifactSpec(
    "prediction", "prediction.zarr", "zarr", SubsetPredictionGroup, unit=UNIT_PATTERN,
    help="the subset's cameras, intrinsics, depth and confidence, and which frames registered",
)  # fmt: skip
PAIRS = ArtifactSpec(
    "pairs", "pairs.parquet", "table", SubsetPairRow, unit=UNIT_PATTERN, optional=True,
    help="the image pairs a backend matched on embed's features itself (the colmap backend)",
)  # fmt: skip
MATCHES = ArtifactSpec(
    "matches", "matches.parquet", "table", SubsetMatchRow, unit=UNIT_PATTERN, optional=True,
    help="those pairs' verified matches, by catalogue image id, which match reuses",
)  # fmt: skip


class InferSubsetParams(BaseModel):
    """Parameters of ``merg3r infer-subset``."""

    model_config = ConfigDict(extra="forbid")

    backend: str = Field(DEFAULT_BACKEND, description="geometry backend")
    backend_options: dict[str, Any] = Field(
        default_factory=dict,
        description="options of the backend (configuration file only); validated and recorded "
        "with every default filled in, so that a changed default reruns the subsets",
    )

    @model_validator(mode="after")
    def _check_backend(self) -> InferSubsetParams:
        from merg3r_flow.backends.registry import backend_options

        # ConfigError when invalid; the manifest records (and staleness compares) them resolved
        self.backend_options = backend_options(self.backend, self.backend_options).model_dump(
            mode="json"
        )
        return self


def list_units(ctx: StageContext[InferSubsetParams]) -> list[Unit]:
    """One unit per subset, fingerprinted by its images' ids and content hashes."""
    from merg3r_flow.backends.base import SubsetInput
    from merg3r_flow.backends.registry import backend_options
    from merg3r_flow.catalog import check_relpath
    from merg3r_flow.features.store import features_path
    from merg3r_flow.hashing import hash_bytes, hash_json
    from merg3r_flow.schemas.artifacts import CatalogRow, DescriptorsGroup, SubsetRow
    from merg3r_flow.schemas.matching import FeaturesGroup
    from merg3r_flow.store import open_zarr, read_table

    embed = ctx.inputs["embed"]
    params = ctx.params
    options = backend_options(params.backend, params.backend_options)
    # a backend that reconstructs from embed's local features depends on how they were
    # extracted: the extractor and its options join every unit's fingerprint (the features of
    # an image are a function of its content, already fingerprinted, and of these)
    local = bool(getattr(options, "reads_local_features", False))
    feature_store = features_path(embed)
    extraction = None
    if local:
        _fg, fattrs = open_zarr(feature_store, FeaturesGroup)
        extraction = {"extractor": fattrs.extractor, "options": fattrs.extractor_options}
    desc_group, attrs = open_zarr(ctx.input_path("embed", "descriptors"), DescriptorsGroup)
    desc_ids = np.asarray(desc_group["image_ids"][:], np.int64)
    desc_all = np.asarray(desc_group["descriptors"][:], np.float32)
    desc_row = {int(i): n for n, i in enumerate(desc_ids.tolist())}
    catalog = {
        r["image_id"]: r
        for r in read_table(ctx.input_path("embed", "catalog"), CatalogRow).to_pylist()
    }
    rows = read_table(ctx.input_path("partition", "subsets"), SubsetRow).to_pylist()
    members: dict[int, list[dict[str, Any]]] = {}
    for row in rows:
        members.setdefault(row["subset_id"], []).append(row)
    root = Path(attrs.image_root)
    units = []
    for sid in sorted(members):
        entries = sorted(members[sid], key=lambda r: r["position"])
        ids = [int(r["image_id"]) for r in entries]
        recs = [catalog[i] for i in ids]
        rows_d = [desc_row.get(i) for i in ids]
        descriptors = (
            desc_all[np.array(rows_d, np.int64)] if all(r is not None for r in rows_d) else None
        )
        subset = SubsetInput(
            subset_id=sid,
            image_ids=np.array(ids, np.int64),
            paths=tuple(root / check_relpath(r["relpath"]) for r in recs),
            sizes=np.array([[r["width"], r["height"]] for r in recs], np.int64),
            names=tuple(r["relpath"] for r in recs),
            dataset_root=root,
            descriptors=descriptors,
            features_path=feature_store if local else None,
        )
        fingerprint = hash_json(
            {
                "images": [[i, r["sha256"]] for i, r in zip(ids, recs, strict=True)],
                # the backend may pair images by descriptor similarity: a new embedding reruns
                "descriptors": None if descriptors is None else hash_bytes(descriptors.tobytes()),
                "local_features": extraction,
            }
        )
        units.append(Unit(sid, f"subset_{sid:04d}", fingerprint, payload=subset))
    return units


def sanitize(pred: Any) -> int:
    """Unregister frames whose pose or intrinsics are not finite; zero non-finite depth and
    confidence. Returns how many frames were unregistered here."""
    finite = (
        np.isfinite(pred.cam_from_world).all(axis=(1, 2))
        & np.isfinite(pred.K).all(axis=(1, 2))
        & np.isfinite(pred.pred_from_orig).all(axis=(1, 2))
    )
    dropped = int((pred.registered.astype(bool) & ~finite).sum())
    pred.registered = pred.registered.astype(bool) & finite
    bad = ~(np.isfinite(pred.depth) & np.isfinite(pred.confidence)) | (pred.depth <= 0)
    pred.depth = np.where(bad, 0.0, pred.depth).astype(np.float32)
    pred.confidence = np.where(bad, 0.0, np.maximum(pred.confidence, 0.0)).astype(np.float32)
    pred.depth[~pred.registered] = 0.0
    pred.confidence[~pred.registered] = 0.0
    return dropped


def run_unit(ctx: StageContext[InferSubsetParams], unit: Unit, out_dir: Path) -> StageResult:
    """Reconstruct one subset and write its prediction group."""
    from merg3r_flow.backends.base import intrinsics_to_original
    from merg3r_flow.backends.registry import backend_options, shared_backend
    from merg3r_flow.store import write_zarr

    params = ctx.params
    options = backend_options(params.backend, params.backend_options)
    backend = shared_backend(params.backend, options)  # a neural model loads once per worker
    # scratch named like a temporary of the unit folder: removed below, or swept under the
    # unit's lock by the next run when this one is killed
    scratch = out_dir / f".tmp.scratch.{os.getpid()}.0"
    scratch.mkdir(parents=True, exist_ok=True)
    subset = dataclasses.replace(
        unit.payload,
        scratch_dir=scratch,
        report=lambda message: print(f"  {unit.name}: {message}", file=sys.stderr, flush=True),
    )
    try:
        pred = backend.predict(subset, device=ctx.device)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    dropped = sanitize(pred)
    pred.validate(len(subset))
    t, h, w = pred.depth.shape
    k_orig = np.full((t, 3, 3), np.nan)
    reg = pred.registered
    if reg.any():
        k_orig[reg] = intrinsics_to_original(pred.K[reg], pred.pred_from_orig[reg])
    attrs = SubsetPredictionGroup(
        subset_id=subset.subset_id,
        backend=params.backend,
        backend_options=options.model_dump(mode="json"),
        model=pred.model,
        version=pred.version,
        weights_hash=pred.weights_hash,
        info={**pred.info, "non_finite_frames": dropped},
    )
    arrays = {
        "image_ids": subset.image_ids,
        "cam_from_world": pred.cam_from_world.astype(np.float64),
        "K": pred.K.astype(np.float64),
        "K_original": k_orig,
        "pred_from_orig": pred.pred_from_orig.astype(np.float64),
        "original_size": subset.sizes,
        "depth": pred.depth,
        "confidence": pred.confidence,
        "registered": pred.registered.astype(bool),
    }
    chunks = {"depth": (1, h, w), "confidence": (1, h, w)} if t and h and w else {}
    write_zarr(PREDICTION.at(out_dir), SubsetPredictionGroup, attrs, arrays, chunks=chunks)
    outputs = [PREDICTION.path]
    if pred.matches is not None:
        write_subset_matches(out_dir, subset.image_ids, pred.matches)
        outputs += [PAIRS.path, MATCHES.path]
    return StageResult(
        outputs=outputs,
        summary={
            "frames": t,
            "registered": int(pred.registered.sum()),
            "image_ids": [int(i) for i in subset.image_ids],
            "registered_ids": [int(i) for i in subset.image_ids[pred.registered]],
        },
        device=ctx.device or "cpu",
    )


def write_subset_matches(out_dir: Path, image_ids: np.ndarray, matches: Any) -> None:
    """Write a backend's own verified matches (:class:`SubsetMatches`) by catalogue image id,
    each pair as ``image_a < image_b``."""
    from merg3r_flow.store import write_table

    pair_cols: dict[str, list[int]] = {"image_a": [], "image_b": [], "inliers": []}
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("image_a", "kp_a", "image_b", "kp_b")}
    for (i, j), m in zip(np.asarray(matches.pairs).tolist(), matches.matches, strict=True):
        a, b, m = int(image_ids[i]), int(image_ids[j]), np.asarray(m, np.int32).reshape(-1, 2)
        if a > b:
            a, b, m = b, a, m[:, ::-1]
        pair_cols["image_a"].append(a)
        pair_cols["image_b"].append(b)
        pair_cols["inliers"].append(len(m))
        cols["image_a"].append(np.full(len(m), a, np.int64))
        cols["kp_a"].append(m[:, 0])
        cols["image_b"].append(np.full(len(m), b, np.int64))
        cols["kp_b"].append(m[:, 1])
    write_table(PAIRS.at(out_dir), SubsetPairRow, pair_cols)
    empty = {"image_a": np.int64, "kp_a": np.int32, "image_b": np.int64, "kp_b": np.int32}
    write_table(
        MATCHES.at(out_dir),
        SubsetMatchRow,
        {k: np.concatenate(v) if v else np.zeros(0, empty[k]) for k, v in cols.items()},
    )


def combine_units(summaries: list[Any]) -> dict[str, Any]:
    """The stage summary: distinct images and registered images (a frame shared by two subsets
    counts once), then the per-subset totals (shared frames once per subset)."""
    images: set[int] = set()
    registered: set[int] = set()
    for s in summaries:
        images.update(s.get("image_ids", ()))
        registered.update(s.get("registered_ids", ()))
    return {
        "images": len(images),
        "registered_images": len(registered),
        "subset_frames": sum(int(s.get("frames", 0)) for s in summaries),
        "subset_registered": sum(int(s.get("registered", 0)) for s in summaries),
    }


SPEC = StageSpec(
    name="infer-subset",
    help="Reconstruct each subset independently with a geometry backend (one unit per subset).",
    params=InferSubsetParams,
    upstream=("embed", "partition"),
    run=None,
    uses_device=True,
    units=list_units,
    run_unit=run_unit,
    unit_label="subset",
    combine_units=combine_units,
    outputs=(PREDICTION, PAIRS, MATCHES),
)
