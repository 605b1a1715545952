"""Plain sliding-window partition (VGGT-Long style ablation baseline).

Subset s is window s of the path itself under the balanced window layout of :mod:`.layout`:
consecutive stretches of the pseudo-video, consecutive subsets sharing exactly O images (the
last O of one are the first O of the next). N <= T gives one subset.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.partitioning.layout import windows


def sliding_members(path: np.ndarray, subset_size: int, overlap: int) -> list[np.ndarray]:
    """Member images of each sliding-window subset."""
    return [w.copy() for w in windows(np.asarray(path, np.int64), subset_size, overlap)]
