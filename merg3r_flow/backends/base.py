"""The contract between ``infer-subset`` and its geometry backends.

A backend reconstructs one subset of images independently, in its own arbitrary frame and
scale, and returns a :class:`SubsetPrediction`:

- ``cam_from_world`` [T, 3, 4]: world-to-camera in the subset's own frame, OpenCV axes.
- ``K`` [T, 3, 3]: intrinsics in pixels of the *prediction* image (h x w), OpenCV pixel centres.
- ``pred_from_orig`` [T, 2, 3]: the exact affine map from original-image pixel coordinates to
  prediction pixel coordinates (OpenCV centres): ``[x_p, y_p] = A @ [x_o, y_o, 1]``. A resize by
  (sx, sy) then a crop of (cx0, cy0) pixels (or a pad, negative) is
  ``[[sx, 0, (sx - 1) / 2 - cx0], [0, sy, (sy - 1) / 2 - cy0]]`` (see :func:`resize_crop_affine`).
  The intrinsics at original resolution are ``inv(A3) @ K`` (:func:`intrinsics_to_original`).
- ``depth`` [T, h, w] float32 z-depth in the subset's units; 0 where there is no estimate.
- ``confidence`` [T, h, w] float32 >= 0; 0 exactly where there is no estimate; larger is more
  confident; comparable within a subset (not across subsets: ``align`` normalises).
- ``registered`` [T] bool: False for frames the backend could not place (their pose, depth and
  confidence are then meaningless and must be ignored; depth and confidence are 0).

Backends load their own images (from ``SubsetInput.paths``) at the resolution they need, so
memory depends on the subset size and resolution only, never on the collection size.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class SubsetInput:
    """The images of one subset.

    Attributes:
        subset_id: the subset's id in ``partition/subsets.parquet``.
        image_ids: [T] catalogue image ids, in subset order.
        paths: T image files (absolute).
        sizes: [T, 2] int original (width, height) after EXIF orientation.
        names: T catalogue relative paths (for backends that key ground truth by name).
        dataset_root: the folder the images live in (its parent may hold ground truth).
        descriptors: optional [T, D] float32 unit-L2 global descriptors of ``embed``, in subset
            order (backends that choose image pairs by similarity read them).
        scratch_dir: a folder for the backend's temporary files (image copies, databases),
            inside the workspace; ``infer-subset`` removes it afterwards, and a rerun sweeps
            what a killed run left (None: the system's temporary folder).
        features_path: ``embed/features.zarr``, the local features extracted once for every
            stage (backends that reconstruct from local features import them from there).
        report: receives one-line progress messages of long steps (None: silent).
    """

    subset_id: int
    image_ids: np.ndarray
    paths: tuple[Path, ...]
    sizes: np.ndarray
    names: tuple[str, ...]
    dataset_root: Path
    descriptors: np.ndarray | None = field(default=None, compare=False)
    scratch_dir: Path | None = None
    features_path: Path | None = None
    report: Callable[[str], None] | None = field(default=None, compare=False)

    def say(self, message: str) -> None:
        """Pass a progress message to ``report`` (if any)."""
        if self.report is not None:
            self.report(message)

    def __len__(self) -> int:
        return len(self.paths)


@dataclass(frozen=True)
class SubsetMatches:
    """The image pairs a backend matched and verified itself on embed's local features, so that
    ``match`` need not match them again.

    Attributes:
        pairs: [P, 2] int64 subset positions (i < j) of every pair it matched.
        matches: per pair, [M, 2] int32 verified inlier keypoint ids (of image i, of image j)
            into ``embed/features.zarr``; M = 0 when the pair failed verification.
    """

    pairs: np.ndarray
    matches: list[np.ndarray]


@dataclass
class SubsetPrediction:
    """A backend's reconstruction of one subset (see the module docstring for conventions)."""

    cam_from_world: np.ndarray
    K: np.ndarray
    pred_from_orig: np.ndarray
    depth: np.ndarray
    confidence: np.ndarray
    registered: np.ndarray
    model: str
    version: str
    weights_hash: str = ""
    info: dict[str, float | int | str] = field(default_factory=dict)
    matches: SubsetMatches | None = None

    def validate(self, t: int) -> None:
        """Check shapes, dtypes and the no-estimate conventions for a subset of ``t`` frames."""
        h, w = self.depth.shape[1:] if self.depth.ndim == 3 else (0, 0)
        expected = {
            "cam_from_world": (t, 3, 4),
            "K": (t, 3, 3),
            "pred_from_orig": (t, 2, 3),
            "depth": (t, h, w),
            "confidence": (t, h, w),
            "registered": (t,),
        }
        for key, shape in expected.items():
            value = getattr(self, key)
            if value.shape != shape:
                raise ValueError(f"{self.model}: {key} has shape {value.shape}, expected {shape}")
        reg = self.registered.astype(bool)
        for key in ("cam_from_world", "K", "pred_from_orig"):
            if not np.all(np.isfinite(getattr(self, key)[reg])):
                raise ValueError(f"{self.model}: {key} of a registered frame is not finite")
        if not (np.all(np.isfinite(self.depth)) and np.all(np.isfinite(self.confidence))):
            raise ValueError(f"{self.model}: depth or confidence holds NaN or infinity")
        if np.any(self.confidence < 0):
            raise ValueError(f"{self.model}: negative confidence")


@runtime_checkable
class GeometryBackend(Protocol):
    """What every backend provides: a name and ``predict``."""

    name: str

    def predict(self, subset: SubsetInput, device: str | None = None) -> SubsetPrediction:
        """Reconstruct one subset."""
        ...


def resize_crop_affine(
    sx: float, sy: float, crop_x: float = 0.0, crop_y: float = 0.0
) -> np.ndarray:
    """[2, 3] ``pred_from_orig`` of a resize by (sx, sy) followed by a crop of (crop_x, crop_y)
    pixels from the left/top of the resized image (negative for padding), OpenCV centres."""
    return np.array([[sx, 0.0, (sx - 1.0) / 2.0 - crop_x], [0.0, sy, (sy - 1.0) / 2.0 - crop_y]])


def affine3(pred_from_orig: np.ndarray) -> np.ndarray:
    """[..., 3, 3] homogeneous form of [..., 2, 3] affine maps."""
    a = np.asarray(pred_from_orig, np.float64)
    bottom = np.zeros((*a.shape[:-2], 1, 3))
    bottom[..., 0, 2] = 1.0
    return np.concatenate([a, bottom], axis=-2)


def intrinsics_to_original(K_pred: np.ndarray, pred_from_orig: np.ndarray) -> np.ndarray:
    """[..., 3, 3] intrinsics in original-image pixels: ``inv(A3) @ K_pred``."""
    return np.linalg.inv(affine3(pred_from_orig)) @ np.asarray(K_pred, np.float64)


def empty_prediction(t: int, h: int, w: int, model: str, version: str) -> SubsetPrediction:
    """A prediction with every frame unregistered (pose/intrinsics NaN, no depth)."""
    return SubsetPrediction(
        cam_from_world=np.full((t, 3, 4), np.nan),
        K=np.full((t, 3, 3), np.nan),
        pred_from_orig=np.full((t, 2, 3), np.nan),
        depth=np.zeros((t, h, w), np.float32),
        confidence=np.zeros((t, h, w), np.float32),
        registered=np.zeros(t, bool),
        model=model,
        version=version,
    )
