"""Read and write PLY point clouds with numpy only.

Writing produces ``binary_little_endian`` PLY with one ``vertex`` element: ``x y z`` (float32
when the input is float32, double otherwise), optional ``nx ny nz`` (same rule), optional
``red green blue`` (uchar), then any extra per-vertex scalar properties. Reading accepts
``ascii``, ``binary_little_endian`` and ``binary_big_endian`` files; only the ``vertex``
element is returned (other elements, e.g. faces, are parsed past or ignored).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from merg3r_flow.errors import InputError

#: PLY scalar type names -> numpy dtype codes (without byte order).
_PLY_TYPES: dict[str, str] = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}

#: numpy dtype codes -> the PLY type name written.
_NUMPY_TO_PLY: dict[str, str] = {
    "i1": "char",
    "u1": "uchar",
    "i2": "short",
    "u2": "ushort",
    "i4": "int",
    "u4": "uint",
    "f4": "float",
    "f8": "double",
}

_RESERVED = ("x", "y", "z", "nx", "ny", "nz", "red", "green", "blue")


def _float_code(a: np.ndarray) -> str:
    return "f4" if a.dtype == np.float32 else "f8"


def write_ply(
    path: Path,
    xyz: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
    extra: dict[str, np.ndarray] | None = None,
) -> None:
    """Write a binary little-endian PLY point cloud, atomically.

    Args:
        path: output file; its folder is created. Written to a temporary sibling, fsynced,
            then ``os.replace``-d into place (``merg3r_flow.store.atomic_path``).
        xyz: [P, 3] point positions (float32 kept as ``float``, other dtypes as ``double``).
        normals: optional [P, 3] normals (same dtype rule), written as ``nx ny nz``.
        rgb: optional [P, 3] colours 0..255, written as uchar ``red green blue``.
        extra: optional per-vertex scalar properties ``name -> [P]`` array (int8..uint32,
            float32 or float64; other integer or bool dtypes are written as int32 / uchar).

    Raises:
        ValueError: shapes disagree or a property name is reused.
    """
    path = Path(path)
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"write_ply: xyz must be [P, 3], got {xyz.shape}")
    n = xyz.shape[0]
    columns: list[tuple[str, str, np.ndarray]] = []
    code = _float_code(xyz)
    columns += [(axis, code, xyz[:, i]) for i, axis in enumerate("xyz")]
    if normals is not None:
        normals = np.asarray(normals)
        if normals.shape != (n, 3):
            raise ValueError(f"write_ply: normals must be [{n}, 3], got {normals.shape}")
        code = _float_code(normals)
        columns += [(axis, code, normals[:, i]) for i, axis in enumerate(("nx", "ny", "nz"))]
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3):
            raise ValueError(f"write_ply: rgb must be [{n}, 3], got {rgb.shape}")
        rgb8 = np.clip(rgb, 0, 255).astype(np.uint8)
        columns += [(c, "u1", rgb8[:, i]) for i, c in enumerate(("red", "green", "blue"))]
    for name, values in (extra or {}).items():
        values = np.asarray(values)
        if name in _RESERVED or not name.isidentifier():
            raise ValueError(f"write_ply: extra property name {name!r} is reserved or invalid")
        if values.shape != (n,):
            raise ValueError(
                f"write_ply: extra property {name!r} must be [{n}], got {values.shape}"
            )
        if values.dtype == np.bool_:
            values = values.astype(np.uint8)
        vcode = values.dtype.str[1:]
        if vcode not in _NUMPY_TO_PLY:
            if np.issubdtype(values.dtype, np.integer):
                vcode = "i4"
            elif np.issubdtype(values.dtype, np.floating):
                vcode = "f8"
            else:
                raise ValueError(f"write_ply: extra property {name!r} has dtype {values.dtype}")
        columns.append((name, vcode, values))

    record = np.dtype([(name, "<" + code) for name, code, _ in columns])
    data = np.empty(n, dtype=record)
    for name, _, values in columns:
        data[name] = values
    header = ["ply", "format binary_little_endian 1.0", "comment written by merg3r_flow"]
    header.append(f"element vertex {n}")
    header += [f"property {_NUMPY_TO_PLY[code]} {name}" for name, code, _ in columns]
    header.append("end_header")
    blob = ("\n".join(header) + "\n").encode("ascii")

    from merg3r_flow.store import atomic_path

    # the store's temporaries are fsynced and named so that a rerun removes those of a killed
    # writer (clean_temporaries)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(blob)
        fh.write(data.tobytes())


class _Element:
    """One element of a PLY header: name, count, and its properties
    ``(name, dtype code, list count dtype code or None)``."""

    def __init__(self, name: str, count: int) -> None:
        self.name = name
        self.count = count
        self.props: list[tuple[str, str, str | None]] = []

    @property
    def has_lists(self) -> bool:
        return any(p[2] is not None for p in self.props)


def _parse_header(fh, path: Path) -> tuple[str, list[_Element]]:
    first = fh.readline()
    if first.strip() != b"ply":
        raise InputError(f"{path}: not a PLY file (missing 'ply' magic); pass a .ply point cloud")
    fmt = ""
    elements: list[_Element] = []
    while True:
        line = fh.readline()
        if not line:
            raise InputError(f"{path}: PLY header has no end_header; the file is truncated")
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append(_Element(words[1], int(words[2])))
            elif words[0] == "property":
                if not elements:
                    raise ValueError("property before element")
                if words[1] == "list":
                    elements[-1].props.append(
                        (words[4], _PLY_TYPES[words[3]], _PLY_TYPES[words[2]])
                    )
                else:
                    elements[-1].props.append((words[2], _PLY_TYPES[words[1]], None))
            else:
                raise ValueError(f"unknown header line {line!r}")
        except (IndexError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: bad PLY header line {line!r} ({exc})") from exc
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements


def _read_binary_element(raw: bytes, offset: int, el: _Element, order: str) -> tuple[dict, int]:
    """Parse element ``el`` from ``raw`` at ``offset``; returns (columns, new offset)."""
    if not el.has_lists:
        dtype = np.dtype([(name, order + code) for name, code, _ in el.props])
        size = dtype.itemsize * el.count
        if offset + size > len(raw):
            raise ValueError("file is truncated")
        arr = np.frombuffer(raw, dtype=dtype, count=el.count, offset=offset)
        return {name: arr[name] for name, _, _ in el.props}, offset + size
    # Elements with list properties (faces): walk record by record.
    cols: dict[str, list] = {name: [] for name, _, _ in el.props}
    for _ in range(el.count):
        for name, code, count_code in el.props:
            if count_code is None:
                dt = np.dtype(order + code)
                cols[name].append(np.frombuffer(raw, dt, 1, offset)[0])
                offset += dt.itemsize
            else:
                cdt = np.dtype(order + count_code)
                k = int(np.frombuffer(raw, cdt, 1, offset)[0])
                offset += cdt.itemsize
                dt = np.dtype(order + code)
                cols[name].append(np.frombuffer(raw, dt, k, offset))
                offset += dt.itemsize * k
    return cols, offset


def _read_ascii_element(lines: list[bytes], start: int, el: _Element) -> tuple[dict, int]:
    if not el.has_lists:
        rows = lines[start : start + el.count]
        if len(rows) < el.count:
            raise ValueError("file is truncated")
        table = np.array([r.split() for r in rows], dtype=np.float64).reshape(el.count, -1)
        if table.shape[1] != len(el.props):
            raise ValueError(f"expected {len(el.props)} values per vertex, got {table.shape[1]}")
        cols = {name: table[:, j].astype(code) for j, (name, code, _) in enumerate(el.props)}
        return cols, start + el.count
    cols_l: dict[str, list] = {name: [] for name, _, _ in el.props}
    for r in lines[start : start + el.count]:
        vals = r.split()
        pos = 0
        for name, code, count_code in el.props:
            if count_code is None:
                cols_l[name].append(np.array(vals[pos], dtype=np.float64).astype(code))
                pos += 1
            else:
                k = int(vals[pos])
                cols_l[name].append(np.array(vals[pos + 1 : pos + 1 + k], np.float64).astype(code))
                pos += 1 + k
    return cols_l, start + el.count


def read_ply(path: Path) -> dict[str, np.ndarray]:
    """Read the vertices of a PLY file (ascii or binary).

    Returns:
        ``"xyz"`` [P, 3] (the file's float dtype); ``"normals"`` [P, 3] when the file has
        ``nx ny nz``; ``"rgb"`` [P, 3] uint8 when it has ``red green blue`` (also accepted:
        ``r g b`` and ``diffuse_red`` ...); every other vertex property under its own name
        as a [P] array (e.g. ``"alpha"``).

    Raises:
        InputError: the file is missing, not a PLY, truncated, or has no x/y/z vertices.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: PLY file not found")
    try:
        with path.open("rb") as fh:
            fmt, elements = _parse_header(fh, path)
            body = fh.read()
    except OSError as exc:
        raise InputError(f"{path}: cannot read PLY file ({exc})") from exc
    vertex: dict | None = None
    try:
        if fmt == "ascii":
            lines = [ln for ln in body.splitlines() if ln.strip()]
            pos = 0
            for el in elements:
                cols, pos = _read_ascii_element(lines, pos, el)
                if el.name == "vertex":
                    vertex = cols
                    break
        else:
            order = "<" if fmt == "binary_little_endian" else ">"
            offset = 0
            for el in elements:
                cols, offset = _read_binary_element(body, offset, el, order)
                if el.name == "vertex":
                    vertex = cols
                    break
    except (ValueError, IndexError) as exc:
        raise InputError(
            f"{path}: cannot parse PLY body ({exc}); the file may be truncated"
        ) from exc
    if vertex is None or not all(k in vertex for k in "xyz"):
        raise InputError(f"{path}: PLY file has no vertex element with x, y, z properties")

    out: dict[str, np.ndarray] = {}
    used: set[str] = set()

    def stack(keys: tuple[str, str, str]) -> np.ndarray:
        used.update(keys)
        return np.stack([np.asarray(vertex[k]) for k in keys], axis=1)

    xyz = stack(("x", "y", "z"))
    out["xyz"] = xyz if xyz.dtype.kind == "f" else xyz.astype(np.float64)
    if all(k in vertex for k in ("nx", "ny", "nz")):
        normals = stack(("nx", "ny", "nz"))
        out["normals"] = normals if normals.dtype.kind == "f" else normals.astype(np.float64)
    for keys in (
        ("red", "green", "blue"),
        ("r", "g", "b"),
        ("diffuse_red", "diffuse_green", "diffuse_blue"),
    ):
        if all(k in vertex for k in keys):
            rgb = stack(keys)
            if rgb.dtype.kind == "f":  # float colours in [0, 1]
                rgb = np.round(np.clip(rgb, 0.0, 1.0) * 255.0)
            out["rgb"] = np.clip(rgb, 0, 255).astype(np.uint8)
            break
    for key, values in vertex.items():
        if key not in used:
            out[key] = np.asarray(values)
    return out
