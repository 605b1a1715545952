"""Multi-view stereo on the CPU for the classical backend: dense depth and confidence of each
registered frame of a subset from its images and sparse model (no neural model, no CUDA).

Layers: :mod:`~merg3r_flow.mvs.views` (source views from the sparse points),
:mod:`~merg3r_flow.mvs.plane_sweep` (per-frame plane sweep with NCC, torch),
:mod:`~merg3r_flow.mvs.consistency` (round-trip geometric check) and
:mod:`~merg3r_flow.mvs.subset` (the subset driver the ``colmap`` backend calls, and its
options).
"""
