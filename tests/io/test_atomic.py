"""Atomic output: an interrupted write leaves the previous file whole and no temporary behind."""

from __future__ import annotations

import numpy as np
import pytest

from jaxslam.io.atomic import atomic_path, write_text_atomic
from jaxslam.io.mapserver import read_map, write_map
from jaxslam.io.trajectory import read_tum, write_tum


class Interrupted(Exception):
    pass


def test_interrupted_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "summary.json"
    write_text_atomic(target, '{"a": 1}\n')
    with pytest.raises(Interrupted), atomic_path(target) as tmp:
        tmp.write_text('{"a": 2, "trunc')  # half written, then the run is interrupted
        raise Interrupted
    assert target.read_text() == '{"a": 1}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_keyboard_interrupt_is_cleaned_up_too(tmp_path):
    target = tmp_path / "map.pgm"
    with pytest.raises(KeyboardInterrupt), atomic_path(target) as tmp:
        tmp.write_bytes(b"P5\n")
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_suffix_kept_for_writers_that_choose_by_suffix(tmp_path):
    target = tmp_path / "scans.npz"
    with atomic_path(target) as tmp:
        assert tmp.suffix == ".npz" and tmp.parent == tmp_path
        np.savez_compressed(tmp, a=np.arange(3))  # would append ".npz" to another suffix
    with np.load(target, allow_pickle=False) as z:
        np.testing.assert_array_equal(z["a"], np.arange(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scans.npz"]


def test_writers_round_trip_through_the_atomic_path(tmp_path):
    data = np.zeros((4, 5), np.int8)
    data[1, 2] = 100
    data[3] = -1
    pgm, yml = write_map(tmp_path / "map", data, 0.05, (1.0, 2.0, 0.0))
    m = read_map(yml)
    np.testing.assert_array_equal(m.data, data)
    t = np.arange(3.0)
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = t
    write_tum(tmp_path / "trajectory.tum", t, poses)
    t2, p2 = read_tum(tmp_path / "trajectory.tum")
    np.testing.assert_allclose(p2, poses, atol=1e-9)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.pgm", "map.yaml", "trajectory.tum"]
