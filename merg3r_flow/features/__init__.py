"""Local features (keypoints + descriptors) for the ``match`` stage.

``make_extractor(FeatureOptions(name="aliked"))`` loads a model once; its
``extract(image, max_keypoints, resize_max_side)`` returns :class:`Features` with keypoints in
original-image pixels (OpenCV centres).
"""

from __future__ import annotations

from merg3r_flow.features.base import FeatureExtractor, FeatureOptions, Features
from merg3r_flow.features.registry import DEFAULT_EXTRACTOR, EXTRACTORS, make_extractor

__all__ = [
    "DEFAULT_EXTRACTOR",
    "EXTRACTORS",
    "FeatureExtractor",
    "FeatureOptions",
    "Features",
    "make_extractor",
]
