"""Content hashes for artifacts, parameters and input folders.

All hashes are hex BLAKE2b digests (32 bytes) prefixed with ``b2:`` so their origin is visible.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

_CHUNK = 1 << 20
PREFIX = "b2:"


def _new() -> hashlib.blake2b:
    return hashlib.blake2b(digest_size=32)


def hash_bytes(data: bytes) -> str:
    """Hash of a byte string."""
    h = _new()
    h.update(data)
    return PREFIX + h.hexdigest()


def hash_file(path: Path) -> str:
    """Hash of one file's content, read in 1 MiB chunks."""
    h = _new()
    with open(path, "rb") as f:
        while block := f.read(_CHUNK):
            h.update(block)
    return PREFIX + h.hexdigest()


def hash_tree(path: Path) -> str:
    """Hash of a file or of a directory tree (relative paths and contents, sorted).

    Hidden temporary entries are part of the tree like any other: callers hash only finished
    artifacts. Symlinks are hashed as their target path, never followed.
    """
    path = Path(path)
    if path.is_file():
        return hash_file(path)
    h = _new()
    for root, dirs, files in os.walk(path, followlinks=False):
        dirs.sort()
        for name in sorted(files):
            full = Path(root) / name
            rel = full.relative_to(path).as_posix()
            h.update(rel.encode() + b"\0")
            if full.is_symlink():
                h.update(b"link:" + os.readlink(full).encode())
            else:
                h.update(hash_file(full).encode())
            h.update(b"\0")
    return PREFIX + h.hexdigest()


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: the form that parameter hashes are taken of."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str, allow_nan=True)


def hash_json(obj: Any) -> str:
    """Hash of a JSON-serialisable object in canonical form."""
    return hash_bytes(canonical_json(obj).encode())


def fingerprint_files(root: Path, relpaths: list[str]) -> str:
    """Cheap fingerprint of input files: relative path, size and mtime of each (no reads).

    Used as the input hash of the first stage, whose input is a user folder rather than an
    artifact: a changed, added or removed file changes the fingerprint. A symlink counts as its
    target; a broken one (or a file removed meanwhile) as the missing target's path, so that the
    catalogue, not this fingerprint, reports it.
    """
    h = _new()
    for rel in sorted(relpaths):
        path = Path(root) / rel
        try:
            st = path.stat()
        except FileNotFoundError:
            target = os.readlink(path) if path.is_symlink() else ""
            h.update(f"{rel}\0missing:{target}\n".encode())
            continue
        h.update(f"{rel}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return PREFIX + h.hexdigest()
