"""One subset's prediction as seen by ``align``, and pixel/depth helpers.

Conventions (see :mod:`merg3r_flow.backends.base`): poses are ``cam_from_world`` [T, 3, 4] in the
subset's own frame and units, OpenCV axes; ``K`` [T, 3, 3] is at the prediction resolution
(h x w); ``pred_from_orig`` [T, 2, 3] maps original-image pixels to prediction pixels (OpenCV
pixel centres: the top-left pixel centre is (0, 0)); depth is z-depth in subset units, 0 = no
estimate; confidence >= 0, 0 = no estimate.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np


@dataclass(frozen=True)
class SubsetView:
    """One subset's reconstruction (arrays of ``infer-subset``'s ``prediction.zarr``).

    Attributes:
        subset_id: the subset's id.
        image_ids: [T] int64 catalogue image ids, in subset order.
        cam_from_world: [T, 3, 4] float64 world-to-camera in the subset frame.
        K: [T, 3, 3] float64 intrinsics at the prediction resolution.
        pred_from_orig: [T, 2, 3] float64 original pixel -> prediction pixel affine maps.
        original_size: [T, 2] int64 original (width, height).
        depth: [T, h, w] z-depth; any array-like whose ``[i]`` gives one frame (numpy, zarr), so
            frames can be loaded lazily.
        confidence: [T, h, w] confidence, same indexing as ``depth``.
        registered: [T] bool; unregistered frames are ignored everywhere.
        K_original: optional [T, 3, 3] intrinsics at the original resolution.
    """

    subset_id: int
    image_ids: np.ndarray
    cam_from_world: np.ndarray
    K: np.ndarray
    pred_from_orig: np.ndarray
    original_size: np.ndarray
    depth: Any
    confidence: Any
    registered: np.ndarray
    K_original: np.ndarray | None = None
    _rows: dict[int, int] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "image_ids", np.asarray(self.image_ids, np.int64).reshape(-1))
        t = self.image_ids.shape[0]
        set_(self, "cam_from_world", np.asarray(self.cam_from_world, np.float64))
        set_(self, "K", np.asarray(self.K, np.float64))
        set_(self, "pred_from_orig", np.asarray(self.pred_from_orig, np.float64))
        set_(self, "original_size", np.asarray(self.original_size, np.int64))
        set_(self, "registered", np.asarray(self.registered, bool).reshape(-1))
        if self.K_original is not None:
            set_(self, "K_original", np.asarray(self.K_original, np.float64))
        expected = {
            "cam_from_world": (t, 3, 4),
            "K": (t, 3, 3),
            "pred_from_orig": (t, 2, 3),
            "original_size": (t, 2),
            "registered": (t,),
        }
        for key, shape in expected.items():
            if getattr(self, key).shape != shape:
                raise ValueError(
                    f"SubsetView {self.subset_id}: {key} has shape {getattr(self, key).shape}, "
                    f"expected {shape}"
                )
        for key in ("depth", "confidence"):
            shape = tuple(getattr(self, key).shape)
            if len(shape) != 3 or shape[0] != t:
                raise ValueError(
                    f"SubsetView {self.subset_id}: {key} has shape {shape}, expected ({t}, h, w)"
                )
        if len(set(self.image_ids.tolist())) != t:
            raise ValueError(f"SubsetView {self.subset_id}: image_ids are not unique")
        self._rows.update({int(i): r for r, i in enumerate(self.image_ids.tolist())})

    @classmethod
    def from_group(cls, subset_id: int, group: Mapping[str, Any]) -> SubsetView:
        """A view of a ``SubsetPredictionGroup`` (a zarr group or any mapping of arrays).

        Small arrays are read eagerly; ``depth`` and ``confidence`` stay lazy (one frame is
        read per ``[i]``).
        """
        k_orig = group.get("K_original", None)
        return cls(
            subset_id=int(subset_id),
            image_ids=np.asarray(group["image_ids"][...]),
            cam_from_world=np.asarray(group["cam_from_world"][...]),
            K=np.asarray(group["K"][...]),
            pred_from_orig=np.asarray(group["pred_from_orig"][...]),
            original_size=np.asarray(group["original_size"][...]),
            depth=group["depth"],
            confidence=group["confidence"],
            registered=np.asarray(group["registered"][...]),
            K_original=None if k_orig is None else np.asarray(k_orig[...]),
        )

    def __len__(self) -> int:
        return int(self.image_ids.shape[0])

    @property
    def prediction_shape(self) -> tuple[int, int]:
        """(h, w) of the prediction images."""
        shape = tuple(self.depth.shape)
        return int(shape[1]), int(shape[2])

    def row(self, image_id: int) -> int:
        """Row of ``image_id`` in this subset (KeyError naming it when absent)."""
        try:
            return self._rows[int(image_id)]
        except KeyError:
            raise KeyError(f"image {image_id} is not in subset {self.subset_id}") from None

    def registered_image_ids(self) -> np.ndarray:
        """[R] int64 ids of the registered frames, in subset order."""
        return self.image_ids[self.registered]

    def frame(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """(depth [h, w], confidence [h, w]) float64 of one frame (loaded on demand)."""
        return (
            np.asarray(self.depth[row], np.float64),
            np.asarray(self.confidence[row], np.float64),
        )


def camera_centers(cam_from_world: np.ndarray) -> np.ndarray:
    """[..., 3] camera centres ``C = -R^T t`` of poses [..., 3, 4] (same frame and units)."""
    P = np.asarray(cam_from_world, np.float64)
    return -np.einsum("...ji,...j->...i", P[..., :3], P[..., 3])


def affine_scale(pred_from_orig: np.ndarray) -> np.ndarray:
    """[...] isotropic scale ``sqrt(|det A|)`` (prediction px per original px) of [..., 2, 3]."""
    A = np.asarray(pred_from_orig, np.float64)
    return np.sqrt(np.abs(A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]))


def original_grid(width: int, height: int, stride: float) -> np.ndarray:
    """[N, 2] pixel centres (x, y) of a regular grid over a ``width`` x ``height`` image.

    Original-image pixels, OpenCV centres; spacing ``stride`` px, the grid centred in the image.
    """
    if stride <= 0:
        raise ValueError(f"original_grid: stride must be positive, got {stride}")

    def axis(n: int) -> np.ndarray:
        count = max(1, int(np.floor((n - 1) / stride)) + 1)
        offset = ((n - 1) - (count - 1) * stride) / 2.0
        return offset + stride * np.arange(count)

    xs, ys = np.meshgrid(axis(int(width)), axis(int(height)))
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


def apply_affine(pred_from_orig: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """[N, 2] ``A @ [x, y, 1]`` for an affine [2, 3] and pixels [N, 2]."""
    A = np.asarray(pred_from_orig, np.float64)
    return np.asarray(pixels, np.float64) @ A[:, :2].T + A[:, 2]


def sample_frame(
    depth: np.ndarray,
    confidence: np.ndarray,
    pixels: np.ndarray,
    *,
    interpolation: Literal["bilinear", "nearest"] = "bilinear",
    max_depth_ratio: float = 1.05,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth and confidence of one prediction image at sub-pixel positions.

    Args:
        depth: [h, w] z-depth, 0 = none.
        confidence: [h, w] confidence, 0 = none.
        pixels: [N, 2] prediction-pixel positions (x, y), OpenCV centres.
        interpolation: ``bilinear`` needs all 4 neighbours valid (depth > 0 and confidence > 0)
            and their depths within a factor ``max_depth_ratio`` of each other (so a sample that
            straddles a depth edge is rejected, not blended), and interpolates inverse depth
            (exact on planes); ``nearest`` takes the nearest pixel.
        max_depth_ratio: see ``interpolation``.

    Returns:
        (depth [N], confidence [N], valid [N] bool); depth and confidence are 0 where invalid.
    """
    h, w = depth.shape
    p = np.asarray(pixels, np.float64)
    n = p.shape[0]
    out_d = np.zeros(n)
    out_c = np.zeros(n)
    if interpolation == "nearest":
        xi = np.rint(p[:, 0])
        yi = np.rint(p[:, 1])
        inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
        xi = np.clip(xi, 0, w - 1).astype(np.int64)
        yi = np.clip(yi, 0, h - 1).astype(np.int64)
        d = depth[yi, xi]
        c = confidence[yi, xi]
        valid = inside & (d > 0) & (c > 0)
        out_d[valid] = d[valid]
        out_c[valid] = c[valid]
        return out_d, out_c, valid
    if interpolation != "bilinear":
        raise ValueError(f"sample_frame: unknown interpolation {interpolation!r}")
    x, y = p[:, 0], p[:, 1]
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    x0 = np.clip(np.floor(x), 0, max(w - 2, 0)).astype(np.int64)
    y0 = np.clip(np.floor(y), 0, max(h - 2, 0)).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx = np.clip(x - x0, 0.0, 1.0)
    fy = np.clip(y - y0, 0.0, 1.0)
    corners = [(y0, x0), (y0, x1), (y1, x0), (y1, x1)]
    wts = [(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]
    ds = np.stack([depth[yy, xx] for yy, xx in corners])  # [4, N]
    cs = np.stack([confidence[yy, xx] for yy, xx in corners])
    ok = inside & np.all(ds > 0, axis=0) & np.all(cs > 0, axis=0)
    dmax = ds.max(axis=0)
    dmin = ds.min(axis=0)
    ok &= dmax <= max_depth_ratio * np.where(dmin > 0, dmin, np.inf)
    W = np.stack(wts)
    # interpolate inverse depth: it is affine in pixel coordinates over a plane, so planar
    # surfaces are sampled exactly (depth itself is not)
    d = 1.0 / np.sum(W / np.where(ds > 0, ds, np.inf), axis=0).clip(1e-300)
    c = np.sum(W * cs, axis=0)
    out_d[ok] = d[ok]
    out_c[ok] = c[ok]
    return out_d, out_c, ok


def unproject(
    pixels: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray
) -> np.ndarray:
    """[N, 3] points in the pose's world frame from pixels [N, 2] with z-depths [N].

    ``x_cam = z K^-1 [u, v, 1]``, then ``x_world = R^T (x_cam - t)``; ``K`` [3, 3] must be in the
    pixels' resolution, ``cam_from_world`` [3, 4].
    """
    p = np.asarray(pixels, np.float64)
    z = np.asarray(depth, np.float64)
    rays = np.linalg.solve(np.asarray(K, np.float64), np.stack([p[:, 0], p[:, 1], np.ones(len(p))]))
    x_cam = rays.T * z[:, None]
    P = np.asarray(cam_from_world, np.float64)
    return (x_cam - P[:, 3]) @ P[:, :3]


def frame_scores(view: SubsetView) -> np.ndarray:
    """[T] per-frame score comparable across subsets: mean positive confidence of the frame
    divided by the median of those means over the subset's registered frames (0 for frames with
    no estimate or unregistered). Reads every registered frame's confidence once."""
    means = np.zeros(len(view))
    for row in np.flatnonzero(view.registered):
        conf = np.asarray(view.confidence[row], np.float64)
        pos = conf[conf > 0]
        means[row] = float(pos.mean()) if pos.size else 0.0
    ref = means[view.registered & (means > 0)]
    if ref.size == 0:
        return means
    return means / float(np.median(ref))
