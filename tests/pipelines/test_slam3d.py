"""3D SLAM on a simulated street drive, against KISS-ICP on the same frames; the CLI on a folder of
KITTI scans written by ``jaxslam sim street``; the metrics on constructed cases."""

import json

import numpy as np
import pytest

from jaxslam.geometry import invert_transforms
from jaxslam.pipelines.slam3d import (
    HeightMap,
    Slam3DConfig,
    ate_se3,
    loop_precision_se3,
    run_slam3d,
    segment_drift,
)
from jaxslam.sim.lidar3d import Lidar3DConfig, StreetConfig, street_sequence

# a loop round block (1, 1) of a grid of small blocks (12 m, one building each: the suite's time),
# then its first street again in the same direction; benchmarks/slam3d.py drives the default
# 30 m blocks with reverse revisits too
ROUTE = ((1, 1), (2, 1), (2, 2), (1, 2), (1, 1), (2, 1))
STREETS = StreetConfig(block=12.0, lots=1)


def _se3(yaw, t):
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:3, 3] = t
    return T


def test_metrics_on_constructed_cases():
    ref = np.stack([_se3(0.01 * k, [k, 0.5 * k, 0.0]) for k in range(120)])
    # a rigid motion of the whole trajectory: ATE 0, drift 0
    G = _se3(0.7, [3.0, -2.0, 1.0])
    moved = G[None] @ ref
    assert ate_se3(moved, ref) < 1e-9
    d = segment_drift(moved, ref)
    assert d["drift_translation_pct"] < 1e-9 and d["drift_rotation_deg_per_m"] < 1e-9
    # a 1 % scale error of every step: translation drift 1 % over every segment, no rotation drift
    scaled = ref.copy()
    scaled[:, :3, 3] *= 1.01
    d = segment_drift(scaled, ref, lengths=(20.0,))
    assert d["drift_translation_pct"] == pytest.approx(1.0, rel=1e-6)
    assert d["drift_rotation_deg_per_m"] < 1e-9
    # a constant offset of 0.3 m in z on every other pose: ATE sqrt(mean(e^2)) after alignment
    bumped = ref.copy()
    bumped[::2, 2, 3] += 0.3
    assert ate_se3(bumped, ref) == pytest.approx(0.15, rel=1e-3)
    # loop precision: one right and one wrong measurement
    edges = np.array([[0, 100], [5, 110]])
    meas = np.stack(
        [
            invert_transforms(ref[0]) @ ref[100],
            invert_transforms(ref[5]) @ ref[110] @ _se3(0.0, [1.0, 0, 0]),
        ]
    )
    assert loop_precision_se3(edges, meas, ref) == 0.5


def test_heightmap_occupancy_of_a_box():
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-10, 10, (4000, 2)), np.full(4000, -1.8)]
    wall = np.c_[rng.uniform(2, 3, 500), rng.uniform(-1, 1, 500), rng.uniform(-1.8, 2, 500)]
    h = HeightMap.from_points(np.concatenate([ground, wall]), 0.5)
    assert h.ground == pytest.approx(-1.8)
    m = h.occupancy(0.5)
    from jaxslam.io.mapserver import OCCUPIED

    ys, xs = np.nonzero(m.data == OCCUPIED)
    cx = m.origin[0] + (xs + 0.5) * m.resolution
    cy = m.origin[1] + (ys + 0.5) * m.resolution
    assert len(xs) >= 6
    assert np.all((cx > 1.9) & (cx < 3.1) & (np.abs(cy) < 1.1))


@pytest.fixture(scope="module")
def drive():
    # 7.5 Hz at up to 10 m/s, a 32-ring sensor with 256 azimuths: 201 scans (10 Hz gives 268
    # scans and the same verdicts; 5 Hz gave 8 loops, below the floor of 10)
    return street_sequence(
        0, route=ROUTE, street=STREETS, lidar=Lidar3DConfig(azimuths=256), rate=7.5
    )


def _kiss(seq):
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    cfg = load_config(None)
    cfg.data.max_range = 80.0
    cfg.data.deskew = False  # instantaneous simulated revolutions
    cfg.mapping.voxel_size = cfg.data.max_range / 100.0
    odo = KissICP(cfg)
    out = []
    for k in range(len(seq.poses)):
        f = seq.points[k][seq.mask[k]].astype(np.float64)
        odo.register_frame(f, np.zeros(len(f)))
        out.append(odo.last_pose.copy())
    return np.asarray(out)


def test_odometry_no_worse_than_kiss_icp_and_loops_better_than_both(drive):
    seq = drive
    ref = invert_transforms(seq.poses[0])[None] @ seq.poses
    res = run_slam3d(
        seq.points.astype(np.float64),
        seq.mask,
        seq.timestamps,
        # one Scan Context and one nearest candidate per query (the default tries two of each):
        # half the verification time; measured 11 of 40 accepted, all right
        Slam3DConfig(loops="both", sc_candidates=1, search_candidates=1),
        reference=seq.poses,
    )
    kiss = _kiss(seq)
    k_drift = segment_drift(kiss, ref)["drift_translation_pct"]
    k_ate = ate_se3(kiss, ref)
    m = res.summary()
    assert m["frontend_drift_translation_pct"] <= k_drift
    # loops: many, right, and the closed trajectory better than either odometry
    assert m["loops_accepted"] >= 10
    assert m["loop_precision"] >= 0.95
    assert m["ate_m"] < 0.9 * min(
        m["frontend_ate_m"], k_ate
    )  # measured: 0.011 m, 0.71 of ours (0.015 m), 0.09 of KISS-ICP's (0.115 m)
    # measured 0.067 % against 0.079 % (ours) and 0.564 % (KISS-ICP)
    assert m["drift_translation_pct"] < min(m["frontend_drift_translation_pct"], k_drift)
    # every scan gets a pose, keyframes are a subset, the map covers the route
    assert res.poses.shape == (len(seq.poses), 4, 4)
    assert np.all(np.diff(res.keyframes) > 0) and res.keyframes[0] == 0
    occ = res.heightmap.occupancy(0.5)
    assert (occ.data == 100).sum() > 500


def test_cli_sim_street_then_slam_on_the_folder(tmp_path, capsys):
    from jaxslam.cli.main import main
    from jaxslam.io.g2o import read_g2o
    from jaxslam.io.mapserver import read_map
    from jaxslam.io.trajectory import read_kitti

    scans = tmp_path / "street"
    argv = ["sim", "street", "--scans", "30", "--azimuths", "256", "--out", str(scans)]
    assert main(argv) == 0
    assert len(list(scans.glob("*.bin"))) == 30
    truth = read_kitti(scans / "poses.txt")
    np.testing.assert_allclose(truth[0], np.eye(4), atol=1e-9)
    out = tmp_path / "out"
    rc = main(["slam", str(scans), "--reference", "--loops", "none", "--out", str(out)])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    for k in (
        "scans",
        "keyframes",
        "loops_accepted",
        "time_s",
        "compile_s",
        "realtime_factor",
        "ate_m",
    ):
        assert k in s, k
    assert s["scans"] == 30 and s["loops_accepted"] == 0
    assert s["ate_m"] < 0.3  # 30 scans, 30 m of odometry
    est = read_kitti(out / "trajectory.kitti")
    assert est.shape == (30, 4, 4)
    assert np.linalg.norm(est[-1, :3, 3] - truth[29, :3, 3]) < 0.5
    g = read_g2o(out / "graph.g2o")
    assert g.dim == 3 and g.num_poses == s["keyframes"]
    m = read_map(out / "map.yaml")
    assert (np.asarray(m.data) == 100).any()
    for f in ("trajectory.tum", "trajectory.csv", "map.ply", "heightmap.png"):
        assert (out / f).stat().st_size > 0
    # a 2D-only flag on a folder is a named error before anything runs
    capsys.readouterr()
    assert main(["slam", str(scans), "--odometry", "wheel", "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "ConfigError" in err and "folder of 3D scans" in err
    assert not (tmp_path / "o2").exists()
