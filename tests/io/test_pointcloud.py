"""Point-cloud readers: real files (counts from SOURCES.md, small_gicp's own PLY reader), write/read
round trips of every format (hypothesis), and named errors on malformed files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from jaxslam.errors import DataFormatError
from jaxslam.io.pointcloud import (
    pad_points,
    read_kitti_bin,
    read_pcd,
    read_ply,
    read_point_cloud,
    write_pcd,
    write_ply,
)


def test_real_kitti_bin(data_file):
    c = read_point_cloud(data_file("lidar", "kitti00", "000094.bin"))
    assert c.points.shape == (121618, 3) and c.points.dtype == np.float64
    raw = np.fromfile(data_file("lidar", "kitti00", "000094.bin"), dtype="<f4").reshape(-1, 4)
    np.testing.assert_array_equal(c.points, raw[:, :3].astype(np.float64))
    np.testing.assert_array_equal(c.fields["intensity"], raw[:, 3])


def test_real_ply_matches_small_gicp_reader(data_file):
    small_gicp = pytest.importorskip("small_gicp")
    f = data_file("lidar", "small_gicp", "source.ply")
    c = read_ply(f)
    assert len(c) == 69792
    ref = np.asarray(small_gicp.read_ply(str(f)).points())[:, :3]
    np.testing.assert_allclose(c.points, ref, atol=1e-6)
    assert "intensity" in c.fields


def test_real_pcd_ascii(data_file):
    c = read_pcd(data_file("lidar", "bunny", "bun0.pcd"))
    assert c.points.shape == (397, 3)
    assert set(c.fields) >= {"normal_x", "normal_y", "normal_z", "curvature"}
    np.testing.assert_allclose(c.points[0], [0.0054215998, 0.11349, 0.040748999])


pts_strategy = arrays(
    np.float32,
    st.tuples(st.integers(1, 40), st.just(3)),
    elements=st.floats(-1e4, 1e4, width=32, allow_nan=False),
)


@settings(max_examples=25, deadline=None)
@given(pts=pts_strategy, binary=st.booleans(), fmt=st.sampled_from(["ply", "pcd"]))
def test_write_read_round_trip(tmp_path_factory, pts, binary, fmt):
    path = tmp_path_factory.mktemp("pc") / f"c.{fmt}"
    if fmt == "ply":
        write_ply(path, pts, binary=binary, fields={"intensity": np.arange(len(pts))})
    else:
        write_pcd(path, pts, binary=binary)
    c = read_point_cloud(path)
    np.testing.assert_allclose(c.points, pts.astype(np.float64), rtol=1e-7, atol=0)
    if fmt == "ply":
        np.testing.assert_allclose(c.fields["intensity"], np.arange(len(pts)))


def test_big_endian_ply(tmp_path):
    pts = np.array([[1.0, 2.0, 3.0], [-4.0, 5.5, 6.25]], ">f4")
    head = b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    (tmp_path / "b.ply").write_bytes(head + pts.tobytes())
    np.testing.assert_array_equal(read_ply(tmp_path / "b.ply").points, pts.astype(np.float64))


@pytest.mark.parametrize(
    "name,content,msg",
    [
        ("a.bin", b"\x00" * 17, "multiple of 16"),
        ("e.bin", b"", "empty"),
        ("a.ply", b"plx\n", "not a PLY"),
        (
            "b.ply",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
            + b"\x00" * 12,
            "bytes",
        ),
        (
            "c.ply",
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nend_header\n1 2\n3 4\n",
            "'z'",
        ),
        (
            "d.ply",
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 five 6\n",
            "non-numeric",
        ),
        (
            "f.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 nan 3\n",
            "non-finite",
        ),
        (
            "a.pcd",
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 3\nDATA ascii\n1 2 3\n4 5 6\n",
            "3 points",
        ),
        (
            "b.pcd",
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n",
            "not supported",
        ),
        (
            "c.pcd",
            b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n",
            "'z'",
        ),
        (
            "d.pcd",
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA binary\n"
            + b"\x00" * 12,
            "bytes",
        ),
        (
            "e.pcd",
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2\n",
            "expected 3 values",
        ),
        ("x.xyz", b"1 2 3\n", "extension"),
    ],
)
def test_malformed_files_raise_named_errors(tmp_path, name, content, msg):
    p = tmp_path / name
    p.write_bytes(content)
    with pytest.raises(DataFormatError, match=msg) as ei:
        read_point_cloud(p)
    assert ei.value.path == str(p)


def test_missing_file(tmp_path):
    with pytest.raises(DataFormatError, match="does not exist"):
        read_kitti_bin(tmp_path / "nope.bin")


def test_pad_points():
    p, m = pad_points(np.ones((3, 3)), 5)
    assert p.shape == (5, 3) and m.tolist() == [True, True, True, False, False]
    with pytest.raises(DataFormatError, match="capacity"):
        pad_points(np.ones((6, 3)), 5)
