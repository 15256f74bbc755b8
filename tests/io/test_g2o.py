"""g2o / TORO reader and writer: against GTSAM's own readers, round trips, malformed input."""

from __future__ import annotations

import numpy as np
import pytest

from jaxslam.errors import DataFormatError
from jaxslam.io.g2o import read_g2o, sym_to_upper, upper_to_sym, write_g2o

gtsam = pytest.importorskip("gtsam")


def _gtsam_poses2(values, ids):
    return np.array(
        [
            [values.atPose2(int(k)).x(), values.atPose2(int(k)).y(), values.atPose2(int(k)).theta()]
            for k in ids
        ]
    )


@pytest.mark.parametrize(
    "rel",
    [
        "gtsam/noisyToyGraph.txt",
        "se-sync/MIT.g2o",
        "dpgo/kitti_06.g2o",  # edge-only: chained initial values
        "se-sync/CSAIL.g2o",  # edge-only
        "gtsam/w100.graph",  # TORO EDGE2/VERTEX2 + EQUIV
    ],
)
def test_2d_matches_gtsam_reader(data_file, rel):
    path = data_file("posegraph", *rel.split("/"))
    d = read_g2o(path)
    if rel.endswith(".graph"):
        fg, vals = gtsam.load2D(str(path))
    else:
        fg, vals = gtsam.readG2o(str(path), False)
    assert d.dim == 2 and d.num_edges == fg.size() and d.num_poses == vals.size()
    np.testing.assert_allclose(d.poses[:, :2], _gtsam_poses2(vals, d.ids)[:, :2], atol=1e-9)
    dth = np.angle(np.exp(1j * (d.poses[:, 2] - _gtsam_poses2(vals, d.ids)[:, 2])))
    assert np.max(np.abs(dth)) < 1e-9
    # information of every edge equals GTSAM's noise model (R^T R)
    for e in range(0, d.num_edges, max(1, d.num_edges // 50)):
        f = fg.at(e)
        R = f.noiseModel().R()
        keys = f.keys()
        assert (d.ids[d.edge_i[e]], d.ids[d.edge_j[e]]) == (keys[0], keys[1])
        np.testing.assert_allclose(d.edge_info[e], R.T @ R, rtol=1e-9, atol=1e-9)
    if rel.endswith("w100.graph"):
        assert d.skipped == {"EQUIV": 40}
    assert d.has_vertices == (rel not in ("dpgo/kitti_06.g2o", "se-sync/CSAIL.g2o"))


def test_3d_matches_gtsam_reader_with_reordered_information(data_file):
    path = data_file("posegraph", "se-sync", "smallGrid3D.g2o")
    d = read_g2o(path)
    fg, vals = gtsam.readG2o(str(path), True)
    assert d.dim == 3 and d.num_edges == fg.size() and d.num_poses == vals.size()
    perm = np.array([3, 4, 5, 0, 1, 2])  # gtsam (R, t) -> ours (t, R)
    for e in range(d.num_edges):
        R = fg.at(e).noiseModel().R()
        info_g = (R.T @ R)[np.ix_(perm, perm)]
        np.testing.assert_allclose(d.edge_info[e], info_g, rtol=1e-8, atol=1e-6)
    for k in range(0, d.num_poses, 10):
        p = vals.atPose3(int(d.ids[k]))
        np.testing.assert_allclose(d.poses[k, :3], p.translation(), atol=1e-12)
        np.testing.assert_allclose(
            np.abs(np.dot(d.poses[k, 3:], [*p.rotation().toQuaternion().coeffs()])), 1.0, atol=1e-9
        )


def test_3d_edge_only_chaining_and_toro_euler(data_file):
    """sphere2500.txt (TORO EDGE3, no vertices) chains to sphere2500.g2o's vertices."""
    a = read_g2o(data_file("posegraph", "gtsam", "sphere2500.txt"))
    b = read_g2o(data_file("posegraph", "se-sync", "sphere2500.g2o"))
    assert not a.has_vertices and b.has_vertices
    # Euler (roll, pitch, yaw) -> quaternion as GTSAM's Rot3.Ypr(yaw, pitch, roll)
    fg, _ = gtsam.load3D(str(data_file("posegraph", "gtsam", "sphere2500.txt")))
    for e in range(0, a.num_edges, 97):
        q = fg.at(e).measured().rotation().toQuaternion()
        assert abs(np.dot([q.x(), q.y(), q.z(), q.w()], a.edge_meas[e, 3:])) > 1 - 1e-12
    # the same edges as the g2o file (matched by vertex pair), up to the printed digits
    kb = {(int(i), int(j)): e for e, (i, j) in enumerate(zip(b.edge_i, b.edge_j, strict=True))}
    ea = np.arange(a.num_edges)
    eb = np.array([kb[(int(a.edge_i[e]), int(a.edge_j[e]))] for e in ea])
    dq = 1 - np.abs(np.sum(a.edge_meas[ea, 3:] * b.edge_meas[eb, 3:], 1))
    assert np.max(dq) < 1e-9
    # chaining the first 20 odometry edges gives the first 20 g2o vertices (relative to pose 0)
    np.testing.assert_allclose(a.poses[:20, :3], b.poses[:20, :3] - b.poses[0, :3], atol=2e-5)


def test_missing_information_needs_explicit_default(data_file):
    path = data_file("posegraph", "gtsam", "sphere_smallnoise.graph")
    with pytest.raises(DataFormatError, match="no information"):
        read_g2o(path)
    d = read_g2o(path, default_information=np.eye(6))
    assert d.num_edges == 8647 and d.num_poses == 2200
    np.testing.assert_array_equal(d.edge_info[5], np.eye(6))


def test_round_trip_2d_3d_and_landmarks(tmp_path):
    rng = np.random.default_rng(0)
    text = ["VERTEX_SE2 0 0 0 0", "VERTEX_SE2 1 1.5 0.2 0.3", "VERTEX_SE2 2 3 0.1 -0.2"]
    text += [
        "EDGE_SE2 0 1 1.5 0.2 0.3 10 0.5 0 20 0 30",
        "EDGE_SE2 1 2 1.5 -0.1 -0.5 10 0 0 10 0 10",
    ]
    text += [
        "VERTEX_XY 7 2.0 1.0",
        "EDGE_SE2_XY 0 7 2.0 1.0 4 0.1 5",
        "EDGE_SE2_XY 2 7 -1.0 0.9 4 0 4",
    ]
    p = tmp_path / "a.g2o"
    p.write_text("\n".join(text) + "\n")
    d = read_g2o(p)
    assert d.landmarks.shape == (1, 2) and d.lm_pose.tolist() == [0, 2]
    q = write_g2o(tmp_path / "b.g2o", d)
    d2 = read_g2o(q)
    for f in ("poses", "edge_meas", "edge_info", "landmarks", "lm_meas", "lm_info"):
        np.testing.assert_array_equal(getattr(d, f), getattr(d2, f))
    # 3D with random quaternions and full information
    lines = []
    for k in range(4):
        qv = rng.normal(size=4)
        qv /= np.linalg.norm(qv)
        lines.append(
            f"VERTEX_SE3:QUAT {k} {' '.join(map(str, rng.normal(size=3)))} {' '.join(map(str, qv))}"
        )
    for k in range(3):
        A = rng.normal(size=(6, 6))
        info = A @ A.T + 6 * np.eye(6)
        qv = rng.normal(size=4)
        qv /= np.linalg.norm(qv)
        m = " ".join(repr(float(v)) for v in np.r_[rng.normal(size=3), qv, sym_to_upper(info)])
        lines.append(f"EDGE_SE3:QUAT {k} {k + 1} {m}")
    p3 = tmp_path / "c.g2o"
    p3.write_text("\n".join(lines) + "\n")
    d3 = read_g2o(p3)
    d4 = read_g2o(write_g2o(tmp_path / "d.g2o", d3))
    np.testing.assert_allclose(d3.edge_info, d4.edge_info, rtol=1e-15)
    np.testing.assert_allclose(d3.poses, d4.poses, rtol=1e-15)
    np.testing.assert_allclose(upper_to_sym(sym_to_upper(d3.edge_info[0]), 6), d3.edge_info[0])


def test_toro_noise_modes(tmp_path):
    p = tmp_path / "t.graph"
    p.write_text("VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 4 0 9 16 0 0\n")
    d = read_g2o(p)  # GTSAM AUTO: pattern a 0 b c 0 0 -> covariance in TORO order
    np.testing.assert_allclose(d.edge_info[0], np.diag([1 / 4, 1 / 9, 1 / 16]))
    d = read_g2o(p, toro_noise="information")
    np.testing.assert_allclose(d.edge_info[0], np.diag([4, 9, 16]))
    p.write_text("VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 4 1 9 16 0 0\n")
    with pytest.raises(DataFormatError, match="not recognised"):
        read_g2o(p)


BAD = [
    ("FOO 1 2 3\n", "unknown record tag"),
    ("VERTEX_SE2 0 0 0\n", "needs 5 tokens"),
    ("VERTEX_SE2 0 0 0 x\n", "not a number"),
    (
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 -1\n",
        "positive definite",
    ),
    (
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 0\nEDGE_SE2 0 5 1 0 0 1 0 0 1 0 1\n",
        "unknown vertex 5",
    ),
    (
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 1 0 0\nEDGE_SE2 0 0 1 0 0 1 0 0 1 0 1\n",
        "duplicate vertex",
    ),
    ("VERTEX_SE2 0 0 0 0\n", "no edge records"),
    ("VERTEX_SE2 0 0 0 nan\n", "not finite"),
    ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 0\n", "zero norm"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n", "mixes 2D and 3D"),
    ("VERTEX_SE2 1.5 0 0 0\n", "not an integer"),
]


@pytest.mark.parametrize(("text", "msg"), BAD)
def test_malformed_input_names_file_and_line(tmp_path, text, msg):
    p = tmp_path / "bad.g2o"
    p.write_text("# comment\n" + text)
    with pytest.raises(DataFormatError, match=msg) as ei:
        read_g2o(p)
    assert ei.value.path == str(p)
    if msg != "no edge records":
        assert ei.value.line is not None and ei.value.line >= 2


def test_missing_file(tmp_path):
    with pytest.raises(DataFormatError, match="does not exist"):
        read_g2o(tmp_path / "nope.g2o")
