"""merg3r-flow: divide-and-conquer reconstruction of cameras and geometry (after MERG3R)."""

__version__ = "0.1.0"
