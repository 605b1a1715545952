"""The engine of the ``bundle-adjust`` stage: the paper's confidence-weighted global bundle
adjustment (Adam, power-0.5 loss, cosine schedule) and pycolmap's Levenberg-Marquardt on the
same problem.

:func:`bundle_adjust` takes a :class:`BAProblem` (cameras, intrinsics, track points and their
observations) and :class:`BAOptions`, optionally :class:`KnownIntrinsics`
(:func:`intrinsics_from_colmap`, :func:`intrinsics_from_exif`), and returns a :class:`BAResult`.
Modules: ``problem`` (data), ``projection`` (camera model), ``losses``, ``params`` (the
normalised parameterisation), ``adam`` and ``ceres`` (solvers), ``solve`` (selection,
re-anchoring), ``priors`` (known intrinsics), ``synthetic`` (test problems).
"""

from __future__ import annotations

from merg3r_flow.bundle.options import BAOptions
from merg3r_flow.bundle.priors import intrinsics_from_colmap, intrinsics_from_exif
from merg3r_flow.bundle.problem import BAProblem, CameraState, KnownIntrinsics, Normalisation
from merg3r_flow.bundle.projection import error_stats, reprojection_errors
from merg3r_flow.bundle.solve import BAResult, bundle_adjust, initial_state

__all__ = [
    "BAOptions",
    "BAProblem",
    "BAResult",
    "CameraState",
    "KnownIntrinsics",
    "Normalisation",
    "bundle_adjust",
    "error_stats",
    "initial_state",
    "intrinsics_from_colmap",
    "intrinsics_from_exif",
    "reprojection_errors",
]
