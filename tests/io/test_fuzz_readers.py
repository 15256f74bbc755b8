"""Property test per file reader: mutated real files are parsed (finite values) or refused with a
named :mod:`jaxslam.errors` exception, never anything else (no crash, hang or NaN).

Each reader gets a small excerpt of a real file from the shared data folder (a real header and the
first records) and hypothesis mutates its bytes: flips, inserts, deletions, truncation and, for
text formats, a token replaced by a hostile one (``nan``, ``inf``, ``1e999``, ``-1``, ...).
"""

from __future__ import annotations

import dataclasses
import gzip

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxslam.errors import JaxSlamError
from jaxslam.io.carmen import read_carmen
from jaxslam.io.g2o import read_g2o
from jaxslam.io.pointcloud import read_kitti_bin, read_pcd, read_ply

_FUZZ = settings(
    max_examples=40,
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

_TOKENS = [b"nan", b"inf", b"-inf", b"1e999", b"-1", b"0", b"", b"x", b"1.5", b"99999999999"]

_OPS = st.lists(
    st.tuples(
        st.sampled_from(["flip", "insert", "delete", "truncate", "token"]),
        st.floats(0.0, 1.0, allow_nan=False),
        st.integers(1, 255),
    ),
    min_size=1,
    max_size=6,
)


def _mutate(raw: bytes, ops, text: bool) -> bytes:
    b = bytearray(raw)
    for op, where, val in ops:
        if not b:
            break
        pos = min(int(where * len(b)), len(b) - 1)
        if op == "flip":
            b[pos] ^= val
        elif op == "insert":
            b.insert(pos, val)
        elif op == "delete":
            del b[pos : pos + 1 + val % 16]
        elif op == "truncate":
            del b[pos:]
        elif text:  # replace the whitespace-separated token at pos
            s = pos
            while s > 0 and not chr(b[s - 1]).isspace():
                s -= 1
            e = pos
            while e < len(b) and not chr(b[e]).isspace():
                e += 1
            b[s:e] = _TOKENS[val % len(_TOKENS)]
        else:  # a NaN float32, aligned from the end (the records end the file)
            pos = max(0, len(b) - 4 * -(-(len(b) - pos) // 4))
            b[pos : pos + 4] = np.array([np.nan], "<f4").tobytes()
    return bytes(b)


def _assert_finite(obj, where="result") -> None:
    """Every float array (or float) reachable from the result's fields is finite."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc":
            assert np.all(np.isfinite(obj)), f"{where} has non-finite values"
    elif isinstance(obj, float):
        assert np.isfinite(obj), where
    elif dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            _assert_finite(getattr(obj, f.name), f"{where}.{f.name}")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _assert_finite(v, f"{where}[{k!r}]")
    elif isinstance(obj, (tuple, list)):
        for k, v in enumerate(obj):
            _assert_finite(v, f"{where}[{k}]")


def _run(reader, path, data: bytes, points_only: bool = False) -> None:
    path.write_bytes(data)
    try:
        out = reader(path)
    except JaxSlamError:
        return
    _assert_finite(out.points if points_only else out)


# ----------------------------------------------------------------------------- excerpts
@pytest.fixture(scope="module")
def carmen_excerpt(data_file) -> bytes:
    with gzip.open(data_file("lidar", "carmen2d", "intel-corrected.log.gz"), "rb") as f:
        lines = []
        for line in f:
            lines.append(line)
            if sum(x.startswith(b"FLASER") for x in lines) >= 6:
                break
    return b"".join(lines)


@pytest.fixture(scope="module")
def kitti_excerpt(data_file) -> bytes:
    return data_file("lidar", "kitti00", "000094.bin").read_bytes()[: 16 * 1500]


@pytest.fixture(scope="module")
def ply_excerpt(data_file) -> bytes:
    """The real binary PLY header with its vertex count cut to 1,000, and those vertices."""
    raw = data_file("lidar", "small_gicp", "source.ply").read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii")
    n_old = next(int(s.split()[2]) for s in header.splitlines() if s.startswith("element vertex"))
    stride = (len(raw) - end) // n_old
    header = header.replace(f"element vertex {n_old}", "element vertex 1000")
    return header.encode("ascii") + raw[end : end + 1000 * stride]


@pytest.mark.parametrize("name", ["bun4.pcd"])
def test_pcd_excerpt_parses(data_file, name):
    assert len(read_pcd(data_file("lidar", "bunny", name))) > 0


@_FUZZ
@given(ops=_OPS)
def test_fuzz_carmen(tmp_path, carmen_excerpt, ops):
    _run(read_carmen, tmp_path / "m.log", _mutate(carmen_excerpt, ops, text=True))


@_FUZZ
@given(ops=_OPS)
def test_fuzz_g2o_2d(tmp_path, data_file, ops):
    raw = data_file("posegraph", "gtsam", "noisyToyGraph.txt").read_bytes()
    _run(read_g2o, tmp_path / "m.g2o", _mutate(raw, ops, text=True))


@_FUZZ
@given(ops=_OPS)
def test_fuzz_toro_2d(tmp_path, data_file, ops):
    raw = data_file("posegraph", "gtsam", "w100.graph").read_bytes()
    _run(read_g2o, tmp_path / "m.graph", _mutate(raw, ops, text=True))


@_FUZZ
@given(ops=_OPS)
def test_fuzz_g2o_3d(tmp_path, data_file, ops):
    raw = data_file("posegraph", "gtsam", "pose3example.txt").read_bytes()
    _run(read_g2o, tmp_path / "m.g2o", _mutate(raw, ops, text=True))


@_FUZZ
@given(ops=_OPS)
def test_fuzz_kitti_bin(tmp_path, kitti_excerpt, ops):
    _run(read_kitti_bin, tmp_path / "m.bin", _mutate(kitti_excerpt, ops, text=False))


@_FUZZ
@given(ops=_OPS)
def test_fuzz_ply_binary(tmp_path, ply_excerpt, ops):
    _run(read_ply, tmp_path / "m.ply", _mutate(ply_excerpt, ops, text=False))


@_FUZZ
@given(ops=_OPS)
def test_fuzz_pcd_ascii(tmp_path, data_file, ops):
    raw = data_file("lidar", "bunny", "bun4.pcd").read_bytes()
    # PCD fields other than x, y, z may hold NaN by PCL's convention (undefined normals)
    _run(read_pcd, tmp_path / "m.pcd", _mutate(raw, ops, text=True), points_only=True)


def test_mutations_do_reach_both_outcomes(tmp_path, data_file):
    """The fuzz above is not vacuous: on the same excerpts, some mutations parse and some are
    refused (a reader that always refused, or never looked, would fail this)."""
    raw = data_file("posegraph", "gtsam", "noisyToyGraph.txt").read_bytes()
    outcomes = set()
    rng = np.random.default_rng(0)
    for _ in range(40):
        ops = [("token", float(rng.random()), int(rng.integers(1, 256)))]
        p = tmp_path / "m.g2o"
        p.write_bytes(_mutate(raw, ops, text=True))
        try:
            read_g2o(p)
            outcomes.add("parsed")
        except JaxSlamError:
            outcomes.add("refused")
    assert outcomes == {"parsed", "refused"}
