"""A batch of SLAM front-end runs: vmapped, sharded over a forced 4-device CPU mesh, and equal to
the pipeline's own run of each."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from jaxslam.errors import ConfigError


def test_sharded_batch_equals_unsharded_and_the_pipeline(data_file, on_forced_devices):
    """4 seeds of the simulated odometry on the first 40 ACES scans: the batch sharded over 4
    devices (one run each) equals each run's unsharded result, ``run_slam``'s front-end poses
    and keyframes without loops (the pipeline's chunked, host-driven path; one compilation
    serves the four runs). Without a mesh the batch is the same vmapped function, unsharded."""
    f = data_file("lidar", "carmen2d", "aces-corrected.log.gz")
    code = textwrap.dedent(
        f"""
        import dataclasses, json, jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        from jax.sharding import Mesh
        from jaxslam.io.carmen import read_carmen, scans_to_points
        from jaxslam.pipelines.slam import SlamConfig, frontend_config, run_slam, scan_spacing
        from jaxslam.pipelines.slam_batch import frontend_batch
        from jaxslam.sim.odometry import noisy_odometry
        assert len(jax.devices()) == 4
        log = read_carmen({str(f)!r}, max_scans=40)
        cfg = SlamConfig(loops="none", prior_weights=(3.0, 3.0))
        pts, mask = scans_to_points(log, max_range=cfg.max_range, min_range=cfg.min_range)
        odo = np.stack([noisy_odometry(log.poses, seed=s) for s in range(4)])
        B = 4
        P, M = np.repeat(pts[None], B, 0), np.repeat(mask[None], B, 0)
        # ~1 m apart: as the pipeline, every search's pose taken (no margin)
        fcfg = frontend_config(cfg, log.ranges.shape[1], scan_spacing(odo[0]))
        assert fcfg.search_margin is None
        from jaxslam.registration.correlative import CorrelativeParams
        params = CorrelativeParams.default(np.float64)._replace(
            prior_translation=np.float64(3.0), prior_rotation=np.float64(3.0))
        mesh = Mesh(np.array(jax.devices()), ("runs",))
        a = frontend_batch(P, M, odo, fcfg, params, mesh=mesh)
        runs = [run_slam(dataclasses.replace(log, odom=odo[b]), cfg, build_map=False) for b in range(B)]
        print(json.dumps({{
            "shards": len(a.pose.sharding.device_set),
            "sharded_vs_pipeline": max(
                float(np.max(np.abs(np.asarray(a.pose[b]) - r.frontend_poses))) for b, r in enumerate(runs)),
            "keyframes_vs_pipeline": [
                int(np.asarray(a.keyframe[b]).sum()) - len(r.keyframes) for b, r in enumerate(runs)],
            "runs_differ": float(np.max(np.abs(np.asarray(a.pose[1]) - np.asarray(a.pose[0])))),
        }}))
        """
    )
    res = on_forced_devices(code)
    assert res["shards"] == 4
    assert res["sharded_vs_pipeline"] < 1e-9 and res["keyframes_vs_pipeline"] == [0, 0, 0, 0]
    assert res["runs_differ"] > 1e-3  # the seeds' odometry differs, and so do the runs


def test_batch_validation():
    import jax
    from jax.sharding import Mesh

    from jaxslam.pipelines._slam_frontend import FrontEndConfig
    from jaxslam.pipelines.slam_batch import frontend_batch

    cfg = FrontEndConfig(beams=8)
    P, M, odo = np.zeros((3, 5, 8, 2)), np.ones((3, 5, 8), bool), np.zeros((3, 5, 3))
    with pytest.raises(ConfigError, match=r"\(B, S, N, 2\)"):
        frontend_batch(P[0], M, odo, cfg)
    with pytest.raises(ConfigError, match="mask"):
        frontend_batch(P, M[:, :4], odo, cfg)
    with pytest.raises(ConfigError, match="at least 2 scans"):
        frontend_batch(P[:, :1], M[:, :1], odo[:, :1], cfg)
    with pytest.raises(ConfigError, match="beams"):
        frontend_batch(P, M, odo, FrontEndConfig(beams=9))
    mesh = Mesh(np.array(jax.devices()[:1]), ("runs",))
    with pytest.raises(ConfigError, match="axis"):
        frontend_batch(P, M, odo, cfg, mesh=mesh, axis="x")
