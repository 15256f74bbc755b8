from __future__ import annotations

import gzip

import numpy as np
import pytest

from jaxslam.errors import DataFormatError
from jaxslam.io.carmen import beam_angles, read_carmen, scans_to_points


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
