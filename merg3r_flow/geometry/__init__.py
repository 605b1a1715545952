"""Geometry: pure functions grouped by topic (cameras, rotations, similarity transforms)."""
