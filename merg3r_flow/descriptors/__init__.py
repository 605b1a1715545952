"""Global image descriptors for the ``embed`` stage: backends, registry and streaming driver."""

from merg3r_flow.descriptors.base import DescriptorBackend, cosine_similarity, l2_normalize
from merg3r_flow.descriptors.driver import compute_descriptors
from merg3r_flow.descriptors.registry import (
    BACKENDS,
    DEFAULT_BACKEND,
    backend_names,
    create_backend,
)

__all__ = [
    "BACKENDS",
    "DEFAULT_BACKEND",
    "DescriptorBackend",
    "backend_names",
    "compute_descriptors",
    "cosine_similarity",
    "create_backend",
    "l2_normalize",
]
