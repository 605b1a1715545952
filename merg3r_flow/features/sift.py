"""SIFT: COLMAP's own extractor (through pycolmap), the CPU default.

:meth:`SiftExtractor.extract` does one decoded image. COLMAP's ``Sift`` class holds the GIL,
so one process extracts one image at a time; ``embed`` spreads the images over one process per
CPU. Reading them back from COLMAP's own multi-threaded ``extract_features`` was tried: as fast,
but those features registered far fewer images of a small synthetic room than the same
extractor image by image, for a reason not found yet.

COLMAP's SIFT rather than OpenCV's: on a synthetic room the subsets it gives the colmap backend
reconstruct as well as COLMAP's own pipeline, clearly better than with OpenCV's SIFT, though
it is slower per image. Timings and accuracies: see BENCHMARKS.md, Local features.

Descriptors are COLMAP's (L1-normalised, square-rooted: RootSIFT, unit L2 norm, 128-d float);
keypoints are shifted from COLMAP's pixel convention (centre of the top-left pixel at
(0.5, 0.5)) to ours (OpenCV: (0, 0)); the score is the keypoint scale (COLMAP keeps the
larger-scale features when it has to drop some). The image is converted to grey with COLMAP's
luminance weights.
"""

from __future__ import annotations

import warnings

import numpy as np

from merg3r_flow.features.base import (
    FeatureOptions,
    Features,
    check_image,
    downscale,
    to_original,
)
from merg3r_flow.geometry.cameras import opencv_from_colmap_pixels

#: Rec. 601 luminance, what COLMAP's Bitmap uses to make a grey image
LUMINANCE = np.array([0.299, 0.587, 0.114], np.float32)


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT: L1-normalise, square root (rows then have unit L2 norm). [K, 128] float32."""
    d = np.asarray(descriptors, np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d).astype(np.float32)


def grey(image: np.ndarray) -> np.ndarray:
    """[H, W] uint8 luminance of an RGB uint8 [H, W, 3] image."""
    return np.ascontiguousarray(
        np.clip(np.round(image.astype(np.float32) @ LUMINANCE), 0, 255).astype(np.uint8)
    )


class SiftExtractor:
    """COLMAP SIFT keypoints (scale as score) with its RootSIFT descriptors (the pycolmap
    extractor is created on first use, and again only for another keypoint budget)."""

    name = "sift"
    descriptor_dim = 128
    device = "cpu"
    #: one thread per image, holding the GIL: several images go faster in several processes
    parallel_processes = True

    def __init__(self, options: FeatureOptions | None = None) -> None:
        import pycolmap  # noqa: F401  # here, in the main thread: see cli.app's finder

        self.options = options or FeatureOptions(name="sift")
        self._cached: tuple[int, object] | None = None

    def _sift(self, max_keypoints: int) -> object:
        if self._cached is not None and self._cached[0] == max_keypoints:
            return self._cached[1]
        import pycolmap

        options = pycolmap.FeatureExtractionOptions()
        options.num_threads = 1
        options.max_image_size = 1 << 16  # the image is already at its extraction size
        options.sift.max_num_features = int(max_keypoints)
        level = pycolmap.logging.minloglevel
        pycolmap.logging.minloglevel = 2  # not its "Creating SIFT CPU feature extractor"
        try:
            with warnings.catch_warnings():  # pycolmap.Sift: numpy in and out, kept for now
                warnings.simplefilter("ignore", DeprecationWarning)
                sift = pycolmap.Sift(options, device=pycolmap.Device.cpu)
        finally:
            pycolmap.logging.minloglevel = level
        self._cached = (max_keypoints, sift)
        return sift

    def extract(
        self,
        image: np.ndarray,
        max_keypoints: int | None = None,
        resize_max_side: int | None = None,
    ) -> Features:
        """Features of one RGB uint8 [H, W, 3] image (see :class:`Features`)."""
        image = check_image(image)
        h, w = image.shape[:2]
        k = max_keypoints or self.options.max_keypoints
        small, sx, sy = downscale(image, resize_max_side or self.options.resize_max_side)
        keypoints, descriptors = self._sift(k).extract(grey(small))  # type: ignore[attr-defined]
        keypoints = np.asarray(keypoints, np.float32).reshape(-1, 4)
        kp = opencv_from_colmap_pixels(keypoints[:, :2])
        return Features(
            to_original(kp, sx, sy),
            np.asarray(descriptors, np.float32).reshape(-1, 128),
            keypoints[:, 2].copy(),
            (w, h),
        )
