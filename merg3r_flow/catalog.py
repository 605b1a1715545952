"""The input catalogue: every image under a folder (or every frame of a video), checked.

A catalogue is a list of :class:`CatalogRecord`, one per image file, sorted by relative path
(POSIX separators, code-point order); ``image_id`` is the position in that order, so ids are stable
for the same folder content. Bad files (zero-byte, corrupt, not an image, too small, a symlink
leaving the folder, an undecodable name) are kept as records with ``status="bad"`` and a reason;
unless ``skip_bad`` they are reported together in one :class:`~merg3r_flow.errors.InputError`.
Exact duplicates (same SHA-256 of the file bytes) point at the first copy with ``duplicate_of``
and are kept out of reconstruction by :func:`usable_records`.

Rules of the scan: hidden files and folders (name starting with ".") are skipped; folder
symlinks are not followed; file symlinks are accepted only when they resolve inside the input
folder; files with other extensions are not images and are listed in ``ScanResult.ignored``.
"""

from __future__ import annotations

import hashlib
import math
import os
import unicodedata
from collections.abc import Callable, Sequence
from pathlib import Path, PurePosixPath
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.errors import InputError, option_hint
from merg3r_flow.imageio import (
    DEFAULT_MAX_PIXELS,
    IMAGE_EXTENSIONS,
    is_image_path,
    probe_image,
    verify_decodable,
)

VIDEO_EXTENSIONS: frozenset[str] = frozenset(
    {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"}
)
"""Lower-case extensions accepted as video input."""

_HASH_CHUNK = 1 << 20
_ERROR_LISTED = 5


class CatalogOptions(BaseModel):
    """Options of the catalogue scan.

    Attributes:
        skip_bad: keep going past bad files (recorded with status "bad") instead of failing.
        verify: fully decode every image (JPEGs at 1/8 scale) to catch truncated files.
        min_side: images whose shorter side is below this many pixels are bad ("too small").
        max_pixels: decompression-bomb limit (width * height) per image.
    """

    model_config = ConfigDict(extra="forbid")

    skip_bad: bool = False
    verify: bool = True
    min_side: int = Field(default=16, ge=1)
    max_pixels: int = Field(default=DEFAULT_MAX_PIXELS, ge=1)


class CatalogRecord(BaseModel):
    """One catalogued image file.

    Attributes:
        image_id: position in the catalogue sorted by ``relpath`` (0-based, stable).
        relpath: path relative to the input folder, POSIX separators, NFC-normalised unicode.
        width: width in pixels after EXIF orientation (0 when bad before the header was read).
        height: height in pixels after EXIF orientation (0 likewise).
        channels: stored channels (1 gray, 2 gray+alpha, 3 colour, 4 colour+alpha; 0 if bad).
        bit_depth: stored bits per sample (8, 16, ...; 0 if bad).
        size_bytes: file size in bytes.
        sha256: hex SHA-256 of the file bytes ("" when the file could not be read).
        duplicate_of: image_id of the first file with the same bytes, or None.
        status: "ok" or "bad".
        reason: why the file is bad (None when ok).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    image_id: int
    relpath: str
    width: int = 0
    height: int = 0
    channels: int = 0
    bit_depth: int = 0
    size_bytes: int = 0
    sha256: str = ""
    duplicate_of: int | None = None
    status: Literal["ok", "bad"] = "ok"
    reason: str | None = None


class ScanResult(BaseModel):
    """A finished scan: the catalogue plus the non-image files that were passed over.

    Attributes:
        root: the scanned folder (absolute).
        records: one record per image file, sorted by relpath; image_id == index.
        ignored: relative paths of files without a supported image extension.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    root: str
    records: list[CatalogRecord]
    ignored: list[str] = Field(default_factory=list)

    def usable(self) -> list[CatalogRecord]:
        """Records fit for reconstruction: status ok and not a duplicate."""
        return usable_records(self.records)


class VideoFrame(BaseModel):
    """One frame written by :func:`extract_video_frames`.

    Attributes:
        relpath: file name inside the frames folder.
        frame_index: index of the frame in the source video (0-based, decode order).
        time_s: presentation time in seconds (frame_index / video fps; NaN when fps unknown).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    relpath: str
    frame_index: int
    time_s: float


def usable_records(records: Sequence[CatalogRecord]) -> list[CatalogRecord]:
    """Records fit for reconstruction: status ok and not an exact duplicate of another."""
    return [r for r in records if r.status == "ok" and r.duplicate_of is None]


# ---------------------------------------------------------------------------------------------
# Paths
# ---------------------------------------------------------------------------------------------


def check_relpath(relpath: str) -> str:
    """Validate a catalogue relative path before it is joined onto any output folder.

    Accepts POSIX relative paths without ``..``, empty, ``.`` or NUL components and without
    backslashes or drive letters, so that ``workspace / relpath`` can never leave the workspace.
    Returns the path unchanged. Raises InputError naming the path otherwise.
    """
    bad = (
        not relpath
        or "\x00" in relpath
        or "\\" in relpath
        or relpath.startswith("/")
        or (len(relpath) >= 2 and relpath[1] == ":")
    )
    parts = PurePosixPath(relpath).parts if not bad else ()
    if bad or any(p in ("", ".", "..") for p in parts) or relpath.split("/") != list(parts):
        raise InputError(
            f"unsafe image path {relpath!r}: image paths must be relative, without '..', "
            "backslashes or empty parts; rename the file"
        )
    return relpath


def _walk(root: Path) -> tuple[list[tuple[str, Path]], list[str]]:
    """(relpath, absolute path) of files with an image extension, and the other files."""
    found: list[tuple[str, Path]] = []
    ignored: list[str] = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False, onerror=None):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in filenames:
            if name.startswith("."):
                continue
            full = Path(dirpath) / name
            rel = full.relative_to(root).as_posix()
            if is_image_path(name):
                found.append((rel, full))
            else:
                ignored.append(rel)
    return found, sorted(ignored)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(_HASH_CHUNK):
            h.update(block)
    return h.hexdigest()


def _check_file(
    rel: str, full: Path, root_real: Path, options: CatalogOptions
) -> tuple[dict[str, object], str | None]:
    """Facts about one file and the reason it is bad (None when ok)."""
    facts: dict[str, object] = {}
    try:
        rel.encode("utf-8")
    except UnicodeEncodeError:
        return facts, "file name is not valid UTF-8"
    if full.is_symlink():
        target = Path(os.path.realpath(full))
        if not target.is_relative_to(root_real):
            return facts, "symlink points outside the input folder"
    if not full.is_file():
        return facts, "not a regular file (broken symlink or special file)"
    try:
        size = full.stat().st_size
        facts["size_bytes"] = size
        if size == 0:
            return facts, "zero-byte file"
        facts["sha256"] = _sha256(full)
    except OSError as exc:
        return facts, f"cannot read file ({exc.strerror or exc})"
    try:
        info = probe_image(full, max_pixels=options.max_pixels)
        facts.update(
            width=info.width, height=info.height, channels=info.channels, bit_depth=info.bit_depth
        )
        if min(info.width, info.height) < options.min_side:
            return facts, (
                f"too small ({info.width}x{info.height}, shorter side below "
                f"min_side={options.min_side})"
            )
        if options.verify:
            verify_decodable(full, max_pixels=options.max_pixels)
    except InputError as exc:
        msg = str(exc)
        prefix = f"{full}: "
        return facts, msg[len(prefix) :] if msg.startswith(prefix) else msg
    return facts, None


def bad_files_error(root: Path | str, records: Sequence[CatalogRecord]) -> InputError:
    """The one aggregated error for bad files: the first few with reasons, then a count."""
    bad = [r for r in records if r.status == "bad"]
    listed = "; ".join(f"{r.relpath} ({r.reason})" for r in bad[:_ERROR_LISTED])
    more = f"; and {len(bad) - _ERROR_LISTED} more" if len(bad) > _ERROR_LISTED else ""
    return InputError(
        f"{len(bad)} bad image file(s) under {root}: {listed}{more}; fix or remove them, "
        f"or pass {option_hint('embed', 'skip_bad')} to leave them out"
    )


def scan_folder(
    root: Path | str,
    options: CatalogOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ScanResult:
    """Catalogue every image file under ``root`` (recursively).

    Args:
        root: input folder.
        options: scan options (defaults: fail on bad files, verify decoding).
        progress: called as ``progress(done, total)`` after each file.

    Returns:
        The scan result; records sorted by relpath, ``image_id`` == index.

    Raises:
        InputError: ``root`` is not a folder, holds no image file, has bad files (unless
            ``skip_bad``), or has no usable image left.
    """
    options = options or CatalogOptions()
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"input folder {root} does not exist or is not a folder")
    root_abs = root.absolute()
    root_real = Path(os.path.realpath(root_abs))
    found, ignored = _walk(root_abs)
    if not found:
        exts = ", ".join(sorted(IMAGE_EXTENSIONS))
        raise InputError(f"no image files under {root} (looked for {exts}, any case)")
    normalised = [
        (unicodedata.normalize("NFC", _displayable(rel)), rel, full) for rel, full in found
    ]
    normalised.sort(key=lambda t: t[0])
    records: list[CatalogRecord] = []
    first_by_hash: dict[str, int] = {}
    for image_id, (rel_nfc, rel, full) in enumerate(normalised):
        facts, reason = _check_file(rel, full, root_real, options)
        duplicate_of = None
        sha = str(facts.get("sha256", ""))
        if reason is None:
            if sha in first_by_hash:
                duplicate_of = first_by_hash[sha]
            else:
                first_by_hash[sha] = image_id
        records.append(
            CatalogRecord(
                image_id=image_id,
                relpath=rel_nfc,
                duplicate_of=duplicate_of,
                status="ok" if reason is None else "bad",
                reason=reason,
                **facts,  # type: ignore[arg-type]
            )
        )
        if progress is not None:
            progress(image_id + 1, len(normalised))
    result = ScanResult(root=str(root_abs), records=records, ignored=ignored)
    if not options.skip_bad and any(r.status == "bad" for r in records):
        raise bad_files_error(root, records)
    if not result.usable():
        raise InputError(f"no usable image under {root}: every image file is bad or a duplicate")
    return result


def _displayable(rel: str) -> str:
    """A file name that may hold undecodable bytes (surrogate escapes) -> printable text."""
    try:
        rel.encode("utf-8")
        return rel
    except UnicodeEncodeError:
        return rel.encode("utf-8", "surrogateescape").decode("utf-8", "replace")


def resolve_record_path(root: Path | str, record: CatalogRecord) -> Path:
    """Absolute path of a catalogued file; refuses relpaths that could leave ``root``."""
    return Path(root) / check_relpath(record.relpath)


# ---------------------------------------------------------------------------------------------
# Video
# ---------------------------------------------------------------------------------------------


def is_video_path(path: Path | str) -> bool:
    """True when the file name has a known video extension (case-insensitive)."""
    return Path(path).suffix.lower() in VIDEO_EXTENSIONS


def extract_video_frames(
    video: Path | str,
    out_dir: Path | str,
    fps: float | None = 2.0,
    every_n: int | None = None,
    max_frames: int | None = None,
    image_format: Literal["png", "jpg"] = "png",
    overwrite: bool = False,
) -> list[VideoFrame]:
    """Extract frames of a video into ``out_dir`` as ``frame_000000.<ext>``, atomically.

    Frames are written to a hidden sibling temporary folder that is renamed onto ``out_dir``
    only once all of them are written, so a crash never leaves a half-filled ``out_dir``.

    Args:
        video: video file readable by OpenCV.
        out_dir: folder to create with the frames.
        fps: frames per second to keep (sampled on the video's time base); ignored when
            ``every_n`` is given.
        every_n: keep every n-th decoded frame instead (needed when the video's fps is unknown).
        max_frames: stop after this many kept frames.
        image_format: "png" (lossless) or "jpg" (quality 95).
        overwrite: replace an existing ``out_dir`` instead of failing.

    Returns:
        The kept frames in order.

    Raises:
        InputError: unreadable video, no frame, bad sampling parameters, or ``out_dir`` exists.
    """
    import cv2

    video = Path(video)
    out_dir = Path(out_dir)
    if not video.is_file():
        raise InputError(f"video {video} does not exist")
    if every_n is not None and every_n < 1:
        raise InputError(f"every_n={every_n} must be at least 1")
    if every_n is None and (fps is None or not fps > 0):
        raise InputError(f"fps={fps} must be positive (or give every_n)")
    if out_dir.exists() and not overwrite:
        raise InputError(f"frames folder {out_dir} already exists; remove it or set overwrite")
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise InputError(f"{video}: OpenCV cannot open this video (unsupported codec or corrupt)")
    from merg3r_flow.store import atomic_path

    frames: list[VideoFrame] = []
    try:
        with atomic_path(out_dir) as tmp:
            tmp.mkdir()
            video_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            if every_n is None and not (math.isfinite(video_fps) and video_fps > 0):
                raise InputError(
                    f"{video}: the video's frame rate is unknown; give every_n instead"
                )
            ext = "png" if image_format == "png" else "jpg"
            params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == "jpg" else []
            index = 0
            next_time = 0.0
            while max_frames is None or len(frames) < max_frames:
                ok, frame = cap.read()
                if not ok:
                    break
                if every_n is not None:
                    keep = index % every_n == 0
                else:
                    t = index / video_fps
                    keep = t + 1e-9 >= next_time
                    if keep:
                        next_time += 1.0 / float(fps)  # type: ignore[arg-type]
                        while next_time <= t:
                            next_time += 1.0 / float(fps)  # type: ignore[arg-type]
                if keep:
                    name = f"frame_{len(frames):06d}.{ext}"
                    okw, buf = cv2.imencode(f".{ext}", frame, params)
                    if not okw:
                        raise InputError(f"{video}: cannot encode frame {index}")
                    buf.tofile(str(tmp / name))
                    time_s = index / video_fps if video_fps > 0 else float("nan")
                    frames.append(VideoFrame(relpath=name, frame_index=index, time_s=time_s))
                index += 1
            if not frames:
                raise InputError(f"{video}: no frame could be decoded")
    finally:
        cap.release()
    return frames


def catalog_input(
    path: Path | str,
    frames_dir: Path | str | None = None,
    options: CatalogOptions | None = None,
    fps: float | None = 2.0,
    every_n: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ScanResult:
    """Catalogue a folder of images, or a video file after extracting its frames.

    Args:
        path: an input folder or a video file.
        frames_dir: where to extract a video's frames (required for video input; normally a
            folder of the workspace). Replaced if it exists.
        options: scan options.
        fps, every_n: frame sampling for video input (see :func:`extract_video_frames`).
        progress: per-file progress callback ``progress(done, total)``.
    """
    path = Path(path)
    if path.is_dir():
        return scan_folder(path, options, progress)
    if path.is_file() and is_video_path(path):
        if frames_dir is None:
            raise InputError(f"{path} is a video: a frames folder in the workspace is needed")
        extract_video_frames(path, frames_dir, fps=fps, every_n=every_n, overwrite=True)
        return scan_folder(frames_dir, options, progress)
    if path.is_file():
        vids = ", ".join(sorted(VIDEO_EXTENSIONS))
        raise InputError(f"input {path} is neither a folder of images nor a video ({vids})")
    raise InputError(f"input {path} does not exist")


def records_to_table(records: Sequence[CatalogRecord]):  # -> pyarrow.Table
    """The catalogue as a pyarrow Table (one row per record, the record's fields as columns)."""
    import pyarrow as pa

    schema = pa.schema(
        [
            ("image_id", pa.int64()),
            ("relpath", pa.string()),
            ("width", pa.int32()),
            ("height", pa.int32()),
            ("channels", pa.int8()),
            ("bit_depth", pa.int8()),
            ("size_bytes", pa.int64()),
            ("sha256", pa.string()),
            ("duplicate_of", pa.int64()),
            ("status", pa.string()),
            ("reason", pa.string()),
        ]
    )
    rows = [r.model_dump() for r in records]
    return pa.Table.from_pylist(rows, schema=schema)


def table_to_records(table) -> list[CatalogRecord]:  # table: pyarrow.Table
    """Inverse of :func:`records_to_table`."""
    return [CatalogRecord(**row) for row in table.to_pylist()]


def image_paths(embed_dir: Path) -> dict[int, Path]:
    """image_id -> file path of every usable catalogued image."""
    from merg3r_flow.artifacts import artifact_path
    from merg3r_flow.schemas.artifacts import CatalogRow, DescriptorsGroup
    from merg3r_flow.store import open_zarr, read_table

    _group, attrs = open_zarr(artifact_path(embed_dir, "embed", "descriptors"), DescriptorsGroup)
    root = Path(attrs.image_root)
    catalog = read_table(artifact_path(embed_dir, "embed", "catalog"), CatalogRow).to_pylist()
    return {r["image_id"]: root / check_relpath(r["relpath"]) for r in catalog if r["usable"]}
