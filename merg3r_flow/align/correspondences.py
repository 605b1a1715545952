"""Dense 3D-3D correspondences between two subsets from the images they share.

For every image registered in both subsets, a regular grid of ORIGINAL-image pixels is mapped
into each subset's prediction image (``pred_from_orig``; the two subsets may predict the image
at different resolutions or crops), depth and confidence are sampled there and the pixel is
lifted to 3D in each subset's own frame. The same pixel of the same image is the same surface
point, so the two lifts correspond. Where either side's depth is sparse (under
``sparse_below`` of the grid: a classical backend's triangulated points), the samples are the
pixels where subset a has depth instead, looked up at the nearest pixel on both sides: two
subsets that triangulated the same keypoint of a shared image then give one correspondence.

Confidence normalisation (the two subsets' confidences are not comparable): each side's
confidences of the candidate pairs (valid on both sides) are replaced by their *percentile rank*
within that side (``rank``, in (0, 1], ties share the highest rank), or divided by the side's
median (``median``). A pair is kept when its confidence passes the ``percentile``-th percentile
on both sides; its weight is ``sqrt(c_a c_b)`` of the normalised confidences.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.align.views import (
    SubsetView,
    affine_scale,
    apply_affine,
    camera_centers,
    original_grid,
    sample_frame,
    unproject,
)
from merg3r_flow.errors import ArtifactError


class CorrespondenceOptions(BaseModel):
    """How correspondences are sampled and filtered."""

    model_config = ConfigDict(extra="forbid")

    stride: float = Field(
        8.0, gt=0.0, description="grid spacing in prediction pixels of the coarser subset"
    )
    percentile: float = Field(
        70.0, ge=0.0, lt=100.0, description="confidence percentile to pass, on both sides"
    )
    normalisation: Literal["rank", "median"] = Field(
        "rank", description="make confidences comparable: percentile rank or divide by median"
    )
    interpolation: Literal["bilinear", "nearest"] = "bilinear"
    sparse_below: float = Field(
        0.2,
        ge=0.0,
        le=1.0,
        description="a shared frame whose depth covers less than this fraction of its grid on "
        "either side (a classical backend's triangulated points) is sampled at the pixels "
        "where both subsets have depth, nearest pixel, instead of on the regular grid (a grid "
        "sample then almost never lands on a depth pixel of both)",
    )
    max_depth_ratio: float = Field(
        1.15,
        ge=1.0,
        description="bilinear: largest max/min depth ratio of the 4 neighbours (a depth edge; "
        "must stay above the per-pixel depth noise, or most samples are rejected; see "
        "BENCHMARKS.md, Alignment end to end)",
    )


@dataclass(frozen=True)
class Correspondences:
    """3D correspondences between subsets ``a`` and ``b`` (``points_a ≈ a_from_b(points_b)``).

    Attributes:
        subset_a, subset_b: subset ids.
        points_a: [N, 3] points in subset a's frame (a's units).
        points_b: [N, 3] the same surface points in subset b's frame (b's units).
        weights: [N] ``sqrt(c_a c_b)`` of the normalised confidences.
        conf_a, conf_b: [N] normalised confidences.
        frame: [N] int index into ``shared_image_ids`` of each pair's image.
        shared_image_ids: [S] images registered in both subsets (ascending).
        cam_from_world_a: [S, 3, 4] their poses in subset a's frame.
        cam_from_world_b: [S, 3, 4] their poses in subset b's frame.
        n_samples: grid pixels sampled over all shared frames.
        n_candidates: samples with valid depth and confidence on both sides.
        depth_ratio: median ``z_a / z_b`` over candidates (``None`` without candidates): the
            scale of ``a_from_b`` as seen by the depth maps.
        depth_scale_a, depth_scale_b: median z-depth of the candidates on each side (subset
            units; ``None`` without candidates) — a characteristic length of each subset.
        depth_a, depth_b: [N] z-depth of each kept pair on each side (subset units), the
            per-point length that makes residuals relative; ``None`` when not recorded.
        frame_depth_ratio: [S] median ``z_a / z_b`` over each shared frame's candidates (NaN
            for a frame without candidates); ``None`` when not recorded.
        extent_a: RMS distance of ALL of subset a's registered camera centres to the shared
            cameras' centroid (a's units): the lever arm over which an error of ``a_from_b``
            reaches the rest of the subset; ``None`` when not recorded.
    """

    subset_a: int
    subset_b: int
    points_a: np.ndarray
    points_b: np.ndarray
    weights: np.ndarray
    conf_a: np.ndarray
    conf_b: np.ndarray
    frame: np.ndarray
    shared_image_ids: np.ndarray
    cam_from_world_a: np.ndarray
    cam_from_world_b: np.ndarray
    n_samples: int
    n_candidates: int
    depth_ratio: float | None
    depth_scale_a: float | None
    depth_scale_b: float | None
    depth_a: np.ndarray | None = None
    depth_b: np.ndarray | None = None
    frame_depth_ratio: np.ndarray | None = None
    extent_a: float | None = None

    @property
    def n_points(self) -> int:
        """Number of kept pairs."""
        return int(self.points_a.shape[0])

    @property
    def n_shared(self) -> int:
        """Number of shared registered images."""
        return int(self.shared_image_ids.shape[0])

    def centers_a(self) -> np.ndarray:
        """[S, 3] shared cameras' centres in subset a's frame."""
        return camera_centers(self.cam_from_world_a)

    def centers_b(self) -> np.ndarray:
        """[S, 3] shared cameras' centres in subset b's frame."""
        return camera_centers(self.cam_from_world_b)

    def restrict(self, frames: np.ndarray) -> Correspondences:
        """The correspondences of the shared frames ``frames`` only ([S] bool mask).

        Kept pairs, cameras and per-frame ratios are restricted and ``frame`` is re-indexed
        into the kept frames; ``n_samples``/``n_candidates`` and the depth scales stay those of
        all frames; ``depth_ratio`` becomes the median of the kept frames' ratios when known.
        """
        m = np.asarray(frames, bool).reshape(-1)
        if m.shape != (self.n_shared,):
            raise ValueError(f"restrict: mask must be [{self.n_shared}], got {m.shape}")
        new_index = np.cumsum(m) - 1
        keep = m[self.frame]
        ratio = self.depth_ratio
        fdr = None if self.frame_depth_ratio is None else self.frame_depth_ratio[m]
        if fdr is not None and np.any(np.isfinite(fdr)):
            ratio = float(np.median(fdr[np.isfinite(fdr)]))
        return replace(
            self,
            points_a=self.points_a[keep],
            points_b=self.points_b[keep],
            weights=self.weights[keep],
            conf_a=self.conf_a[keep],
            conf_b=self.conf_b[keep],
            frame=new_index[self.frame[keep]],
            shared_image_ids=self.shared_image_ids[m],
            cam_from_world_a=self.cam_from_world_a[m],
            cam_from_world_b=self.cam_from_world_b[m],
            depth_ratio=ratio,
            depth_a=None if self.depth_a is None else self.depth_a[keep],
            depth_b=None if self.depth_b is None else self.depth_b[keep],
            frame_depth_ratio=fdr,
        )


def shared_image_ids(a: SubsetView, b: SubsetView) -> np.ndarray:
    """[S] ascending ids of the images registered in both subsets."""
    return np.intersect1d(a.registered_image_ids(), b.registered_image_ids())


def normalise_confidence(
    conf: np.ndarray, mode: Literal["rank", "median"]
) -> tuple[np.ndarray, np.ndarray]:
    """(normalised [N], passes-threshold helper values [N]) of positive confidences [N].

    ``rank``: ``rank / N`` with ties sharing the highest rank (so equal confidences all pass any
    percentile below 100). ``median``: ``conf / median(conf)``. The second array is what is
    compared against the percentile (ranks, or the normalised values themselves).
    """
    c = np.asarray(conf, np.float64)
    if c.size == 0:
        return c.copy(), c.copy()
    if mode == "rank":
        from scipy.stats import rankdata

        r = rankdata(c, method="max") / c.size
        return r, r
    if mode == "median":
        m = float(np.median(c))
        n = c / m if m > 0 else np.ones_like(c)
        return n, n
    raise ValueError(f"normalise_confidence: unknown mode {mode!r}")


def _passes(values: np.ndarray, percentile: float, mode: str) -> np.ndarray:
    if values.size == 0 or percentile <= 0:
        return np.ones(values.shape, bool)
    if mode == "rank":
        return values > percentile / 100.0
    return values >= np.percentile(values, percentile)


def shared_correspondences(
    a: SubsetView, b: SubsetView, options: CorrespondenceOptions | None = None
) -> Correspondences:
    """Correspondences of every image registered in both ``a`` and ``b``.

    See the module docstring for the sampling, normalisation and filtering. Reads the depth and
    confidence of the shared frames only.

    Raises:
        ArtifactError: the two subsets disagree on a shared image's original size.
    """
    opts = options or CorrespondenceOptions()
    shared = shared_image_ids(a, b)
    pa: list[np.ndarray] = []
    pb: list[np.ndarray] = []
    ca: list[np.ndarray] = []
    cb: list[np.ndarray] = []
    fr: list[np.ndarray] = []
    n_samples = 0
    for k, image_id in enumerate(shared.tolist()):
        ra, rb = a.row(image_id), b.row(image_id)
        size_a, size_b = a.original_size[ra], b.original_size[rb]
        if not np.array_equal(size_a, size_b):
            raise ArtifactError(
                f"image {image_id}: original size {tuple(size_a)} in subset {a.subset_id} but "
                f"{tuple(size_b)} in subset {b.subset_id}; rerun infer-subset"
            )
        frames = {id(a): a.frame(ra), id(b): b.frame(rb)}
        coverage = min(float(np.mean(np.asarray(d) > 0)) for d, _c in frames.values())
        interpolation = opts.interpolation
        if coverage < opts.sparse_below:
            # sparse depth: sample where subset a has depth (original pixels), nearest pixel
            ys, xs = np.nonzero(np.asarray(frames[id(a)][0]) > 0)
            A = np.vstack([np.asarray(a.pred_from_orig[ra], np.float64), [0.0, 0.0, 1.0]])
            grid = apply_affine(np.linalg.inv(A)[:2], np.stack([xs, ys], axis=1))
            interpolation = "nearest"
        else:
            scale = float(
                min(affine_scale(a.pred_from_orig[ra]), affine_scale(b.pred_from_orig[rb]))
            )
            grid = original_grid(int(size_a[0]), int(size_a[1]), opts.stride / scale)
        n_samples += grid.shape[0]
        lifted = []
        for view, row in ((a, ra), (b, rb)):
            px = apply_affine(view.pred_from_orig[row], grid)
            depth, conf = frames[id(view)]
            d, c, ok = sample_frame(
                depth,
                conf,
                px,
                interpolation=interpolation,
                max_depth_ratio=opts.max_depth_ratio,
            )
            lifted.append((px, d, c, ok, view, row))
        ok = lifted[0][3] & lifted[1][3]
        if not np.any(ok):
            continue
        for (px, d, c, _, view, row), pts, confs in ((lifted[0], pa, ca), (lifted[1], pb, cb)):
            pts.append(unproject(px[ok], d[ok], view.K[row], view.cam_from_world[row]))
            confs.append(np.stack([c[ok], d[ok]], axis=1))
        fr.append(np.full(int(ok.sum()), k, np.int64))
    S = shared.shape[0]
    cfw_a = a.cam_from_world[[a.row(i) for i in shared.tolist()]].reshape(S, 3, 4)
    cfw_b = b.cam_from_world[[b.row(i) for i in shared.tolist()]].reshape(S, 3, 4)
    extent_a = None
    if S:
        all_a = camera_centers(a.cam_from_world[a.registered])
        all_a = all_a[np.all(np.isfinite(all_a), axis=1)]
        shared_a = camera_centers(cfw_a)
        shared_a = shared_a[np.all(np.isfinite(shared_a), axis=1)]
        if len(all_a) and len(shared_a):
            d = all_a - shared_a.mean(axis=0)
            extent_a = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    if not fr:
        empty3 = np.zeros((0, 3))
        empty = np.zeros(0)
        return Correspondences(
            a.subset_id, b.subset_id, empty3, empty3.copy(), empty, empty.copy(), empty.copy(),
            np.zeros(0, np.int64), shared, cfw_a, cfw_b, n_samples, 0, None, None, None,
            empty.copy(), empty.copy(), np.full(S, np.nan), extent_a,
        )  # fmt: skip
    points_a = np.concatenate(pa)
    points_b = np.concatenate(pb)
    cda = np.concatenate(ca)
    cdb = np.concatenate(cb)
    frame = np.concatenate(fr)
    n_candidates = int(points_a.shape[0])
    ratio = cda[:, 1] / cdb[:, 1]
    depth_ratio = float(np.median(ratio))
    frame_ratio = np.full(S, np.nan)
    for k in np.unique(frame).tolist():
        frame_ratio[k] = float(np.median(ratio[frame == k]))
    depth_scale_a = float(np.median(cda[:, 1]))
    depth_scale_b = float(np.median(cdb[:, 1]))
    na, ta = normalise_confidence(cda[:, 0], opts.normalisation)
    nb, tb = normalise_confidence(cdb[:, 0], opts.normalisation)
    keep = _passes(ta, opts.percentile, opts.normalisation) & _passes(
        tb, opts.percentile, opts.normalisation
    )
    return Correspondences(
        subset_a=a.subset_id,
        subset_b=b.subset_id,
        points_a=points_a[keep],
        points_b=points_b[keep],
        weights=np.sqrt(na[keep] * nb[keep]),
        conf_a=na[keep],
        conf_b=nb[keep],
        frame=frame[keep],
        shared_image_ids=shared,
        cam_from_world_a=cfw_a,
        cam_from_world_b=cfw_b,
        n_samples=n_samples,
        n_candidates=n_candidates,
        depth_ratio=depth_ratio,
        depth_scale_a=depth_scale_a,
        depth_scale_b=depth_scale_b,
        depth_a=cda[keep, 1],
        depth_b=cdb[keep, 1],
        frame_depth_ratio=frame_ratio,
        extent_a=extent_a,
    )
