"""Point-cloud files, host side: KITTI ``.bin``, PLY (ASCII / binary) and PCD (ASCII / binary).

Every reader returns a :class:`PointCloudFile` with ``points`` (N, 3) float64 in metres (sensor
frame of the file) and the other per-point fields by name. Malformed files raise
:class:`~jaxslam.errors.DataFormatError` naming the file (and the line for text formats).
:func:`pad_points` turns a cloud into the fixed-capacity padded arrays the kernels take.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxslam.errors import ConfigError, DataFileNotFoundError, DataFormatError
from jaxslam.io.atomic import atomic_path

__all__ = [
    "write_kitti_bin",
    "PointCloudFile",
    "read_kitti_bin",
    "read_ply",
    "read_pcd",
    "read_point_cloud",
    "write_ply",
    "write_pcd",
    "pad_points",
]


@dataclass(frozen=True)
class PointCloudFile:
    """Points of one file.

    Attributes:
        points: (N, 3) float64 x, y, z in metres.
        fields: other per-point fields, name -> (N,) array (e.g. ``intensity``, ``normal_x``).
        path: the source file.
    """

    points: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    path: str = ""

    def __len__(self) -> int:
        return self.points.shape[0]


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise DataFileNotFoundError(path)


def _finite_fields(path, fields: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Refuse a non-finite value in a float field (intensity, normals, ...), naming it."""
    for name, v in fields.items():
        if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
            i = int(np.argmax(~np.isfinite(v)))
            raise DataFormatError(path, None, f"field {name!r} of point {i} is not finite: {v[i]}")
    return fields


def _finite_xyz(path, xyz: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):  # NaN bit patterns are reported below, not warned
        xyz = np.asarray(xyz, dtype=np.float64)
    bad = ~np.all(np.isfinite(xyz), axis=1)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise DataFormatError(
            path, None, f"point {i} has a non-finite coordinate: {xyz[i].tolist()}"
        )
    return xyz


def read_kitti_bin(path: str | Path) -> PointCloudFile:
    """KITTI Velodyne scan: little-endian float32 ``x y z reflectance`` records (16 bytes each)."""
    path = Path(path)
    _check_file(path)
    raw = path.read_bytes()
    if len(raw) == 0:
        raise DataFormatError(path, None, "empty KITTI .bin file")
    if len(raw) % 16 != 0:
        raise DataFormatError(
            path,
            None,
            f"KITTI .bin size {len(raw)} bytes is not a multiple of 16 (x, y, z, r float32)",
        )
    a = np.frombuffer(raw, dtype="<f4").reshape(-1, 4)
    return PointCloudFile(
        _finite_xyz(path, a[:, :3]),
        _finite_fields(path, {"intensity": a[:, 3].astype(np.float64)}),
        str(path),
    )


def write_kitti_bin(
    path: str | Path, points: np.ndarray, intensity: np.ndarray | None = None
) -> Path:
    """Write a KITTI Velodyne scan (``x y z reflectance`` little-endian float32 records);
    reflectance 0 when ``intensity`` is None. Read back by :func:`read_kitti_bin`."""
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise ConfigError(f"write_kitti_bin: points must be finite (N, 3), got {pts.shape}")
    rec = np.zeros((len(pts), 4), "<f4")
    rec[:, :3] = pts
    if intensity is not None:
        rec[:, 3] = np.asarray(intensity, np.float64).reshape(-1)
    path = Path(path)
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(rec.tobytes())
    return path


# ----------------------------------------------------------------------------------------- PLY
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def _read_header(f, path, end: bytes, max_lines: int = 1000) -> list[tuple[int, str]]:
    lines = []
    for i in range(1, max_lines + 1):
        raw = f.readline()
        if not raw:
            raise DataFormatError(path, i, f"header ended before {end.decode()!r}")
        s = raw.decode("ascii", errors="replace").strip()
        lines.append((i, s))
        if s.split()[:1] == [end.decode()] or s == end.decode():
            return lines
    raise DataFormatError(path, None, f"no {end.decode()!r} in the first {max_lines} header lines")


def read_ply(path: str | Path) -> PointCloudFile:
    """PLY ``vertex`` element, ``ascii``, ``binary_little_endian`` or ``binary_big_endian``.

    Only scalar vertex properties are supported (list properties of the vertex raise); other
    elements after the vertices are ignored, elements before them must be scalar too.
    """
    path = Path(path)
    _check_file(path)
    with open(path, "rb") as f:
        magic = f.readline().strip()
        if magic != b"ply":
            raise DataFormatError(path, 1, "not a PLY file (first line must be 'ply')")
        header = _read_header(f, path, b"end_header")
        body = f.read()
    fmt = None
    elements: list[list] = []  # [name, count, [(prop, dtype)], line]
    for i, s in header:
        t = s.split()
        if not t or t[0] in ("comment", "obj_info", "end_header"):
            continue
        if t[0] == "format":
            if len(t) < 2 or t[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise DataFormatError(path, i + 1, f"unknown PLY format line: {s!r}")
            fmt = t[1]
        elif t[0] == "element":
            if len(t) != 3 or not t[2].isdigit():
                raise DataFormatError(path, i + 1, f"bad element line: {s!r}")
            elements.append([t[1], int(t[2]), [], i + 1])
        elif t[0] == "property":
            if not elements:
                raise DataFormatError(path, i + 1, "property before any element")
            if len(t) >= 2 and t[1] == "list":
                elements[-1][2].append((t[-1], None))
                continue
            if len(t) != 3 or t[1] not in _PLY_TYPES:
                raise DataFormatError(path, i + 1, f"bad property line: {s!r}")
            elements[-1][2].append((t[2], _PLY_TYPES[t[1]]))
        else:
            raise DataFormatError(path, i + 1, f"unexpected header line: {s!r}")
    if fmt is None:
        raise DataFormatError(path, None, "PLY header has no format line")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise DataFormatError(path, None, "PLY file has no vertex element")
    skip_rows = 0
    skip_bytes = 0
    for e in elements[: names.index("vertex")]:
        if any(dt is None for _, dt in e[2]):
            raise DataFormatError(
                path, e[3], f"list property in element {e[0]!r} before the vertices"
            )
        skip_rows += e[1]
        skip_bytes += e[1] * sum(np.dtype(dt).itemsize for _, dt in e[2])
    _, n, props, line = elements[names.index("vertex")]
    if any(dt is None for _, dt in props):
        raise DataFormatError(path, line, "list properties in the vertex element are not supported")
    pnames = [p for p, _ in props]
    for c in ("x", "y", "z"):
        if c not in pnames:
            raise DataFormatError(path, line, f"vertex element has no {c!r} property")
    if fmt == "ascii":
        text = body.decode("ascii", errors="replace").splitlines()
        first = len(header) + 2  # line number of the first body line
        rows = []
        for k in range(n):
            li = skip_rows + k
            if li >= len(text):
                raise DataFormatError(path, None, f"expected {n} vertices, file ends after {k}")
            toks = text[li].split()
            if len(toks) < len(props):
                raise DataFormatError(
                    path, first + li, f"expected {len(props)} values, found {len(toks)}"
                )
            try:
                rows.append([float(x) for x in toks[: len(props)]])
            except ValueError:
                raise DataFormatError(
                    path, first + li, f"non-numeric value in {text[li]!r}"
                ) from None
        data = np.asarray(rows, dtype=np.float64).reshape(n, len(props))
        cols = {p: data[:, j] for j, p in enumerate(pnames)}
    else:
        end = "<" if fmt == "binary_little_endian" else ">"
        dt = np.dtype([(p, end + t) for p, t in props])
        need = skip_bytes + n * dt.itemsize
        if len(body) < need:
            raise DataFormatError(
                path, None, f"binary body has {len(body)} bytes, {need} needed for {n} vertices"
            )
        rec = np.frombuffer(body, dtype=dt, count=n, offset=skip_bytes)
        with np.errstate(invalid="ignore"):  # non-finite values are refused below
            cols = {p: rec[p].astype(np.float64) for p in pnames}
    xyz = _finite_xyz(path, np.stack([cols["x"], cols["y"], cols["z"]], -1))
    other = {k: v for k, v in cols.items() if k not in ("x", "y", "z")}
    if "scalar_intensity" in other and "intensity" not in other:
        other["intensity"] = other["scalar_intensity"]
    return PointCloudFile(xyz, _finite_fields(path, other), str(path))


# ----------------------------------------------------------------------------------------- PCD
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}  # fmt: skip


def read_pcd(path: str | Path) -> PointCloudFile:
    """PCD v0.7 (and 0.6) with ``DATA ascii`` or ``DATA binary``.

    ``binary_compressed`` raises DataFormatError (not supported). Fields with ``COUNT > 1`` are
    read as ``name_0, name_1, ...``. Points with NaN coordinates (PCL's "invalid" points of
    organised clouds) are dropped.
    """
    path = Path(path)
    _check_file(path)
    with open(path, "rb") as f:
        header = _read_header(f, path, b"DATA")
        body = f.read()
    h: dict[str, tuple[int, list[str]]] = {}
    for i, s in header:
        if not s or s.startswith("#"):
            continue
        t = s.split()
        h[t[0].upper()] = (i, t[1:])
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in h:
            raise DataFormatError(path, None, f"PCD header has no {key} line")
    fields = h["FIELDS"][1]
    try:
        sizes = [int(x) for x in h["SIZE"][1]]
        counts = [int(x) for x in h["COUNT"][1]] if "COUNT" in h else [1] * len(fields)
    except ValueError:
        raise DataFormatError(path, h["SIZE"][0], "SIZE/COUNT values must be integers") from None
    types = h["TYPE"][1]
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise DataFormatError(path, h["FIELDS"][0], "FIELDS, SIZE, TYPE and COUNT differ in length")
    if "POINTS" in h:
        n = int(h["POINTS"][1][0])
    elif "WIDTH" in h and "HEIGHT" in h:
        n = int(h["WIDTH"][1][0]) * int(h["HEIGHT"][1][0])
    else:
        raise DataFormatError(path, None, "PCD header has neither POINTS nor WIDTH/HEIGHT")
    names, dts = [], []
    for fn, sz, ty, ct in zip(fields, sizes, types, counts, strict=True):
        if (ty, sz) not in _PCD_TYPES:
            raise DataFormatError(path, h["TYPE"][0], f"unsupported field type {ty}{sz} for {fn!r}")
        for c in range(ct):
            names.append(fn if ct == 1 else f"{fn}_{c}")
            dts.append(_PCD_TYPES[(ty, sz)])
    for c in ("x", "y", "z"):
        if c not in names:
            raise DataFormatError(path, h["FIELDS"][0], f"PCD has no {c!r} field")
    mode = h["DATA"][1][0].lower() if h["DATA"][1] else ""
    if mode == "ascii":
        text = body.decode("ascii", errors="replace").splitlines()
        first = len(header) + 1
        rows = []
        for k, line in enumerate(text):
            if len(rows) == n:
                break
            toks = line.split()
            if not toks:
                continue
            if len(toks) != len(names):
                raise DataFormatError(
                    path, first + k, f"expected {len(names)} values, found {len(toks)}"
                )
            try:
                rows.append([float(x) for x in toks])
            except ValueError:
                raise DataFormatError(path, first + k, f"non-numeric value in {line!r}") from None
        if len(rows) != n:
            raise DataFormatError(path, None, f"header says {n} points, file has {len(rows)}")
        data = np.asarray(rows, dtype=np.float64).reshape(n, len(names))
        cols = {nm: data[:, j] for j, nm in enumerate(names)}
    elif mode == "binary":
        dt = np.dtype([(nm, "<" + t) for nm, t in zip(names, dts, strict=True)])
        if len(body) < n * dt.itemsize:
            raise DataFormatError(
                path,
                None,
                f"binary body has {len(body)} bytes, {n * dt.itemsize} needed for {n} points",
            )
        rec = np.frombuffer(body, dtype=dt, count=n)
        cols = {nm: rec[nm].astype(np.float64) for nm in names}
    elif mode == "binary_compressed":
        raise DataFormatError(path, h["DATA"][0], "DATA binary_compressed is not supported")
    else:
        raise DataFormatError(path, h["DATA"][0], f"unknown DATA mode {mode!r}")
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], -1)
    keep = ~np.any(np.isnan(xyz), axis=1)
    xyz = _finite_xyz(path, xyz[keep])
    other = {k: v[keep] for k, v in cols.items() if k not in ("x", "y", "z")}
    # other fields keep NaN: PCL writes NaN normals/curvature where they are undefined
    return PointCloudFile(xyz, other, str(path))


def read_point_cloud(path: str | Path) -> PointCloudFile:
    """Read a cloud by extension: ``.bin`` (KITTI), ``.ply``, ``.pcd``."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".bin":
        return read_kitti_bin(path)
    if ext == ".ply":
        return read_ply(path)
    if ext == ".pcd":
        return read_pcd(path)
    raise DataFormatError(
        path, None, f"unknown point-cloud extension {ext!r} (use .bin, .ply, .pcd)"
    )


# ------------------------------------------------------------------------------------- writers
def write_ply(path: str | Path, points: np.ndarray, *, binary: bool = True, fields=None) -> Path:
    """Write x, y, z (float32, plus optional float32 scalar fields) as PLY."""
    path = Path(path)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    fields = dict(fields or {})
    names = ["x", "y", "z"] + list(fields)
    cols = [pts[:, 0], pts[:, 1], pts[:, 2]] + [np.asarray(v, np.float64) for v in fields.values()]
    fmt = "binary_little_endian" if binary else "ascii"
    head = ["ply", f"format {fmt} 1.0", f"element vertex {len(pts)}"]
    head += [f"property float {nm}" for nm in names] + ["end_header"]
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(head) + "\n").encode("ascii"))
        if binary:
            rec = np.empty(len(pts), dtype=[(nm, "<f4") for nm in names])
            for nm, c in zip(names, cols, strict=True):
                rec[nm] = c
            f.write(rec.tobytes())
        else:
            np.savetxt(f, np.stack(cols, -1), fmt="%.9g")
    return path


def write_pcd(path: str | Path, points: np.ndarray, *, binary: bool = True) -> Path:
    """Write x, y, z as a PCD v0.7 file (float32)."""
    path = Path(path)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(pts)
    head = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS x y z",
        "SIZE 4 4 4",
        "TYPE F F F",
        "COUNT 1 1 1",
        f"WIDTH {n}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {n}",
        f"DATA {'binary' if binary else 'ascii'}",
    ]
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(head) + "\n").encode("ascii"))
        if binary:
            f.write(pts.astype("<f4").tobytes())
        else:
            np.savetxt(f, pts, fmt="%.9g")
    return path


def pad_points(points: np.ndarray, capacity: int | None = None, dtype=np.float64):
    """Pad (N, d) points to ``capacity`` rows: returns ``(points (C, d), mask (C,))``.

    Raises:
        DataFormatError: when N exceeds the capacity.
    """
    pts = np.asarray(points, dtype=dtype)
    n = pts.shape[0]
    cap = n if capacity is None else int(capacity)
    if n > cap:
        raise DataFormatError(None, None, f"{n} points exceed the capacity {cap}")
    out = np.zeros((cap, pts.shape[1]), dtype=dtype)
    out[:n] = pts
    mask = np.zeros(cap, dtype=bool)
    mask[:n] = True
    return out, mask
