"""The report's figures: pure functions from numpy arrays to PNG (or JPEG) bytes.

Figures are drawn with matplotlib's object API on an Agg canvas (no global backend, no window).
Inputs are already bounded by the caller (see :mod:`merg3r_flow.inspect.report`); functions that
take an N x N matrix expect at most a few hundred rows (use :func:`binned_matrix`).
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

DPI = 100


def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def subsample_indices(n: int, k: int, seed: int = 0) -> np.ndarray:
    """At most ``k`` sorted indices of ``range(n)``, drawn without replacement (seeded)."""
    if n <= k:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=k, replace=False))


def even_indices(n: int, k: int) -> np.ndarray:
    """At most ``k`` evenly spaced indices of ``range(n)`` (first and last included)."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, k)).astype(np.int64))


def binned_matrix(
    rows: np.ndarray, cols: np.ndarray, values: np.ndarray, n: int, max_side: int = 400
) -> tuple[np.ndarray, int]:
    """An n x n sparse matrix shown at most ``max_side`` wide: the max of each bin.

    Args:
        rows, cols: [E] integer coordinates in ``0..n-1``; values: [E].
    Returns:
        (matrix [m, m] float64 with NaN where a bin is empty, bin width in rows).
    """
    step = max(1, math.ceil(n / max_side))
    m = max(1, math.ceil(n / step))
    out = np.full((m, m), -np.inf)
    np.maximum.at(out, (np.asarray(rows) // step, np.asarray(cols) // step), values)
    out[np.isneginf(out)] = np.nan
    return out, step


def principal_plane(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre [3] and the two principal axes [2, 3] of a point set (a "top-down" plane).

    For cameras around a scene, the least-spread direction is the up axis, so projecting on
    the two main axes is a top-down view. Fewer than 3 points: the world x and z axes.
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    if xyz.shape[0] < 3:
        centre = xyz.mean(axis=0) if xyz.size else np.zeros(3)
        return centre, np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    centre = xyz.mean(axis=0)
    _u, _s, vt = np.linalg.svd(xyz - centre, full_matrices=False)
    return centre, vt[:2]


def camera_centres(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centres [T, 3] (world frame) of ``cam_from_world`` [T, 3, 4]: ``C = -R^T t``."""
    T = np.asarray(cam_from_world, dtype=np.float64).reshape(-1, 3, 4)
    return -np.einsum("nji,nj->ni", T[:, :, :3], T[:, :, 3])


def thumbnail_jpeg(path: Path, size: int = 96) -> bytes | None:
    """A JPEG thumbnail (longest side ``size`` pixels) of an image file; None if unreadable."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im = ImageOps.exif_transpose(im)
            im.draft("RGB", (size, size))
            im = im.convert("RGB")
            im.thumbnail((size, size))
            buf = io.BytesIO()
            im.save(buf, format="JPEG", quality=80)
            return buf.getvalue()
    except (OSError, UnidentifiedImageError, ValueError):
        return None


def similarity_plot(matrix: np.ndarray, path: np.ndarray, step: int = 1) -> bytes:
    """The similarity matrix in catalogue order with the path's edges, and reordered by it.

    Args:
        matrix: [m, m] similarity (NaN: not stored), rows/columns in descriptor order, already
            binned by ``step`` rows.
        path: [P] row indices (unbinned) of the pseudo-video, in order.
    """
    fig = _figure(11, 5)
    left, right = fig.subplots(1, 2)
    img = left.imshow(matrix, cmap="viridis", interpolation="nearest")
    if path.size > 1:
        left.plot(path[1:] / step, path[:-1] / step, color="red", lw=0.8, marker=".", ms=3)
    left.set_title("catalogue order (red: path edges)", fontsize=10)
    left.set_xlabel(f"image (descriptor row{'' if step == 1 else f' / {step}'})")
    left.set_ylabel(f"image (descriptor row{'' if step == 1 else f' / {step}'})")
    fig.colorbar(img, ax=left, label="cosine similarity")
    binned = np.unique(path // step)
    order = path // step
    _, first = np.unique(order, return_index=True)
    ordered_bins = order[np.sort(first)]
    reordered = matrix[np.ix_(ordered_bins, ordered_bins)] if binned.size else matrix
    img2 = right.imshow(reordered, cmap="viridis", interpolation="nearest")
    right.set_title("reordered along the path (path = first off-diagonal)", fontsize=10)
    right.set_xlabel("pseudo-video rank")
    right.set_ylabel("pseudo-video rank")
    fig.colorbar(img2, ax=right, label="cosine similarity")
    return _png(fig)


def membership_plot(
    rank: np.ndarray, subset: np.ndarray, overlap: np.ndarray, sizes: dict[int, int]
) -> bytes:
    """Subset membership along the pseudo-video: one marker per (subset, image).

    Args:
        rank: [R] pseudo-video rank of each membership row; subset: [R] subset id;
        overlap: [R] bool, the image is shared with another subset; sizes: subset -> size.
    """
    fig = _figure(11, 4.5)
    ax, bar = fig.subplots(1, 2, width_ratios=[3, 1])
    ms = 12 if rank.size < 2000 else 2
    ax.scatter(rank[~overlap], subset[~overlap], s=ms, c="tab:blue", label="own image")
    ax.scatter(rank[overlap], subset[overlap], s=ms, c="tab:orange", label="overlap image")
    from matplotlib.ticker import MaxNLocator

    ax.set_xlabel("pseudo-video rank")
    ax.set_ylabel("subset id")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    bar.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title("subset membership along the pseudo-video")
    ax.legend(loc="upper left", fontsize=8)
    ids = sorted(sizes)
    bar.barh(ids, [sizes[i] for i in ids], color="tab:blue")
    bar.set_xlabel("images in subset")
    bar.set_ylabel("subset id")
    bar.set_title("subset sizes")
    return _png(fig)


def subset_cameras_plot(subsets: Sequence[tuple[int, np.ndarray, np.ndarray]]) -> bytes:
    """Top-down views of each subset's cameras in the subset's own frame.

    Args:
        subsets: (subset id, centres [T, 3] in subset units, registered [T] bool) per subset,
            at most ~16 (the caller samples).
    """
    n = max(1, len(subsets))
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig = _figure(3 * cols + 1, 2.8 * rows + 0.6)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    for ax, (sid, centres, registered) in zip(axes, subsets, strict=False):
        centre, plane = principal_plane(centres[registered] if registered.any() else centres)
        uv = (centres - centre) @ plane.T
        ax.plot(uv[registered, 0], uv[registered, 1], "-", color="0.7", lw=0.8)
        ax.scatter(uv[registered, 0], uv[registered, 1], s=14, c=np.flatnonzero(registered))
        if (~registered).any():
            ax.scatter(uv[~registered, 0], uv[~registered, 1], s=20, marker="x", c="red")
        ax.set_title(f"subset {sid}: {int(registered.sum())}/{registered.size} registered")
        ax.set_xlabel("principal axis 1 (subset units)")
        ax.set_ylabel("principal axis 2")
        ax.set_aspect("equal", adjustable="datalim")
    for ax in axes[len(subsets) :]:
        ax.set_axis_off()
    fig.suptitle("cameras of each subset (top-down, colour = position in subset, x = failed)")
    return _png(fig)


def alignment_plot(
    labels: Sequence[str],
    residual: np.ndarray,
    inlier: np.ndarray,
    fallback: np.ndarray,
) -> bytes:
    """Pairwise alignment quality: median residual and inlier fraction per subset pair.

    Args:
        labels: [E] pair names ("0-1"); residual: [E] median residual in subset a's units (NaN
            when not computed); inlier: [E] inlier fraction in [0, 1] (NaN: none);
        fallback: [E] bool, solved from the shared cameras.
    """
    fig = _figure(11, 4)
    ax1, ax2 = fig.subplots(1, 2)
    colours = np.where(fallback, "tab:orange", "tab:blue")
    if len(labels) <= 40:
        x = np.arange(len(labels))
        ax1.bar(x, np.nan_to_num(residual), color=colours)
        ax2.bar(x, np.nan_to_num(inlier), color=colours)
        for ax in (ax1, ax2):
            ax.set_xticks(x, labels, rotation=90 if len(labels) > 12 else 0, fontsize=8)
            ax.set_xlabel("subset pair (a-b)")
    else:
        for ax, values in ((ax1, residual), (ax2, inlier)):
            for flag, colour, name in ((False, "tab:blue", "dense"), (True, "tab:orange", "")):
                v = values[(fallback == flag) & np.isfinite(values)]
                if v.size:
                    ax.hist(v, bins=30, color=colour, alpha=0.7, label=name or "fallback")
            ax.set_ylabel("pairs")
            ax.legend(fontsize=8)
        ax1.set_xlabel("median residual (subset a's units)")
        ax2.set_xlabel("inlier fraction")
    if len(labels) <= 40:
        ax1.set_ylabel("median residual (subset a's units)")
        ax2.set_ylabel("inlier fraction")
    for ax, values in ((ax1, residual), (ax2, inlier)):
        if not np.isfinite(values).any():
            ax.text(
                0.5, 0.5, "no dense residuals:\nevery pair was solved from shared cameras",
                ha="center", va="center", transform=ax.transAxes, color="0.4",
            )  # fmt: skip
    ax1.set_title("median 3D residual per pair (orange: camera fallback)")
    ax2.set_title("inlier fraction per pair")
    return _png(fig)


def match_graph_plot(matrix: np.ndarray, step: int, ratio: np.ndarray) -> bytes:
    """The match graph as an adjacency image (pseudo-video order) and the verified ratio.

    Args:
        matrix: [m, m] verified matches per pair (binned max, NaN: no pair), symmetric.
        step: images per bin.
        ratio: [E] verified / raw matches per pair.
    """
    fig = _figure(11, 4.8)
    ax, hist = fig.subplots(1, 2, width_ratios=[1.3, 1])
    img = ax.imshow(np.log10(1 + matrix), cmap="magma", interpolation="nearest")
    fig.colorbar(img, ax=ax, label="log10(1 + verified matches)")
    unit = "pseudo-video rank" + ("" if step == 1 else f" / {step}")
    ax.set_xlabel(unit)
    ax.set_ylabel(unit)
    ax.set_title("match graph (verified matches per image pair)")
    r = ratio[np.isfinite(ratio)]
    hist.hist(r, bins=np.linspace(0, 1, 21), color="tab:green")
    hist.set_xlabel("verified / raw matches")
    hist.set_ylabel("image pairs")
    hist.set_title("verified-match ratio per pair")
    return _png(fig)


def track_plot(length: np.ndarray, confidence: np.ndarray, method: np.ndarray) -> bytes:
    """Track statistics: length histogram and confidence by how the point was made.

    Args:
        length: [L] observations per track; confidence: [L]; method: [L] str.
    """
    fig = _figure(11, 4)
    ax1, ax2 = fig.subplots(1, 2)
    top = int(min(length.max(initial=2), 30))
    clipped = np.minimum(length, top + 1)
    values, counts = np.unique(clipped, return_counts=True)
    ax1.bar(values, counts, color="tab:purple")
    ax1.set_xticks(values, [str(v) if v <= top else f">{top}" for v in values], fontsize=8)
    ax1.set_xlabel("track length (images)")
    ax1.set_ylabel("tracks")
    ax1.set_yscale("log")
    ax1.set_title(f"track lengths ({length.size} tracks, mean {length.mean():.2f})")
    for name in sorted(set(method.tolist())):
        v = confidence[(method == name) & np.isfinite(confidence)]
        if v.size:
            ax2.hist(v, bins=30, alpha=0.7, label=f"{name} ({v.size})")
    ax2.set_xlabel("track confidence")
    ax2.set_ylabel("tracks")
    ax2.set_title("confidence by point source")
    ax2.legend(fontsize=8)
    return _png(fig)


def ba_plot(
    iteration: np.ndarray,
    loss: np.ndarray,
    mean_error: np.ndarray,
    median_error: np.ndarray,
    before: np.ndarray,
    after: np.ndarray,
) -> bytes:
    """The bundle adjustment: loss and reprojection error per iteration, errors before/after.

    Args:
        iteration, loss, mean_error, median_error: [H] the history (errors in pixels).
        before, after: [O] reprojection errors (pixels) of a sample of kept observations.
    """
    fig = _figure(13, 4)
    ax1, ax2, ax3 = fig.subplots(1, 3)
    ax1.plot(iteration, loss, color="tab:blue")
    if np.all(loss[np.isfinite(loss)] > 0) and loss.size:
        ax1.set_yscale("log")
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("objective (normalised units)")
    ax1.set_title("BA loss curve")
    ax2.plot(iteration, mean_error, label="mean")
    ax2.plot(iteration, median_error, label="median")
    ax2.set_xlabel("iteration")
    ax2.set_ylabel("reprojection error (px)")
    ax2.set_title("reprojection error during BA")
    ax2.legend(fontsize=8)
    vals = np.concatenate([before, after])
    vals = vals[np.isfinite(vals)]
    hi = float(np.percentile(vals, 99)) if vals.size else 1.0
    bins = np.linspace(0, max(hi, 1e-6), 40)
    ax3.hist(np.clip(before, 0, hi), bins=bins, alpha=0.6, label="before")
    ax3.hist(np.clip(after, 0, hi), bins=bins, alpha=0.6, label="after")
    ax3.set_xlabel("reprojection error (px, clipped at p99)")
    ax3.set_ylabel("observations")
    ax3.set_title("error before / after")
    ax3.legend(fontsize=8)
    return _png(fig)


def topdown_plot(
    centres: np.ndarray,
    points: np.ndarray,
    colours: np.ndarray | None,
    title: str,
    subset: np.ndarray | None = None,
) -> bytes:
    """Top-down view (principal plane of the cameras) of cameras and a point sample.

    Args:
        centres: [C, 3] camera centres (world); points: [P, 3] (world, already sampled);
        colours: [P, 3] uint8 or None; subset: [C] subset id per camera (colour) or None.
    """
    fig = _figure(7, 6.5)
    ax = fig.subplots()
    centre, plane = principal_plane(centres if centres.shape[0] >= 3 else points)
    if points.size:
        uv = (points - centre) @ plane.T
        c = colours / 255.0 if colours is not None else "0.4"
        ax.scatter(uv[:, 0], uv[:, 1], s=1, c=c, linewidths=0, label=f"{len(points)} points")
    if centres.size:
        cuv = (centres - centre) @ plane.T
        ax.scatter(
            cuv[:, 0],
            cuv[:, 1],
            s=25,
            marker="^",
            c=subset if subset is not None else "red",
            cmap="tab10",
            edgecolors="black",
            linewidths=0.5,
            label=f"{len(centres)} cameras",
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("principal axis 1 (world units)")
    ax.set_ylabel("principal axis 2 (world units)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8, markerscale=3)
    return _png(fig)
