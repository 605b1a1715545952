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
#: 4,096 ALIKED keypoints at 1,024 px; COLMAP's own 8,192 SIFT features at the 1,600 px that
#: the colmap backend gave COLMAP before features were shared (COLMAP keeps the larger-scale
#: SIFT features when it must drop some, so fewer would drop the most precise ones)
EXTRACTOR_DEFAULTS: dict[str, tuple[int, int]] = {
    "aliked": (4096, 1024),
    "disk": (4096, 1024),
    "sift": (8192, 1600),
    "superpoint": (4096, 1024),
}


def make_extractor(options: FeatureOptions | None = None) -> FeatureExtractor:
    """Build (and load, once) the extractor named by ``options.name``."""
    options = options or FeatureOptions()
    if options.name not in EXTRACTORS:
        names = ", ".join(EXTRACTORS)
        raise ConfigError(f"features.name={options.name!r} is unknown; choose one of {names}")
    return EXTRACTORS[options.name](options)
