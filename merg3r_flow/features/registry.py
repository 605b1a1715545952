"""The registry of local-feature extractors: one explicit dict, name -> class."""

from __future__ import annotations

from merg3r_flow.errors import ConfigError
from merg3r_flow.features.base import FeatureExtractor, FeatureOptions
from merg3r_flow.features.neural import AlikedExtractor, DiskExtractor
from merg3r_flow.features.sift import SiftExtractor
from merg3r_flow.features.superpoint import SuperPointExtractor

#: every extractor; ``aliked`` is the default (paper: up to 4,096 keypoints).
EXTRACTORS: dict[str, type] = {
    "aliked": AlikedExtractor,
    "disk": DiskExtractor,
    "sift": SiftExtractor,
    "superpoint": SuperPointExtractor,
}

DEFAULT_EXTRACTOR = "aliked"

#: per extractor, (keypoints kept, extraction longest side in px) when not given: the paper's
#: 4,096 ALIKED keypoints at 1,024 px; 2,048 SIFT keypoints (COLMAP's count: before a keypoint's
#: second orientation, so about 3,200 features on a 640x480 photo) at the 1,600 px that the
#: colmap backend gave COLMAP before features were shared. COLMAP's own 8,192 leaves a 640x480
#: photo at about 6,400 features: twice the matching time inside each subset at the same AUC@30
#: on the five scenes of BENCHMARKS.md's "SIFT keypoint budget" (COLMAP keeps the larger-scale
#: features when it must drop some)
EXTRACTOR_DEFAULTS: dict[str, tuple[int, int]] = {
    "aliked": (4096, 1024),
    "disk": (4096, 1024),
    "sift": (2048, 1600),
    "superpoint": (4096, 1024),
}


def make_extractor(options: FeatureOptions | None = None) -> FeatureExtractor:
    """Build (and load, once) the extractor named by ``options.name``."""
    options = options or FeatureOptions()
    if options.name not in EXTRACTORS:
        names = ", ".join(EXTRACTORS)
        raise ConfigError(f"features.name={options.name!r} is unknown; choose one of {names}")
    return EXTRACTORS[options.name](options)
