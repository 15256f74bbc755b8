"""ROS ``map_server`` occupancy maps: a PGM image plus a YAML description, host side.

Trinary mode as written by ``map_saver``: pixel 0 = occupied, 254 = free, 205 = unknown; the top
image row is the largest y; ``origin`` is the world pose ``[x, y, yaw]`` of the lower-left pixel.
Reading follows map_server: ``p = (255 - v) / 255`` (or ``v / 255`` when ``negate``), occupied when
``p > occupied_thresh``, free when ``p < free_thresh``, else unknown.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxslam.errors import DataFileNotFoundError, DataFormatError
from jaxslam.io.atomic import write_bytes_atomic, write_text_atomic

__all__ = ["OccupancyMap", "write_map", "read_map", "OCCUPIED", "FREE", "UNKNOWN"]

OCCUPIED, FREE, UNKNOWN = 100, 0, -1  # nav_msgs/OccupancyGrid values


@dataclass(frozen=True)
class OccupancyMap:
    """A trinary map.

    Attributes:
        data: (H, W) int8, row 0 = smallest y: 100 occupied, 0 free, -1 unknown.
        resolution: metres per pixel.
        origin: ``(x, y, yaw)`` of the lower-left pixel (metres, radians).
    """

    data: np.ndarray
    resolution: float
    origin: tuple[float, float, float]


def write_map(
    stem: str | Path,
    data: np.ndarray,
    resolution: float,
    origin: tuple[float, float, float],
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
) -> tuple[Path, Path]:
    """Write ``stem.pgm`` and ``stem.yaml``; ``data`` as in :class:`OccupancyMap` (row 0 = min y)."""
    stem = Path(stem)
    d = np.asarray(data)
    img = np.full(d.shape, 205, np.uint8)
    img[d == FREE] = 254
    img[d == OCCUPIED] = 0
    img = img[::-1]  # top row = largest y
    pgm = stem.with_suffix(".pgm")
    h, w = img.shape
    write_bytes_atomic(pgm, f"P5\n# jaxslam map\n{w} {h}\n255\n".encode() + img.tobytes())
    yml = stem.with_suffix(".yaml")
    ox, oy, oyaw = (float(v) for v in origin)
    write_text_atomic(
        yml,
        f"image: {pgm.name}\nmode: trinary\nresolution: {float(resolution):.6g}\n"
        f"origin: [{ox:.6f}, {oy:.6f}, {oyaw:.6f}]\nnegate: 0\n"
        f"occupied_thresh: {occupied_thresh}\nfree_thresh: {free_thresh}\n",
    )
    return pgm, yml


def _read_pgm(path: Path) -> np.ndarray:
    raw = path.read_bytes() if path.is_file() else None
    if raw is None:
        raise DataFileNotFoundError(path, "image file does not exist")
    tokens, pos = [], 0
    while len(tokens) < 4:  # magic, width, height, maxval; '#' comments allowed in the header
        while pos < len(raw) and raw[pos : pos + 1].isspace():
            pos += 1
        if raw[pos : pos + 1] == b"#":
            pos = raw.index(b"\n", pos) + 1
            continue
        end = pos
        while end < len(raw) and not raw[end : end + 1].isspace():
            end += 1
        if end == pos:
            raise DataFormatError(path, None, "truncated PGM header")
        tokens.append(raw[pos:end].decode("ascii", "replace"))
        pos = end
    magic = tokens[0]
    try:
        w, h, maxval = int(tokens[1]), int(tokens[2]), int(tokens[3])
    except ValueError:
        raise DataFormatError(path, None, f"bad PGM header {tokens}") from None
    if magic == "P5":
        pos += 1
        body = np.frombuffer(raw[pos : pos + w * h], np.uint8)
        if body.size != w * h or maxval > 255:
            raise DataFormatError(path, None, f"P5 image needs {w * h} bytes of 8-bit pixels")
        return body.reshape(h, w)
    if magic == "P2":
        vals = raw[pos:].split()
        if len(vals) < w * h:
            raise DataFormatError(path, None, f"P2 image needs {w * h} values, found {len(vals)}")
        return np.asarray([int(v) for v in vals[: w * h]], np.int64).reshape(h, w) * 255 // maxval
    raise DataFormatError(path, None, f"not a PGM image (magic {magic!r})")


def _parse_yaml(path: Path) -> dict:
    if not path.is_file():
        raise DataFileNotFoundError(path)
    out = {}
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.split("#", 1)[0].strip()
        if not s:
            continue
        if ":" not in s:
            raise DataFormatError(path, i, f"expected 'key: value', found {s!r}")
        k, v = (t.strip() for t in s.split(":", 1))
        out[k] = (v.strip("'\""), i)
    return out


def read_map(yaml_path: str | Path) -> OccupancyMap:
    """Read a map_server YAML (and the image it names, relative to the YAML's folder).

    Raises:
        DataFormatError: missing file or key, a bad number, or an unreadable image.
    """
    yaml_path = Path(yaml_path)
    kv = _parse_yaml(yaml_path)
    for key in ("image", "resolution", "origin"):
        if key not in kv:
            raise DataFormatError(yaml_path, None, f"missing key {key!r}")

    def num(key, default=None):
        if key not in kv:
            return default
        v, line = kv[key]
        try:
            return float(v)
        except ValueError:
            raise DataFormatError(yaml_path, line, f"{key} is not a number: {v!r}") from None

    o, line = kv["origin"]
    try:
        origin = tuple(float(t) for t in o.strip("[]").split(","))
    except ValueError:
        raise DataFormatError(yaml_path, line, f"origin is not [x, y, yaw]: {o!r}") from None
    if len(origin) != 3:
        raise DataFormatError(yaml_path, line, f"origin needs 3 values, found {len(origin)}")
    res = num("resolution")
    if not res or res <= 0:
        raise DataFormatError(yaml_path, kv["resolution"][1], "resolution must be > 0")
    occ, free = num("occupied_thresh", 0.65), num("free_thresh", 0.196)
    negate = bool(int(num("negate", 0)))
    img = _read_pgm(yaml_path.parent / kv["image"][0]).astype(np.float64)
    p = img / 255.0 if negate else (255.0 - img) / 255.0
    data = np.full(img.shape, UNKNOWN, np.int8)
    data[p > occ] = OCCUPIED
    data[p < free] = FREE
    return OccupancyMap(data[::-1].copy(), float(res), origin)
