"""Robust image loading: any supported file -> RGB uint8 ``[H, W, 3]``, EXIF orientation applied.

Supported files: JPEG, PNG, TIFF, WebP and BMP (extensions matched case-insensitively).
Pixel conventions:
- Returned arrays are ``[H, W, 3]`` uint8 RGB, rows top to bottom, *after* EXIF orientation,
  i.e. the image as a viewer displays it. Widths and heights reported by :func:`probe_image`
  are also after orientation.
- 16-bit (and 32-bit integer) samples are scaled to 8 bits by ``v * 255 / 65535``, rounded.
- Gray images are expanded to three equal channels.
- Alpha (RGBA, LA, palette transparency) is composited over a stated background colour.

Pillow decodes; OpenCV is used only for 16-bit colour files, which Pillow cannot hold.
The decompression-bomb guard is our own (``max_pixels``), checked on the header before decoding;
Pillow's own (``Image.MAX_IMAGE_PIXELS``, an error above about 179 MP) is off while our functions
open and decode, so ``max_pixels`` alone decides, above or below Pillow's limit.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageFile, UnidentifiedImageError

from merg3r_flow.errors import InputError

IMAGE_EXTENSIONS: frozenset[str] = frozenset(
    {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp", ".bmp"}
)
"""Lower-case file extensions of the supported image files."""

DEFAULT_MAX_PIXELS: int = 250_000_000
"""Default decompression-bomb limit (pixels per image, ``embed.max_pixels``); it replaces
Pillow's own (an error above about 179 MP)."""

_ORIENTATION_TAG = 0x0112


@dataclass(frozen=True)
class ImageInfo:
    """Header facts of an image file, without decoding its pixels.

    Attributes:
        width: width in pixels after EXIF orientation.
        height: height in pixels after EXIF orientation.
        channels: channels stored in the file (1 gray, 2 gray+alpha, 3 colour, 4 colour+alpha).
        bit_depth: bits per sample stored in the file (1, 8, 16 or 32).
        orientation: EXIF orientation tag, 1..8 (1 when absent or invalid).
        format: Pillow's format name ("JPEG", "PNG", ...).
    """

    width: int
    height: int
    channels: int
    bit_depth: int
    orientation: int
    format: str


def is_image_path(path: Path | str) -> bool:
    """True when the file name has a supported image extension (case-insensitive)."""
    return Path(path).suffix.lower() in IMAGE_EXTENSIONS


# ---------------------------------------------------------------------------------------------
# Header probe
# ---------------------------------------------------------------------------------------------

_MODE_CHANNELS = {
    "1": 1,
    "L": 1,
    "P": 3,
    "I": 1,
    "F": 1,
    "LA": 2,
    "La": 2,
    "PA": 4,
    "RGB": 3,
    "YCbCr": 3,
    "LAB": 3,
    "HSV": 3,
    "CMYK": 4,
    "RGBA": 4,
    "RGBa": 4,
    "RGBX": 3,
}


def _mode_channels(im: Image.Image) -> int:
    mode = im.mode
    if mode.startswith("I;16"):
        return 1
    if mode == "P" and "transparency" in im.info:
        return 4
    return _MODE_CHANNELS.get(mode, len(im.getbands()))


def _bit_depth(im: Image.Image) -> int:
    """Bits per stored sample, read from the file header where Pillow's mode hides it."""
    mode = im.mode
    if mode == "1":
        return 1
    if mode.startswith("I;16"):
        return 16
    if mode in ("I", "F"):
        return 32
    if im.format == "PNG":
        # Pillow reduces 16-bit colour PNGs to 8-bit modes; the IHDR chunk keeps the truth.
        depth = _png_bit_depth(im)
        if depth is not None:
            return max(depth, 8) if mode not in ("1", "P") else 8
    if im.format == "TIFF":
        bits = im.tag_v2.get(258) if hasattr(im, "tag_v2") else None
        if bits:
            b = bits[0] if isinstance(bits, tuple) else bits
            return int(b)
    return 8


def _png_bit_depth(im: Image.Image) -> int | None:
    fp = getattr(im, "fp", None)
    name = getattr(im, "filename", None)
    try:
        if name:
            with open(name, "rb") as f:
                head = f.read(26)
        elif fp is not None:
            pos = fp.tell()
            fp.seek(0)
            head = fp.read(26)
            fp.seek(pos)
        else:
            return None
    except OSError:
        return None
    if len(head) >= 25 and head[12:16] == b"IHDR":
        return int(head[24])
    return None


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_exif_chunk(path: str | Path) -> bytes | None:
    """The payload of a PNG file's eXIf chunk, wherever it lies (None: none), read from the
    chunk headers: no pixel data is inflated."""
    with open(path, "rb") as f:
        if f.read(8) != _PNG_SIGNATURE:
            return None
        while len(head := f.read(8)) == 8:
            length, kind = int.from_bytes(head[:4], "big"), head[4:]
            if kind == b"eXIf":
                data = f.read(length)
                return data if len(data) == length else None
            if kind == b"IEND":
                return None
            f.seek(length + 4, 1)  # the data and its CRC
    return None


def _exif(im: Image.Image) -> Image.Exif:
    """The EXIF block of an opened image, without decoding its pixels.

    Pillow's ``getexif`` decodes a whole PNG whose header holds no eXIf chunk, to find one
    written after the pixels (a 640x480 PNG: about 14 ms, several times per image in a run);
    here the chunk list is walked instead and the generic reader used.
    """
    if im.format == "PNG" and "exif" not in im.info and getattr(im, "filename", None):
        data = _png_exif_chunk(im.filename)  # type: ignore[arg-type]
        if data is not None:
            im.info["exif"] = data
        return Image.Image.getexif(im)
    return im.getexif()


def _orientation(im: Image.Image) -> int:
    try:
        value = _exif(im).get(_ORIENTATION_TAG, 1)
    except Exception:  # a malformed EXIF block must not make the image unreadable
        return 1
    try:
        value = int(value)
    except (TypeError, ValueError):
        return 1
    return value if 1 <= value <= 8 else 1


@contextlib.contextmanager
def _our_pixel_limit() -> Iterator[None]:
    """Pillow's decompression-bomb check off (ours applies) while opening and decoding."""
    saved = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None
    try:
        yield
    finally:
        Image.MAX_IMAGE_PIXELS = saved


def _open(path: Path, max_pixels: int | None) -> Image.Image:
    """Open lazily (header only) and apply our decompression-bomb limit (None: no limit)."""
    path = Path(path)
    try:
        with warnings.catch_warnings(), _our_pixel_limit():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(path)
    except Image.DecompressionBombError as exc:
        raise InputError(
            f"{path}: image is too large to open safely ({exc}); downscale it first"
        ) from exc
    except UnidentifiedImageError as exc:
        raise InputError(f"{path}: not a readable image (unknown or corrupt format)") from exc
    except FileNotFoundError as exc:
        raise InputError(f"{path}: file not found") from exc
    except OSError as exc:
        raise InputError(f"{path}: cannot read image ({exc})") from exc
    w, h = im.size
    if max_pixels is not None and w * h > max_pixels:
        im.close()
        raise InputError(
            f"{path}: {w}x{h} = {w * h} pixels exceeds the limit of {max_pixels} "
            "(decompression-bomb guard); downscale the image or raise max_pixels"
        )
    if w <= 0 or h <= 0:
        im.close()
        raise InputError(f"{path}: image has an empty size {w}x{h}")
    return im


def probe_image(path: Path | str, max_pixels: int = DEFAULT_MAX_PIXELS) -> ImageInfo:
    """Read size, channels, bit depth and orientation from the header, without decoding.

    Raises:
        InputError: the file is missing, not an image, or over ``max_pixels``.
    """
    im = _open(Path(path), max_pixels)
    with im:
        w, h = im.size
        orientation = _orientation(im)
        if orientation >= 5:
            w, h = h, w
        return ImageInfo(
            width=int(w),
            height=int(h),
            channels=_mode_channels(im),
            bit_depth=_bit_depth(im),
            orientation=orientation,
            format=str(im.format),
        )


# ---------------------------------------------------------------------------------------------
# Decoding
# ---------------------------------------------------------------------------------------------


def apply_orientation(image: np.ndarray, orientation: int) -> np.ndarray:
    """Turn stored pixels ``[H, W, ...]`` into displayed pixels for an EXIF orientation 1..8.

    Same result as Pillow's ``ImageOps.exif_transpose``. Returns a contiguous array.
    """
    a = image
    if orientation == 2:
        a = a[:, ::-1]
    elif orientation == 3:
        a = a[::-1, ::-1]
    elif orientation == 4:
        a = a[::-1]
    elif orientation == 5:
        a = np.swapaxes(a, 0, 1)
    elif orientation == 6:
        a = np.rot90(a, k=-1)
    elif orientation == 7:
        a = np.swapaxes(a[::-1, ::-1], 0, 1)
    elif orientation == 8:
        a = np.rot90(a, k=1)
    return np.ascontiguousarray(a)


def _composite(rgb: np.ndarray, alpha: np.ndarray, background: tuple[int, int, int]) -> np.ndarray:
    """Alpha-composite float RGB [H, W, 3] in 0..255 over a colour; alpha [H, W] in 0..1."""
    bg = np.asarray(background, np.float32).reshape(1, 1, 3)
    a = alpha[..., None].astype(np.float32)
    return rgb * a + bg * (1.0 - a)


def _to_uint8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def _pil_to_rgb(im: Image.Image, background: tuple[int, int, int]) -> np.ndarray:
    """Decoded Pillow image (stored orientation) -> RGB uint8 [H, W, 3]."""
    mode = im.mode
    if mode.startswith("I;16") or mode == "I":
        a = np.asarray(im).astype(np.float64)
        if mode == "I" and a.max(initial=0) > 65535:
            a = a / 2**32 * 255.0  # a genuine 32-bit sample range
        else:
            a = a * (255.0 / 65535.0)
        g = _to_uint8(a)
        return np.repeat(g[..., None], 3, axis=2)
    if mode == "F":
        a = np.asarray(im).astype(np.float64)
        scale = 255.0 if a.max(initial=0) <= 1.0 else 1.0
        g = _to_uint8(a * scale)
        return np.repeat(g[..., None], 3, axis=2)
    has_alpha = mode in ("RGBA", "LA", "PA", "RGBa", "La") or (
        mode == "P" and "transparency" in im.info
    )
    if has_alpha:
        rgba = np.asarray(im.convert("RGBA")).astype(np.float32)
        return _to_uint8(_composite(rgba[..., :3], rgba[..., 3] / 255.0, background))
    if mode != "RGB":
        im = im.convert("RGB")
    return np.asarray(im, dtype=np.uint8).copy()


def _cv2_16bit_to_rgb(path: Path, background: tuple[int, int, int]) -> np.ndarray:
    """16-bit colour file via OpenCV (stored orientation) -> RGB uint8 [H, W, 3]."""
    import cv2

    data = np.fromfile(str(path), dtype=np.uint8)  # np.fromfile handles unicode paths
    a = cv2.imdecode(data, cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if a is None:
        raise InputError(f"{path}: cannot decode 16-bit image")
    maxval = 65535.0 if a.dtype == np.uint16 else 255.0
    a = a.astype(np.float32) * (255.0 / maxval)
    if a.ndim == 2:
        return np.repeat(_to_uint8(a)[..., None], 3, axis=2)
    if a.shape[2] == 4:
        rgb = a[..., 2::-1]
        return _to_uint8(_composite(rgb, a[..., 3] / 255.0, background))
    return _to_uint8(a[..., 2::-1] if a.shape[2] >= 3 else np.repeat(a[..., :1], 3, axis=2))


def load_rgb(
    path: Path | str,
    max_side: int | None = None,
    background: tuple[int, int, int] = (255, 255, 255),
    max_pixels: int | None = None,
) -> np.ndarray:
    """Load an image as displayed: RGB uint8 ``[H, W, 3]`` with EXIF orientation applied.

    Args:
        path: image file (any supported format; unicode and spaces in the path are fine).
        max_side: if given, downscale (never upscale) so that ``max(H, W) <= max_side``,
            using JPEG DCT-domain reduction when possible and area interpolation after.
        background: RGB colour (0..255) that transparent pixels are composited over.
        max_pixels: decompression-bomb limit on ``width * height`` of the stored image (None,
            the default: none; the images of a workspace passed ``embed``'s catalogue, which
            applied ``embed.max_pixels``).

    Raises:
        InputError: missing, unreadable, truncated or too-large file.
    """
    path = Path(path)
    im = _open(path, max_pixels)
    with im, _our_pixel_limit():
        orientation = _orientation(im)
        bit_depth = _bit_depth(im)
        channels = _mode_channels(im)
        try:
            if bit_depth == 16 and channels >= 3 and im.format in ("PNG", "TIFF"):
                rgb = _cv2_16bit_to_rgb(path, background)
            else:
                if max_side is not None and im.format == "JPEG":
                    w, h = im.size
                    s = max_side / max(w, h)
                    if s < 1.0:
                        im.draft("RGB", (math.ceil(w * s), math.ceil(h * s)))
                im.load()
                rgb = _pil_to_rgb(im, background)
        except InputError:
            raise
        except (OSError, ValueError, SyntaxError) as exc:
            raise InputError(f"{path}: corrupt or truncated image ({exc})") from exc
    rgb = apply_orientation(rgb, orientation)
    if max_side is not None:
        rgb = resize_max_side(rgb, max_side)
    return rgb


def verify_decodable(path: Path | str, max_pixels: int = DEFAULT_MAX_PIXELS) -> None:
    """Decode the whole file cheaply to catch truncation and corruption.

    JPEGs are decoded at 1/8 scale (DCT reduction): the whole entropy-coded stream is still read,
    so truncated files fail, at a fraction of the cost. Raises InputError when undecodable.
    """
    path = Path(path)
    im = _open(path, max_pixels)
    with im, _our_pixel_limit():
        try:
            if im.format == "JPEG":
                w, h = im.size
                im.draft(im.mode, (max(1, w // 8), max(1, h // 8)))
            bit16_colour = _bit_depth(im) == 16 and _mode_channels(im) >= 3
            if bit16_colour and im.format in ("PNG", "TIFF"):
                _cv2_16bit_to_rgb(path, (0, 0, 0))
            else:
                im.load()
        except InputError:
            raise
        except (OSError, ValueError, SyntaxError) as exc:
            raise InputError(f"{path}: corrupt or truncated image ({exc})") from exc
    if ImageFile.LOAD_TRUNCATED_IMAGES:
        # Another library switched Pillow into its lenient mode; truncation would pass silently.
        raise InputError(
            "PIL.ImageFile.LOAD_TRUNCATED_IMAGES is set by another library; truncated images "
            "cannot be detected: unset it"
        )


# ---------------------------------------------------------------------------------------------
# Resizing
# ---------------------------------------------------------------------------------------------


def resize_max_side(image: np.ndarray, max_side: int) -> np.ndarray:
    """Downscale ``[H, W, C]`` so that ``max(H, W) <= max_side`` (area interpolation).

    Images already small enough are returned unchanged (never upscaled).
    """
    h, w = image.shape[:2]
    s = max_side / max(h, w)
    if s >= 1.0:
        return image
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return resize_to(image, size)


def resize_to(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize ``[H, W, C]`` uint8 to ``size = (width, height)``.

    Area interpolation when shrinking, bilinear when enlarging (tiny images are upsampled).
    """
    import cv2

    w, h = size
    if (image.shape[1], image.shape[0]) == (w, h):
        return image
    shrinking = w * h < image.shape[0] * image.shape[1]
    interp = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    out = cv2.resize(image, (int(w), int(h)), interpolation=interp)
    if out.ndim == 2 and image.ndim == 3:
        out = out[..., None]
    return out


def resize_min_side(image: np.ndarray, min_side: int) -> np.ndarray:
    """Upscale ``[H, W, C]`` so that ``min(H, W) >= min_side``; larger images are unchanged."""
    h, w = image.shape[:2]
    s = min_side / min(h, w)
    if s <= 1.0:
        return image
    return resize_to(image, (max(1, round(w * s)), max(1, round(h * s))))


#: EXIF tags read by :func:`exif_camera` (TIFF IFD0 Make/Model, Exif IFD focal lengths).
_EXIF_IFD, _MAKE, _MODEL, _FOCAL, _FOCAL_35MM = 0x8769, 0x010F, 0x0110, 0x920A, 0xA405


@dataclass(frozen=True)
class ExifCamera:
    """What an image's EXIF says about its camera.

    Attributes:
        make_model: "Make Model" (stripped), or None when neither tag is present.
        focal_mm: the lens focal length (FocalLength, mm), or None.
        focal_35mm: the 35 mm-equivalent focal length (FocalLengthIn35mmFilm, mm), or None.
    """

    make_model: str | None
    focal_mm: float | None
    focal_35mm: float | None

    def focal_px(self, width: int, height: int) -> float | None:
        """The focal length in pixels of a ``width`` x ``height`` image (after orientation),
        from the 35 mm-equivalent focal length (the 36 x 24 mm frame's diagonal maps to the
        image's), or None without one."""
        if self.focal_35mm is None:
            return None
        return self.focal_35mm * math.hypot(width, height) / math.hypot(36.0, 24.0)

    @property
    def identity(self) -> tuple[str | None, float | None, float | None]:
        """What makes two images one physical camera (with one image size): the same make,
        model and focal lengths (the lens's and the 35 mm equivalent: a phone often writes
        only the latter, and a zoom changes both); every image without EXIF has the same
        identity."""
        return (self.make_model, self.focal_mm, self.focal_35mm)


def _positive(value: object) -> float | None:
    try:
        f = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if f > 0 and math.isfinite(f) else None


def exif_camera(path: Path | str) -> ExifCamera:
    """The camera identity and focal lengths of an image's EXIF (all None when it has none or
    cannot be read: EXIF is a hint, never a reason to fail)."""
    try:
        with Image.open(path) as im:
            exif = _exif(im)
            sub = exif.get_ifd(_EXIF_IFD)
    except (OSError, ValueError, SyntaxError):
        return ExifCamera(None, None, None)
    name = " ".join(str(exif.get(t, "")).strip("\x00 ") for t in (_MAKE, _MODEL)).strip()
    return ExifCamera(name or None, _positive(sub.get(_FOCAL)), _positive(sub.get(_FOCAL_35MM)))
