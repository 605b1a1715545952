"""The common result type of every partitioning strategy."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


class SubsetEntry(NamedTuple):
    """One image of a subset: its position in the subset, its image index, and whether it is
    shared with the previous or the next subset."""

    position: int
    image: int
    is_overlap: bool


@dataclass(frozen=True)
class Subset:
    """An ordered subset of images (ordered by pseudo-video position)."""

    entries: tuple[SubsetEntry, ...]

    @property
    def images(self) -> np.ndarray:
        """[m] int64 image indices in subset order."""
        return np.array([e.image for e in self.entries], np.int64)

    @property
    def is_overlap(self) -> np.ndarray:
        """[m] bool overlap flags."""
        return np.array([e.is_overlap for e in self.entries], bool)

    def __len__(self) -> int:
        return len(self.entries)


@dataclass(frozen=True)
class Partition:
    """Overlapping subsets of the kept images.

    Attributes:
        subsets: the subsets; subset s and s + 1 of one group share ``overlap`` images where
            the group's size allows; subsets of different groups share none.
        strategy: ``"interleave"``, ``"sliding"`` or ``"graph"``.
        refined: whether refined interleaving was used (for any group).
        subset_size / overlap: the T and O the partition was built with.
        n_images: number of images partitioned.
        groups: the group of each subset (non-decreasing; all 0 when nothing was split off).
    """

    subsets: tuple[Subset, ...]
    strategy: str
    refined: bool
    subset_size: int
    overlap: int
    n_images: int
    groups: tuple[int, ...]

    def records(self) -> list[dict[str, int | bool]]:
        """Flat rows ``{subset, position, image, is_overlap, group}`` (one per entry, for
        Parquet)."""
        return [
            {
                "subset": s,
                "position": e.position,
                "image": e.image,
                "is_overlap": e.is_overlap,
                "group": self.groups[s],
            }
            for s, sub in enumerate(self.subsets)
            for e in sub.entries
        ]


def make_partition(
    members: list[np.ndarray],
    path: np.ndarray,
    strategy: str,
    refined: bool,
    subset_size: int,
    overlap: int,
    groups: list[int] | None = None,
) -> Partition:
    """Build a Partition from member image lists: entries are ordered by path position and
    ``is_overlap`` marks images that also belong to the previous or the next subset.
    ``groups``: the group of each member list (default: all 0)."""
    rank = {int(v): i for i, v in enumerate(np.asarray(path).tolist())}
    sets = [set(np.asarray(m).tolist()) for m in members]
    subsets = []
    for s, _m in enumerate(members):
        shared = set()
        if s > 0:
            shared |= sets[s] & sets[s - 1]
        if s + 1 < len(members):
            shared |= sets[s] & sets[s + 1]
        ordered = sorted(sets[s], key=rank.__getitem__)
        subsets.append(Subset(tuple(SubsetEntry(p, v, v in shared) for p, v in enumerate(ordered))))
    return Partition(
        subsets=tuple(subsets),
        strategy=strategy,
        refined=refined,
        subset_size=subset_size,
        overlap=overlap,
        n_images=len(rank),
        groups=tuple(int(g) for g in groups) if groups is not None else (0,) * len(subsets),
    )
