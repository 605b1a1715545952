"""Artifact contracts of the stages (tables and Zarr groups). ``ALL`` lists them."""

from __future__ import annotations

from merg3r_flow.schemas.base import ArtifactSchema

ALL: list[type[ArtifactSchema]] = []
