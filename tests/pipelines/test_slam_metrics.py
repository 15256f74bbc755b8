"""Relations evaluator on a constructed case, and the relations reader."""

from __future__ import annotations

import numpy as np
import pytest

from jaxslam.errors import ConfigError, DataFormatError
from jaxslam.io.relations import read_relations
from jaxslam.pipelines.slam_metrics import ate_se2, poses_at_stamps, relations_error


def test_constructed_case(tmp_path):
    # a trajectory along x with heading 90 deg; the relations state the motion in the t1 frame
    stamps = np.arange(5, dtype=float)
    poses = np.stack([stamps, np.zeros(5), np.full(5, np.pi / 2)], -1)
    # exact relation 0 -> 2: 2 m to the robot's right (its -y) with no turn; two others perturbed
    (tmp_path / "r.relations").write_text(
        "0 2 0 -2 0 0 0 0\n"
        "1 4 0.1 -3 0 0 0 0\n"  # 0.1 m error along x of the t1 frame
        "2 3 0 -1 0 0 0 0.0174532925\n"  # 1 deg rotation error
    )
    rel = read_relations(tmp_path / "r.relations")
    r = relations_error(stamps, poses, rel.t1, rel.t2, rel.delta)
    np.testing.assert_allclose(r.translation, [0.0, 0.1, 0.0], atol=1e-9)
    np.testing.assert_allclose(r.rotation, [0.0, 0.0, 1.0], atol=1e-6)
    assert r.translation_mean == pytest.approx(0.1 / 3)
    assert r.translation_std == pytest.approx(np.std([0, 0.1, 0]))
    assert r.rotation_mean == pytest.approx(1 / 3, rel=1e-6) and r.used == 3


def test_lookup_by_stamp_nearest_and_interpolated():
    stamps = np.array([0.0, 1.0, 2.0])
    poses = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0.4]])
    p, ok = poses_at_stamps(stamps, poses, np.array([1.05, 1.5, 9.0]), tolerance=0.1)
    np.testing.assert_allclose(p[0], poses[1])  # within 0.1 s -> nearest
    np.testing.assert_allclose(p[1], [2.0, 0.0, 0.2])  # halfway -> interpolated
    assert ok.tolist() == [True, True, False]
    # unsorted stamps (as in the raw Intel log) are sorted before the lookup
    p2, _ = poses_at_stamps(stamps[::-1], poses[::-1], np.array([1.5]), tolerance=0.1)
    np.testing.assert_allclose(p2[0], [2.0, 0.0, 0.2])
    with pytest.raises(ConfigError):
        relations_error(stamps, poses, np.array([10.0]), np.array([11.0]), np.zeros((1, 3)))


def test_ate_invariant_to_rigid_motion():
    rng = np.random.default_rng(1)
    ref = np.cumsum(rng.normal(size=(50, 2)), 0)
    c, s = np.cos(0.7), np.sin(0.7)
    est = ref @ np.array([[c, s], [-s, c]]) + [3.0, -2.0]
    assert ate_se2(est, ref) < 1e-9
    assert ate_se2(est + rng.normal(scale=0.1, size=est.shape), ref) == pytest.approx(0.1, rel=0.4)


def test_bad_relations(tmp_path):
    (tmp_path / "a.relations").write_text("0 1 0 0 0.5 0 0 0\n")
    with pytest.raises(DataFormatError, match="3D"):
        read_relations(tmp_path / "a.relations")
    (tmp_path / "b.relations").write_text("0 1 0 0\n")
    with pytest.raises(DataFormatError, match="columns"):
        read_relations(tmp_path / "b.relations")


def test_wheel_odometry_baseline(data_file):
    from jaxslam.io.carmen import read_carmen

    log = read_carmen(data_file("lidar", "radish", "fr079.clf.bz2"))
    rel = read_relations(data_file("lidar", "relations", "fr079.relations"))
    r = relations_error(log.timestamps, log.odom, rel.t1, rel.t2, rel.delta)
    assert r.used == len(rel) == 1685
    # the benchmark's raw odometry is metres off on relations that cross loops
    assert 3.0 < r.translation_mean < 15.0 and r.rotation_mean > 10.0


def test_loop_precision_on_a_constructed_case():
    """Three accepted loops over reference poses: one right (scans near, relative pose exact), one
    near but with a wrong relative pose (0.5 m off), one between scans 10 m apart matched as if
    they were 0.1 m apart (a false loop)."""
    from jaxslam.geometry import between_poses
    from jaxslam.pipelines.slam_metrics import loop_precision

    ref = np.array([[0, 0, 0], [1, 0, 0.1], [2, 0, 0.2], [10, 0, 0], [0.5, 0.5, 1.0]], float)
    keyframes = np.array([0, 2, 3, 4])  # keyframe k is scan keyframes[k]
    edges = np.array([[0, 3], [1, 3], [0, 2]])  # (candidate, query) keyframes
    exact = between_poses(ref[0], ref[4])
    near_wrong = between_poses(ref[2], ref[4]) + np.array([0.5, 0.0, 0.0])
    far = np.array([0.1, 0.0, 0.0])  # a look-alike place: matched as if nearly on top
    m = loop_precision(keyframes, edges, np.stack([exact, near_wrong, far]), ref)
    assert m["loops_precision"] == pytest.approx(2 / 3)  # scans 0-4 and 2-4 within 3 m, 0-3 not
    assert m["loops_pose_precision"] == pytest.approx(1 / 3)  # only the exact one
    assert loop_precision(keyframes, np.zeros((0, 2), int), np.zeros((0, 3)), ref) == {
        "loops_precision": None, "loops_pose_precision": None,
    }  # fmt: skip
