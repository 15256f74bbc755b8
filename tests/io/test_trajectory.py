"""Trajectory writers read back by evo (the independent reader), plus our readers and errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxslam.errors import DataFormatError
from jaxslam.io.trajectory import (
    poses_from_xytheta,
    quat_from_rotmat,
    read_kitti,
    read_tum,
    rotmat_from_quat,
    write_kitti,
    write_tum,
)


def _poses(n=25, seed=0):
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    R[0] = np.diag([1.0, -1.0, -1.0])  # a 180-degree rotation (the qw ~ 0 branch)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = rng.normal(0, 10, (n, 3))
    return T


def test_quaternion_conversion_matches_scipy():
    T = _poses()
    q = quat_from_rotmat(T[:, :3, :3])
    ref = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # x, y, z, w
    ref[ref[:, 3] < 0] *= -1
    np.testing.assert_allclose(np.abs(np.sum(q * ref, 1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(rotmat_from_quat(q), T[:, :3, :3], atol=1e-12)


def test_tum_read_back_by_evo(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    T = _poses()
    t = 1000.0 + 0.1 * np.arange(len(T))
    write_tum(tmp_path / "a.tum", t, T)
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "a.tum"))
    np.testing.assert_allclose(traj.timestamps, t, atol=1e-9)
    np.testing.assert_allclose(np.stack(traj.poses_se3), T, atol=1e-8)
    t2, T2 = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(T2, T, atol=1e-8)
    np.testing.assert_allclose(t2, t)


def test_kitti_read_back_by_evo(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    T = _poses(seed=1)
    write_kitti(tmp_path / "a.txt", T)
    traj = file_interface.read_kitti_poses_file(str(tmp_path / "a.txt"))
    np.testing.assert_allclose(np.stack(traj.poses_se3), T, atol=1e-7)
    np.testing.assert_allclose(read_kitti(tmp_path / "a.txt"), T, atol=1e-7)


def test_2d_poses_are_lifted(tmp_path):
    xyt = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, np.pi / 2], [-1.0, 0.5, -3.0]])
    write_tum(tmp_path / "b.tum", np.arange(3.0), xyt)
    _, T = read_tum(tmp_path / "b.tum")
    np.testing.assert_allclose(T, poses_from_xytheta(xyt), atol=1e-9)
    np.testing.assert_allclose(np.arctan2(T[:, 1, 0], T[:, 0, 0]), xyt[:, 2], atol=1e-9)


@pytest.mark.parametrize(
    "reader,content,msg",
    [
        (read_tum, "1 2 3\n", "8 values"),
        (read_tum, "1 2 3 4 0 0 0 0\n", "zero quaternion"),
        (read_tum, "1 2 3 4 0 0 x 1\n", "not a number"),
        (read_tum, "# only a comment\n", "no poses"),
        (read_kitti, "1 0 0 0 0 1 0 0 0 0 1\n", "12 values"),
    ],
)
def test_malformed_trajectories(tmp_path, reader, content, msg):
    p = tmp_path / "bad.txt"
    p.write_text(content)
    with pytest.raises(DataFormatError, match=msg):
        reader(p)


def test_writer_rejects_bad_shapes(tmp_path):
    with pytest.raises(ValueError):
        write_tum(tmp_path / "x.tum", np.arange(2.0), np.zeros((3, 4, 4)))
    with pytest.raises(ValueError):
        write_kitti(tmp_path / "x.txt", np.zeros((3, 5)))
