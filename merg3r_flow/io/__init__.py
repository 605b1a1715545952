"""Readers and writers of external formats: COLMAP models, PLY point clouds, NeRF
``transforms.json`` files, and reference-camera datasets."""
