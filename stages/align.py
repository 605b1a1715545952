"""Stage ``align``: bring every subset into one world frame, and one camera per image.

For each pair of subsets sharing registered images, the shared frames are first checked
against each other (a frame catastrophically wrong in either subset is left out), then a
Sim(3) ``a_from_b`` is fitted by IRLS (Huber, scale-aware) on the kept frames' lifted pixels
and compared, on left-out shared cameras, with the shared cameras' own transform (with and
without the depth maps' scale); the best is used (``pair.evidence``). Subsets that share no
frame are linked where their images match (``links``, :mod:`merg3r_flow.align.links`: similar
images by global descriptor, local features verified by a fundamental matrix and lifted through
both subsets' depth), so a chain of subsets gains cycles. The pairwise transforms
are combined into ``world_from_subset`` per subset: chained along a maximum-weight spanning
tree from the best-connected reference subset, then refined by a robust Sim(3) pose graph
when the subset graph has cycles. Disconnected components: the one with the most distinct
registered images is kept (then the most subsets), the others
are reported. Images in several subsets get one fused camera (not from a subset whose
estimate every pair check rejected, when another subset has one); images no subset
registered stay unregistered.

Reads: ``infer-subset/subset_KKKK/prediction.zarr``, ``embed/catalog.parquet`` (and, for
links, ``embed/descriptors.zarr`` and ``embed/features.zarr``).
Writes: the artifacts of ``SPEC.outputs`` (subsets, pairs, cameras).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.align.fuse import FusionOptions
from merg3r_flow.align.graph import PoseGraphOptions
from merg3r_flow.align.links import LinkOptions
from merg3r_flow.align.pairwise import PairOptions
from merg3r_flow.artifacts import ArtifactSpec, artifact_path, unit_dirs
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec
from merg3r_flow.schemas.artifacts import AlignedCameraRow, AlignedPairRow, AlignedSubsetRow
from merg3r_flow.store import float_list

SUBSETS = ArtifactSpec(
    "subsets", "subsets.parquet", "table", AlignedSubsetRow,
    help="each subset's world_from_subset Sim(3), component, and whether it is the reference",
)  # fmt: skip
PAIRS = ArtifactSpec(
    "pairs", "pairs.parquet", "table", AlignedPairRow,
    help="each overlapping pair of subsets: its a_from_b, method, inliers and residuals",
)  # fmt: skip
CAMERAS = ArtifactSpec(
    "cameras", "cameras.parquet", "table", AlignedCameraRow,
    help="one fused world camera per usable image (or unregistered), with its primary subset",
)  # fmt: skip


class AlignParams(BaseModel):
    """Parameters of ``merg3r align`` (nested sections are configuration-file only)."""

    model_config = ConfigDict(extra="forbid")

    solver: Literal["pose_graph", "chain"] = Field(
        "pose_graph",
        description="'pose_graph': robust Sim(3) pose graph over all overlaps; 'chain': naive "
        "chaining along a spanning tree (the official code's method, for comparison)",
    )
    reference: int | None = Field(None, description="reference subset (default: best connected)")
    pairs: Literal["powers_of_two", "all"] = Field(
        "powers_of_two",
        description="which overlapping pairs of subsets to fit: 'powers_of_two' (default): "
        "subset ids 1, 2, 4, 8, ... apart, and any others needed to keep the graph connected "
        "(O(S log S) pairs where partition anchors make every two subsets overlap); 'all': "
        "every overlapping pair (S(S-1)/2 with anchors: quadratic)",
    )
    pair: PairOptions = Field(default_factory=PairOptions)
    links: LinkOptions = Field(
        default_factory=LinkOptions,
        description="Sim(3) edges between subsets that share no frame, from matched similar "
        "images (cycles in the subset graph against drift)",
    )
    pose_graph: PoseGraphOptions = Field(default_factory=PoseGraphOptions)
    fusion: FusionOptions = Field(default_factory=FusionOptions)


def no_frame_message(infer_dir: Path, views: dict[int, Any], workspace: Path) -> str:
    """Why there is nothing to align, per subset, and what to try."""
    from merg3r_flow.schemas.artifacts import SubsetPredictionGroup
    from merg3r_flow.store import open_zarr

    reasons = []
    for unit_dir in unit_dirs(infer_dir, "infer-subset"):
        prediction = artifact_path(unit_dir, "infer-subset", "prediction")
        _group, attrs = open_zarr(prediction, SubsetPredictionGroup)
        n = len(views[attrs.subset_id].image_ids)
        why = attrs.info.get("failure", "no frame registered")
        reasons.append(f"subset {attrs.subset_id} ({n} images): {why}")
    shown = "; ".join(reasons[:3]) + (f"; and {len(reasons) - 3} more" if len(reasons) > 3 else "")
    return (
        f"infer-subset registered no frame in its {len(reasons)} subset(s) ({shown}), so there "
        "is nothing to align; a reconstruction needs at least 2 images that overlap (3 or more "
        f"with good parallax): add views of the scene, or look at `merg3r inspect {workspace} "
        "infer-subset`"
    )


def run(ctx: StageContext[AlignParams]) -> StageResult:
    import numpy as np

    from merg3r_flow.align.fuse import CameraEstimates, fuse_cameras, subset_cameras_to_world
    from merg3r_flow.align.graph import (
        Edge,
        chain,
        overlap_pairs,
        rank_components,
        select_pairs,
        solve_world_frames,
        spanning_tree,
    )
    from merg3r_flow.align.links import find_links
    from merg3r_flow.align.pairwise import align_pair
    from merg3r_flow.align.views import SubsetView, camera_centers, frame_scores
    from merg3r_flow.errors import InputError
    from merg3r_flow.schemas.artifacts import CatalogRow, SubsetPredictionGroup
    from merg3r_flow.store import open_zarr, read_table, write_rows

    params = ctx.params
    views: dict[int, SubsetView] = {}
    for unit_dir in unit_dirs(ctx.inputs["infer-subset"], "infer-subset"):
        prediction = artifact_path(unit_dir, "infer-subset", "prediction")
        group, attrs = open_zarr(prediction, SubsetPredictionGroup)
        views[attrs.subset_id] = SubsetView.from_group(attrs.subset_id, group)
    if not views:
        raise InputError(f"{ctx.inputs['infer-subset']}: no subset predictions")
    registered = {s: v.image_ids[v.registered] for s, v in views.items()}
    if not any(len(r) for r in registered.values()):
        raise InputError(no_frame_message(ctx.inputs["infer-subset"], views, ctx.workspace.root))

    from merg3r_flow.progress import progress_bar

    chosen = select_pairs(overlap_pairs(registered), params.pairs)
    pairs = []
    with progress_bar("align pairs", len(chosen)) as update:
        for done, (a, b, _n) in enumerate(chosen):
            pairs.append(align_pair(views[a], views[b], params.pair))
            update(done + 1, len(chosen))
    edges = [
        Edge(p.subset_a, p.subset_b, p.a_from_b, p.weight, p.scale_a or 1.0, p.scale_b or 1.0)
        for p in pairs
        if p.a_from_b is not None
    ]
    connected = {(a, b) for a, b, _n in overlap_pairs(registered)}
    with progress_bar("align links", 0) as update:
        links = find_links(views, connected, ctx.inputs["embed"], params.links, ctx.device, update)
    edges += [
        Edge(k.subset_a, k.subset_b, k.a_from_b, k.weight, k.scale_a or 1.0, k.scale_b or 1.0)
        for k in links
        if k.a_from_b is not None
    ]
    nodes = [s for s, r in registered.items() if len(r)]
    centres = {
        s: camera_centers(views[s].cam_from_world[views[s].registered]).mean(axis=0) for s in nodes
    }
    results = solve_world_frames(
        nodes, edges, params.pose_graph, reference=params.reference, centres=centres
    )
    results = rank_components(results, registered)
    kept = results[0]
    world = dict(kept.world_from_subset)
    if params.solver == "chain" and len(world) > 1:
        comp_edges = [e for e in edges if e.a in world and e.b in world]
        world = chain(kept.reference, spanning_tree(kept.reference, comp_edges, "bfs"))
    component = {s: c for c, res in enumerate(results) for s in res.world_from_subset}

    subset_rows = []
    for s in sorted(views):
        sim = world.get(s)
        subset_rows.append({
            "subset_id": s, "aligned": sim is not None,
            "scale": None if sim is None else float(sim[0]),
            "rotation": None if sim is None else float_list(sim[1]),
            "translation": None if sim is None else float_list(sim[2]),
            "is_reference": s == kept.reference, "component": component.get(s, -1),
            "registered_frames": len(registered[s]),
        })  # fmt: skip
    write_rows(SUBSETS.at(ctx.out_dir), AlignedSubsetRow, subset_rows)

    pair_rows = []
    for p in pairs:
        sim = p.a_from_b
        pair_rows.append({
            "subset_a": p.subset_a, "subset_b": p.subset_b, "shared_frames": p.n_shared,
            "correspondences": p.n_points,
            "inlier_fraction": None if p.fit is None else float(p.fit.inlier_fraction),
            "median_residual": None if p.fit is None else float(p.fit.median_residual),
            "iterations": 0 if p.fit is None else int(p.fit.iterations),
            "fallback": p.method in ("cameras", "hybrid"),
            "method": {"dense": "dense-irls"}.get(p.method, p.method),
            "reason": p.reason or None,
            "scale": None if sim is None else float(sim[0]),
            "rotation": None if sim is None else float_list(sim[1]),
            "translation": None if sim is None else float_list(sim[2]),
        })  # fmt: skip
    for k in links:
        sim = k.a_from_b
        pair_rows.append({
            "subset_a": k.subset_a, "subset_b": k.subset_b, "shared_frames": 0,
            "correspondences": k.n_points,
            "inlier_fraction": None if k.fit is None else float(k.fit.inlier_fraction),
            "median_residual": None if k.fit is None else float(k.fit.median_residual),
            "iterations": 0 if k.fit is None else int(k.fit.iterations), "fallback": False,
            "method": "link" if sim is not None else "failed-link", "reason": k.reason,
            "scale": None if sim is None else float(sim[0]),
            "rotation": None if sim is None else float_list(sim[1]),
            "translation": None if sim is None else float_list(sim[2]),
        })  # fmt: skip
    write_rows(PAIRS.at(ctx.out_dir), AlignedPairRow, pair_rows)

    accepted: dict[tuple[int, int], int] = {}
    rejected: dict[tuple[int, int], int] = {}
    for p in pairs:
        if p.a_from_b is None:
            continue
        for ids, book in ((p.kept_image_ids, accepted), (p.rejected_image_ids, rejected)):
            for image_id in ids.tolist():
                for sub in (p.subset_a, p.subset_b):
                    book[(image_id, sub)] = book.get((image_id, sub), 0) + 1

    def suspect(sub: int, ids: list[int]) -> np.ndarray:
        return np.array(
            [rejected.get((i, sub), 0) > 0 and accepted.get((i, sub), 0) == 0 for i in ids], bool
        )

    parts = []
    for s, view in views.items():
        if s not in world:
            continue
        reg = view.registered
        k_orig = view.K_original if view.K_original is not None else np.full_like(view.K, np.nan)
        parts.append(CameraEstimates(
            image_ids=view.image_ids[reg], subset_ids=np.full(int(reg.sum()), s, np.int64),
            cam_from_world=subset_cameras_to_world(view.cam_from_world[reg], world[s]),
            K_original=k_orig[reg], score=frame_scores(view)[reg],
            suspect=suspect(s, view.image_ids[reg].tolist()),
        ))  # fmt: skip
    catalog = read_table(ctx.input_path("embed", "catalog"), CatalogRow).to_pylist()
    usable = [r for r in catalog if r["usable"]]
    all_ids = np.array([r["image_id"] for r in usable], np.int64)
    fused = fuse_cameras(CameraEstimates.concatenate(parts), all_ids, params.fusion)
    size = {r["image_id"]: (r["width"], r["height"]) for r in usable}
    cam_rows = []
    for i, image_id in enumerate(fused.image_ids.tolist()):
        ok = bool(fused.registered[i])
        cam_rows.append({
            "image_id": image_id, "registered": ok,
            "cam_from_world": float_list(fused.cam_from_world[i]) if ok else None,
            "K": float_list(fused.K_original[i]) if ok else None,
            "width": size[image_id][0], "height": size[image_id][1],
            "source_subsets": list(fused.source_subsets[i]),
            "primary_subset": int(fused.chosen_subset[i]) if ok else None,
        })  # fmt: skip
    write_rows(CAMERAS.at(ctx.out_dir), AlignedCameraRow, cam_rows)
    return StageResult(
        outputs=[SUBSETS.path, PAIRS.path, CAMERAS.path],
        summary={
            "subsets": len(views), "aligned_subsets": len(world), "pairs": len(pairs),
            "fallbacks": sum(p.method in ("cameras", "hybrid") for p in pairs),
            "pair_methods": {m: sum(p.method == m for p in pairs) for m in sorted(
                {p.method for p in pairs})},
            "rejected_frames": int(sum(p.rejected_image_ids.size for p in pairs)),
            "suspect_images": int(np.sum(fused.suspect & fused.registered)),
            "failed_pairs": sum(p.method == "failed" for p in pairs),
            "links_tried": len(links), "links": sum(k.a_from_b is not None for k in links),
            "components": len(results), "registered_images": int(fused.registered.sum()),
            "images": len(all_ids), "method": "chain" if params.solver == "chain" else kept.method,
        },
    )  # fmt: skip


SPEC = StageSpec(
    name="align",
    help="Align all subsets into one world frame (IRLS Huber Sim(3), robust pose graph).",
    params=AlignParams,
    upstream=("embed", "infer-subset"),
    run=run,
    uses_device=True,
    outputs=(SUBSETS, PAIRS, CAMERAS),
)
