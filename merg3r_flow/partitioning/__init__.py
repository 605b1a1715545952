"""Partitioning: the pseudo-video split into overlapping subsets (the ``partition`` stage)."""

from merg3r_flow.partitioning.layout import window_layout
from merg3r_flow.partitioning.partition import (
    PartitionOptions,
    group_sequences,
    partition_sequence,
)
from merg3r_flow.partitioning.types import Partition, Subset, SubsetEntry

__all__ = [
    "Partition",
    "PartitionOptions",
    "Subset",
    "SubsetEntry",
    "group_sequences",
    "partition_sequence",
    "window_layout",
]
