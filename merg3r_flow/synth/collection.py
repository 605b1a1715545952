"""Per-frame cameras and looks of a synthetic *internet* collection.

A ``video`` collection has one camera for every frame (the options' size and field of view).
An ``internet`` collection imitates photos of one landmark taken by many people: every frame
gets its own image size (longest side 60-100% of the options' longest side, aspect ratio one of
4:3, 3:2, 16:9, 1:1 and their portrait forms), its own field of view (40-75 degrees
horizontally on the longer side), one of six "camera models" (four write EXIF with the
35 mm-equivalent focal length, two write none), an exposure, gamma and white-balance change,
and with probability 1/2 one to three flat-coloured occluders (people, signs) covering up to
15% of the image. The scene geometry, and so the ground truth, is unaffected by the looks;
occluders do not change the depth maps (a pixel under an occluder keeps the scene's depth).

Everything is drawn from its own seeded stream: the same options give the same collection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: (width, height) aspect ratios drawn for internet frames.
ASPECTS: tuple[tuple[int, int], ...] = ((4, 3), (3, 2), (16, 9), (1, 1), (3, 4), (2, 3), (9, 16))
#: (make, model, writes EXIF focal length) of the camera models drawn for internet frames.
CAMERAS: tuple[tuple[str, str, bool], ...] = (
    ("Canon", "EOS 5D", True),
    ("Nikon", "D750", True),
    ("Apple", "iPhone 12", True),
    ("Samsung", "SM-G991B", True),
    ("Sony", "ILCE-7M3", False),
    ("Unknown", "Scanner", False),
)
DIAGONAL_35MM = math.hypot(36.0, 24.0)


@dataclass(frozen=True)
class FrameLook:
    """One frame's camera and appearance.

    Attributes:
        width, height: image size in pixels.
        K: [3, 3] intrinsics (OpenCV pixel centres; fx = fy, principal point at the centre).
        camera: index into :data:`CAMERAS` (-1 for a video frame: no EXIF).
        gain: exposure multiplier; gamma: tone curve exponent; white: [3] per-channel gains.
        occluders: (cx, cy, rx, ry, r, g, b) ellipses in pixels and 0-255 colours.
    """

    width: int
    height: int
    K: np.ndarray
    camera: int = -1
    gain: float = 1.0
    gamma: float = 1.0
    white: tuple[float, float, float] = (1.0, 1.0, 1.0)
    occluders: tuple[tuple[float, ...], ...] = ()

    @property
    def focal_35mm(self) -> float | None:
        """The EXIF FocalLengthIn35mmFilm of the frame (mm), or None when its camera writes no
        EXIF focal length."""
        if self.camera < 0 or not CAMERAS[self.camera][2]:
            return None
        return float(self.K[0, 0]) * DIAGONAL_35MM / math.hypot(self.width, self.height)


def pinhole(width: int, height: int, fov_deg: float) -> np.ndarray:
    """[3, 3] K of a ``width`` x ``height`` image with horizontal field of view ``fov_deg``
    (fx = fy, principal point at the centre, OpenCV pixel centres)."""
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def frame_looks(
    collection: str, n: int, width: int, height: int, fov_deg: float, rng: np.random.Generator
) -> list[FrameLook]:
    """The looks of ``n`` frames (see the module docstring); ``video``: all identical."""
    if collection == "video":
        return [FrameLook(width, height, pinhole(width, height, fov_deg))] * n
    if collection != "internet":
        raise ValueError(f"unknown collection {collection!r}")
    longest = max(width, height)
    looks = []
    for _ in range(n):
        aw, ah = ASPECTS[int(rng.integers(len(ASPECTS)))]
        side = longest * rng.uniform(0.6, 1.0)
        if aw >= ah:
            w, h = side, side * ah / aw
        else:
            w, h = side * aw / ah, side
        w, h = max(16, 2 * round(w / 2)), max(16, 2 * round(h / 2))
        fov_long = rng.uniform(40.0, 75.0)
        f = (max(w, h) / 2.0) / math.tan(math.radians(fov_long) / 2.0)
        K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        occluders = []
        if rng.random() < 0.5:
            for _k in range(int(rng.integers(1, 4))):
                area = rng.uniform(0.01, 0.05) * w * h  # up to 3 x 5% = 15%
                ratio = rng.uniform(0.3, 1.0)
                rx = math.sqrt(area / math.pi / ratio)
                occluders.append((
                    float(rng.uniform(0, w)), float(rng.uniform(0, h)), rx, rx * ratio,
                    *(float(v) for v in rng.integers(0, 256, 3)),
                ))  # fmt: skip
        looks.append(
            FrameLook(
                width=int(w), height=int(h), K=K, camera=int(rng.integers(len(CAMERAS))),
                gain=float(rng.uniform(0.6, 1.4)), gamma=float(rng.uniform(0.8, 1.25)),
                white=tuple(float(v) for v in rng.uniform(0.9, 1.1, 3)),  # type: ignore[arg-type]
                occluders=tuple(occluders),
            )
        )  # fmt: skip
    return looks


def apply_look(rgb: np.ndarray, look: FrameLook) -> np.ndarray:
    """[H, W, 3] uint8 ``rgb`` after the look's exposure, tone, white balance and occluders."""
    if look.gain == 1.0 and look.gamma == 1.0 and look.white == (1.0, 1.0, 1.0):
        out = rgb.copy()
    else:
        x = rgb.astype(np.float32) / 255.0
        x = np.clip(x * look.gain * np.asarray(look.white, np.float32), 0.0, 1.0) ** look.gamma
        out = np.round(x * 255.0).astype(np.uint8)
    if look.occluders:
        h, w = out.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w]
        for cx, cy, rx, ry, r, g, b in look.occluders:
            inside = ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 <= 1.0
            out[inside] = (int(r), int(g), int(b))
    return out


def exif_bytes(look: FrameLook) -> bytes | None:
    """The EXIF block (Make, Model, FocalLengthIn35mmFilm) of a frame, or None (video frames and
    cameras that write none)."""
    if look.camera < 0:
        return None
    from PIL import Image

    make, model, _writes = CAMERAS[look.camera]
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = make, model
    f35 = look.focal_35mm
    if f35 is not None:
        exif.get_ifd(0x8769)[0xA405] = max(1, round(f35))
    return exif.tobytes()
