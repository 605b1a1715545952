"""The engine of the ``track`` stage: union-find tracks, their 3D positions and confidences,
and the registration of images align left out against them."""

from __future__ import annotations

from merg3r_flow.tracks.localise import (
    Localisation,
    LocaliseOptions,
    intrinsics_guess,
    localise_image,
)
from merg3r_flow.tracks.positions import (
    ObservedCameras,
    TrackPoints,
    lift_observations,
    locate_tracks,
    sample_colours,
)
from merg3r_flow.tracks.triangulate import (
    Triangulation,
    TriangulationOptions,
    triangulate_tracks,
)
from merg3r_flow.tracks.unionfind import TrackGraph, build_tracks, connected_components

__all__ = [
    "Localisation",
    "LocaliseOptions",
    "ObservedCameras",
    "TrackGraph",
    "TrackPoints",
    "Triangulation",
    "TriangulationOptions",
    "build_tracks",
    "connected_components",
    "intrinsics_guess",
    "lift_observations",
    "localise_image",
    "locate_tracks",
    "sample_colours",
    "triangulate_tracks",
]
