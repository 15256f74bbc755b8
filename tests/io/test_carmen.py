from __future__ import annotations

import gzip

import numpy as np
import pytest

from jaxslam.errors import DataFormatError
from jaxslam.io.carmen import beam_angles, laser_mount, read_carmen, scans_to_points


def _line(n, r=1.0, pose=(1.0, 2.0, 0.5)):
    vals = " ".join(f"{v:g}" for v in tuple(pose) + tuple(pose))
    return f"FLASER {n} {' '.join([str(r)] * n)} {vals} 12.5 host 12.5\n"


def test_read_small_log(tmp_path):
    p = tmp_path / "a.log.gz"
    with gzip.open(p, "wt") as f:
        f.write("# comment\nODOM 0 0 0 0 0 0 0 h 0\n" + _line(4, 2.0) + _line(4, 3.0))
    log = read_carmen(p)
    assert log.ranges.shape == (2, 4)
    np.testing.assert_allclose(log.ranges[1], 3.0)
    np.testing.assert_allclose(log.poses[0], [1.0, 2.0, 0.5])
    pts, mask = scans_to_points(log)
    np.testing.assert_allclose(np.linalg.norm(pts[0], axis=-1), 2.0)
    assert mask.all()


def _mounted_line(odom, mount, r=2.0, n=4):
    """A FLASER line whose laser pose is ``odom (+) mount`` (by hand, in 2D)."""
    x, y, t = odom
    mx, my, mt = mount
    laser = (x + np.cos(t) * mx - np.sin(t) * my, y + np.sin(t) * mx + np.cos(t) * my, t + mt)
    vals = " ".join(f"{v:.9f}" for v in laser + tuple(odom))
    return f"FLASER {n} {' '.join([str(r)] * n)} {vals} 12.5 host 12.5\n"


def test_laser_mount_and_robot_frame_points(tmp_path):
    """A laser 4 cm behind the robot's centre, turned 0.1 rad, on every line: the mounting is
    read back; scans in the robot frame are the laser-frame points turned and shifted by it.
    A log whose laser pose is not a fixed offset of the odometry (a corrected log) has none."""
    mount = (-0.04, 0.01, 0.1)
    odoms = [(0.0, 0.0, 0.0), (1.0, 0.5, 0.7), (2.0, -1.0, -2.5)]
    p = tmp_path / "m.log"
    p.write_text("".join(_mounted_line(o, mount) for o in odoms))
    log = read_carmen(p)
    np.testing.assert_allclose(laser_mount(log), mount, atol=1e-8)
    laser, mask = scans_to_points(log)
    robot, mask2 = scans_to_points(log, mount=laser_mount(log))
    c, s = np.cos(0.1), np.sin(0.1)
    np.testing.assert_allclose(robot, laser @ np.array([[c, s], [-s, c]]) + [-0.04, 0.01])
    assert (mask == mask2).all()
    # the same beams seen from the robot's centre: range 2 m from the laser, not from the centre
    assert not np.allclose(np.linalg.norm(robot, axis=-1), 2.0)
    moved = [(0.0, 0.0, 0.0), (1.0, 0.5, 0.7)]
    q = tmp_path / "c.log"
    q.write_text(_mounted_line(moved[0], mount) + _mounted_line(moved[1], (0.3, 0.0, 0.0)))
    assert laser_mount(read_carmen(q)) is None
    # the laser at the odometry pose (the other test logs' lines): zero
    z = tmp_path / "z.log"
    z.write_text(_line(4) + _line(4, pose=(3.0, 1.0, -1.0)))
    np.testing.assert_allclose(laser_mount(read_carmen(z)), 0.0, atol=1e-12)


def test_beam_angles_conventions():
    a = beam_angles(180)
    assert a[0] == pytest.approx(-np.pi / 2) and np.diff(a) == pytest.approx(np.pi / 180)
    b = beam_angles(181)
    assert b[-1] == pytest.approx(np.pi / 2)


@pytest.mark.parametrize(
    "text, msg",
    [
        ("FLASER 4 1 1 1\n", "needs"),
        ("FLASER x 1 1\n", "not an integer"),
        ("FLASER 2 1 nan 0 0 0 0 0 0 1 h 1\n", "not finite"),
        ("FLASER 2 1 abc 0 0 0 0 0 0 1 h 1\n", "not a number"),
        ("ODOM 0 0 0\n", "no FLASER"),
        ("FLASER 2 1 -1 0 0 0 0 0 0 1 h 1\n", "negative"),
    ],
)
def test_malformed(tmp_path, text, msg):
    p = tmp_path / "bad.log"
    p.write_text(text)
    with pytest.raises(DataFormatError, match=msg) as ei:
        read_carmen(p)
    assert ei.value.path == str(p)


def test_missing_file(tmp_path):
    with pytest.raises(DataFormatError, match="does not exist"):
        read_carmen(tmp_path / "none.log")


def test_real_intel_log(data_file):
    log = read_carmen(data_file("lidar", "carmen2d", "intel-corrected.log.gz"))
    assert log.ranges.shape == (910, 180)
    assert np.isfinite(log.poses).all()


def test_raw_fr079_laser_mount(data_file):
    """Raw FR079: the laser sits 4 cm behind the robot's centre on every FLASER line (its
    laser and odometry poses are both wheel odometry); raw Intel's sits at the centre."""
    fr = read_carmen(data_file("lidar", "radish", "fr079.clf.bz2"), max_scans=500)
    np.testing.assert_allclose(laser_mount(fr), [-0.04, 0.0, 0.0], atol=1e-5)
    intel = read_carmen(data_file("lidar", "radish", "intel.clf.bz2"), max_scans=500)
    np.testing.assert_allclose(laser_mount(intel), 0.0, atol=1e-9)
