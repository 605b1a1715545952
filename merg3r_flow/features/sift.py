"""OpenCV SIFT: the fast CPU fallback (RootSIFT descriptors, 128-d, unit L2 norm)."""

from __future__ import annotations

import numpy as np

from merg3r_flow.features.base import (
    FeatureOptions,
    Features,
    keep_strongest,
    prepare,
    to_original,
)


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT: L1-normalise, square root (rows then have unit L2 norm). [K, 128] float32."""
    d = np.asarray(descriptors, np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d).astype(np.float32)


class SiftExtractor:
    """OpenCV SIFT keypoints (response as score) with RootSIFT descriptors."""

    name = "sift"
    descriptor_dim = 128

    def __init__(self, options: FeatureOptions | None = None) -> None:
        self.options = options or FeatureOptions(name="sift")

    def extract(
        self,
        image: np.ndarray,
        max_keypoints: int | None = None,
        resize_max_side: int | None = None,
    ) -> Features:
        """Features of one RGB uint8 [H, W, 3] image (see :class:`Features`)."""
        import cv2

        small, sx, sy, (w, h), k = prepare(image, self.options, max_keypoints, resize_max_side)
        gray = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
        sift = cv2.SIFT_create(nfeatures=0, contrastThreshold=0.01)
        cv_kp, desc = sift.detectAndCompute(gray, None)
        if desc is None or not cv_kp:
            return Features(
                np.zeros((0, 2), np.float32),
                np.zeros((0, 128), np.float32),
                np.zeros(0, np.float32),
                (w, h),
            )
        # OpenCV keypoint coordinates already use pixel centres at integers.
        kp = np.array([p.pt for p in cv_kp], np.float32)
        sc = np.array([p.response for p in cv_kp], np.float32)
        kp, desc, sc = keep_strongest(kp, root_sift(desc), sc, k)
        return Features(to_original(kp, sx, sy), desc, sc, (w, h))
