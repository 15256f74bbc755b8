"""Accuracy on real data: KITTI 00 94->95 (ground truth from the pose file + calibration), small_gicp's
own pair (its reference transform, and small_gicp run on the same input), the whole Intel CARMEN
log pairwise (corrected relative poses), and the ICP odometry over Freiburg 079 (laser only).

The KITTI and small_gicp pairs run through the CLI with default options, as the issue asks.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.cli._common import closing_problems, contract_problems
from jaxslam.cli.main import main
from jaxslam.geometry import between_xytheta
from jaxslam.io.carmen import read_carmen, scans_to_points
from jaxslam.io.trajectory import read_kitti, read_tum
from jaxslam.registration import Cloud, icp_batch, scan_config

TR = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0, 0, 0, 1],
    ]
)


def _err(T_est, T_ref):
    E = np.linalg.inv(T_ref) @ T_est
    ang = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(E[:3, 3])), float(ang)


def _cli_icp(src, tgt, out, *opts):
    assert main(["icp", str(src), str(tgt), "--out", str(out), *opts]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert (out / "overlay.png").stat().st_size > 1000
    return s, np.asarray(s["transform"])


def _small_gicp(src_pts, tgt_pts, kind, voxel=0.25):
    small_gicp = pytest.importorskip("small_gicp")
    sg_t, tree = small_gicp.preprocess_points(
        tgt_pts, downsampling_resolution=voxel, num_neighbors=10
    )
    sg_s, _ = small_gicp.preprocess_points(src_pts, downsampling_resolution=voxel, num_neighbors=10)
    r = small_gicp.align(sg_t, sg_s, tree, registration_type=kind, max_correspondence_distance=1.0)
    return np.asarray(r.T_target_source)


def _kitti_pair(data_file):
    """The KITTI 00 scans 94 and 95 and their ground truth T_94_95 (Velodyne frame)."""
    f94, f95 = (
        data_file("lidar", "kitti00", "000094.bin"),
        data_file("lidar", "kitti00", "000095.bin"),
    )
    P = read_kitti(data_file("lidar", "kitti00", "poses_00_cam0.csv"))
    return f94, f95, np.linalg.inv(TR) @ np.linalg.inv(P[94]) @ P[95] @ TR


def test_kitti_94_95_cli_defaults(data_file, tmp_path):
    from jaxslam.io.pointcloud import read_kitti_bin

    f94, f95, gt = _kitti_pair(data_file)
    s, T = _cli_icp(f95, f94, tmp_path)
    et, er = _err(T, gt)
    print(f"KITTI 94->95: ours {et * 100:.2f} cm {er:.4f} deg, rmse {s['rmse']:.3f}")
    assert s["converged"]
    assert et <= 0.02 and er <= 0.05
    # within 1 cm of small_gicp on the same input (point-to-plane and GICP)
    src, tgt = read_kitti_bin(f95).points, read_kitti_bin(f94).points
    for kind in ("PLANE_ICP", "GICP"):
        Tsg = _small_gicp(src, tgt, kind)
        d_t, d_r = _err(T, Tsg)
        print(
            f"  vs small_gicp {kind}: {d_t * 100:.2f} cm {d_r:.4f} deg; small_gicp vs GT {_err(Tsg, gt)}"
        )
        assert d_t <= 0.01


def test_small_gicp_pair_cli_defaults(data_file, tmp_path, capsys):
    from jaxslam.io.pointcloud import read_ply

    src_f = data_file("lidar", "small_gicp", "source.ply")
    tgt_f = data_file("lidar", "small_gicp", "target.ply")
    Tref = np.loadtxt(data_file("lidar", "small_gicp", "T_target_source.txt"))
    s, T = _cli_icp(src_f, tgt_f, tmp_path)
    # the CLI contract (tests/cli/test_contract.py lists this test as the one that covers "icp")
    assert contract_problems(tmp_path, "icp") == []
    assert closing_problems(capsys.readouterr().out, tmp_path, "icp") == []
    et, er = _err(T, Tref)
    Tsg = _small_gicp(read_ply(src_f).points, read_ply(tgt_f).points, "PLANE_ICP")
    sg_t, sg_r = _err(Tsg, Tref)
    print(
        f"small_gicp pair: ours {et * 100:.2f} cm {er:.3f} deg; small_gicp PLANE_ICP {sg_t * 100:.2f} cm {sg_r:.3f} deg"
    )
    # The fast defaults (point-to-plane at 0.25 m) give ~1.2 cm / ~0.28 deg here, like small_gicp's
    # own PLANE_ICP / GICP at 0.25 m (1.5 cm / 0.15 deg and 0.7 cm / 0.33 deg): the reference is
    # small_gicp's GICP at 0.1 m with 10 neighbours (next test), not ground truth.
    assert s["converged"]
    assert et <= 0.02 and er <= 0.35
    assert _err(T, Tsg)[0] <= 0.01


def test_small_gicp_pair_cli_gicp_reproduces_the_reference(data_file, tmp_path):
    """``jaxslam icp --method gicp --voxel 0.1``: within 1 cm / 0.1 deg of T_target_source.txt,
    and equal to small_gicp's GICP on the same input. The result of this pair moves by ~0.4 deg
    with the number of covariance neighbours (small_gicp's own GICP: 0.06 deg with 10, 0.42
    with 20) and needs the exact neighbour search: correspondences up to 1 m apart matter."""
    from jaxslam.io.pointcloud import read_ply

    src_f = data_file("lidar", "small_gicp", "source.ply")
    tgt_f = data_file("lidar", "small_gicp", "target.ply")
    Tref = np.loadtxt(data_file("lidar", "small_gicp", "T_target_source.txt"))
    s, T = _cli_icp(src_f, tgt_f, tmp_path, "--method", "gicp", "--voxel", "0.1")
    et, er = _err(T, Tref)
    Tsg = _small_gicp(read_ply(src_f).points, read_ply(tgt_f).points, "GICP", voxel=0.1)
    d_t, d_r = _err(T, Tsg)
    print(
        f"small_gicp pair, gicp 0.1 m: ours {et * 100:.3f} cm {er:.4f} deg; vs small_gicp GICP {d_t * 100:.4f} cm {d_r:.4f} deg"
    )
    assert s["converged"]
    assert et <= 0.01 and er <= 0.1
    assert d_t <= 1e-3 and d_r <= 0.01


def test_kitti_94_95_cli_gicp_equals_small_gicp(data_file, tmp_path):
    from jaxslam.io.pointcloud import read_kitti_bin

    f94, f95, gt = _kitti_pair(data_file)
    s, T = _cli_icp(f95, f94, tmp_path, "--method", "gicp")
    et, er = _err(T, gt)
    Tsg = _small_gicp(read_kitti_bin(f95).points, read_kitti_bin(f94).points, "GICP")
    d_t, d_r = _err(T, Tsg)
    print(
        f"KITTI 94->95 gicp: ours {et * 100:.2f} cm {er:.4f} deg; vs small_gicp GICP {d_t * 100:.4f} cm {d_r:.4f} deg"
    )
    assert s["converged"]
    assert et <= 0.02 and er <= 0.05
    assert d_t <= 1e-3 and d_r <= 0.01


def test_kitti_gicp_library_equals_small_gicp_float64(data_file):
    """``lidar_config(0.25, "gicp")`` under small_gicp's stopping rule on the KITTI pair, both
    given the same downsampled float64 points, small_gicp called as its API does for a new pair
    (PointCloud, KdTree of the target, its own 10-neighbour covariances): the same transform
    (exact KD-tree neighbours on both sides) to 1e-5 m / 1e-4 deg, and within 2 cm of the
    ground truth."""
    small_gicp = pytest.importorskip("small_gicp")
    from jaxslam.io.pointcloud import read_kitti_bin
    from jaxslam.registration import icp, lidar_config, prepare_target, voxel_downsample

    f94, f95, gt = _kitti_pair(data_file)
    down = jax.jit(voxel_downsample, static_argnums=3)  # one program for both clouds
    ds = [down(jnp.asarray(read_kitti_bin(f).points), None, 0.25, 24576) for f in (f94, f95)]
    (tp, tm), (sp, sm) = ((np.asarray(d.points), np.asarray(d.mask)) for d in ds)
    assert tp.dtype == np.float64
    T = small_gicp.PointCloud(tp[tm])
    S = small_gicp.PointCloud(sp[sm])
    tree = small_gicp.KdTree(T)
    small_gicp.estimate_covariances(T, tree, num_neighbors=10)
    small_gicp.estimate_covariances(S, num_neighbors=10)
    Tsg = np.asarray(
        small_gicp.align(
            T, S, tree, registration_type="GICP", max_correspondence_distance=1.0
        ).T_target_source
    )
    cfg = lidar_config(
        0.25,
        "gicp",
        1.0,
        max_iterations=20,
        translation_eps=1e-3,
        rotation_eps=float(np.radians(0.1)),
    )
    tg = jax.jit(lambda p, m: prepare_target(Cloud(p, m), cfg))(jnp.asarray(tp), jnp.asarray(tm))
    r = jax.jit(lambda s, m, t: icp(Cloud(s, m), t, None, cfg))(
        jnp.asarray(sp), jnp.asarray(sm), tg
    )
    Tours = np.asarray(r.transform.as_matrix())
    d_t, d_r = _err(Tours, Tsg)
    et, er = _err(Tours, gt)
    print(
        f"KITTI gicp library: vs small_gicp {d_t:.2e} m {d_r:.2e} deg; vs GT {et * 100:.2f} cm {er:.4f} deg"
    )
    assert bool(r.converged)
    assert d_t <= 1e-5 and d_r <= 1e-4
    assert et <= 0.02 and er <= 0.05


@pytest.fixture(scope="module")
def intel(data_file):
    log = read_carmen(data_file("lidar", "carmen2d", "intel-corrected.log.gz"))
    pts, mask = scans_to_points(log)
    return log, pts, mask


def test_intel_consecutive_pairs_batched(intel):
    log, pts, mask = intel
    gt = np.asarray(between_xytheta(jnp.asarray(log.poses[:-1]), jnp.asarray(log.poses[1:])))
    a0, inc = float(log.angles[0]), float(log.angles[1] - log.angles[0])
    cfg = scan_config(a0, inc, max_correspondence_distance=1.0)
    r = jax.jit(lambda s, sm, t, tm: icp_batch(Cloud(s, sm), Cloud(t, tm), None, cfg))(
        pts[1:], mask[1:], pts[:-1], mask[:-1]
    )
    est = np.concatenate(
        [
            np.asarray(r.transform.translation()),
            np.asarray(r.transform.rotation().as_radians())[:, None],
        ],
        1,
    )
    et = np.linalg.norm(est[:, :2] - gt[:, :2], axis=1)
    er = np.degrees(np.abs((est[:, 2] - gt[:, 2] + np.pi) % (2 * np.pi) - np.pi))
    motion_t = np.median(np.linalg.norm(gt[:, :2], axis=1))
    motion_r = np.degrees(np.median(np.abs(gt[:, 2])))
    print(
        f"Intel {len(gt)} pairs (identity init): error median {np.median(et):.4f} m {np.median(er):.3f} deg, "
        f"p75 {np.percentile(et, 75):.3f} m {np.percentile(er, 75):.2f} deg; motion median {motion_t:.3f} m {motion_r:.1f} deg"
    )
    assert np.all(np.isfinite(est))
    # an identity "registration" has the median motion as its error (0.67 m, 21.8 deg)
    assert np.median(et) < 0.08 and np.median(er) < 1.2


def test_odometry_cli_freiburg079_laser_only(data_file, tmp_path):
    """``jaxslam odometry LOG`` on the first 250 scans (laser only); the log's corrected poses are
    used for the relative pose error only."""
    log_f = data_file("lidar", "carmen2d", "freiburg-079-corrected.log.gz")
    assert (
        main(
            ["odometry", str(log_f), "--max-scans", "250", "--chunk", "125", "--out", str(tmp_path)]
        )
        == 0
    )
    s = json.loads((tmp_path / "summary.json").read_text())
    assert (tmp_path / "trajectory.png").stat().st_size > 1000
    print(
        f"FR079 250 scans: RPE median {s['rpe_translation_median_m']:.4f} m {s['rpe_rotation_median_deg']:.3f} deg"
    )
    # a registration that returns no motion has the median motion (0.10 m) as its error
    assert s["rpe_translation_median_m"] < 0.03 and s["rpe_rotation_median_deg"] < 0.3
    assert s["converged_fraction"] > 0.9
    file_interface = pytest.importorskip("evo.tools.file_interface")
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "trajectory.tum"))
    assert traj.num_poses == 250
    # independent check of the RPE from the file (evo's poses vs the log)
    xy = traj.positions_xyz[:, :2]
    log = read_carmen(log_f, max_scans=250)
    step_est = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    step_ref = np.linalg.norm(np.diff(log.poses[:, :2], axis=0), axis=1)
    assert np.median(np.abs(step_est - step_ref)) < 0.03


def test_cli_errors(tmp_path):
    bad = tmp_path / "a.xyz"
    bad.write_text("1 2 3\n")
    assert main(["icp", str(bad), str(bad), "--out", str(tmp_path / "o")]) == 2
    assert main(["odometry", str(tmp_path / "missing.log"), "--out", str(tmp_path / "o")]) == 2


def test_odometry_cli_ctrl_c_writes_what_was_done(data_file, tmp_path, ctrl_c_at_update):
    """A SIGINT after the first chunk: the run stops there and writes its 125 poses, exit 0."""
    log_f = data_file("lidar", "carmen2d", "freiburg-079-corrected.log.gz")
    ctrl_c_at_update(1)
    argv = ["odometry", str(log_f), "--max-scans", "500", "--chunk", "125", "--out", str(tmp_path)]
    assert main(argv) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["interrupted"] is True and s["scans"] == 125
    t, _ = read_tum(tmp_path / "trajectory.tum")
    assert len(t) == 125
    assert (tmp_path / "trajectory.png").stat().st_size > 1000
