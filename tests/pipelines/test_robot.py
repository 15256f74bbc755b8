"""The robot loop (``jaxslam demo``, the README's first command): one run, its files checked
against the simulator's truth by independent code (NumPy ATE from the CSVs, the map IoU from the
written map_server files, the planned path against the true world by scipy's distance
transform), and its bad input refused."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from jaxslam.cli._common import contract_problems
from jaxslam.cli.main import main
from jaxslam.io.mapserver import FREE, OCCUPIED, read_map
from jaxslam.pipelines.map_metrics import map_iou

FILES = ("demo.png", "map.pgm", "map.yaml", "world.pgm", "world.yaml", "trajectory.csv",
         "trajectory.tum", "truth.csv", "path.csv", "graph.g2o", "map.png", "loops.png")  # fmt: skip


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--out", str(out)]) == 0
    return out, json.loads((out / "summary.json").read_text())


def test_demo_maps_drives_plans_and_tracks(demo):
    out, s = demo
    # the CLI contract (tests/cli/test_contract.py lists this test as the one that covers "demo")
    assert contract_problems(out, "demo") == []
    assert sorted(o["path"] for o in s["outputs"]) == sorted(FILES)
    for f in FILES:
        assert (out / f).stat().st_size > 0, f
    assert (out / "demo.png").stat().st_size > 50_000
    assert s["scans_processed"] == s["scans"] == 300 and s["route_done"] and s["truth_path_m"] > 5.0
    world, m = read_map(out / "world.yaml"), read_map(out / "map.yaml")
    truth = np.loadtxt(out / "truth.csv", delimiter=",", skiprows=1)
    traj = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    ref = truth[traj[:, 0].astype(int), 2:5]
    # the trajectory is in the world frame (known first pose): ATE without any alignment
    ate = math.sqrt(np.mean(np.sum((traj[:, 2:4] - ref[:, :2]) ** 2, axis=1)))
    assert ate == pytest.approx(s["ate_m"], abs=1e-5)
    assert ate < 0.1  # measured 0.059 m over 7.8 m driven
    np.testing.assert_allclose(traj[0, 2:], truth[0, 2:], atol=2e-6)
    # the map from its files, scored against the world cells seen from the keyframes' true poses
    iou = map_iou(m, world, truth[s["keyframe_scans"], 2:5])
    assert iou == pytest.approx(s["map_iou"], abs=1e-9) and iou >= 0.8  # measured 0.958
    # the path: from the last SLAM pose to the goal, 8-connected steps, on free cells of the SLAM
    # map, and at least the robot radius (0.25 m, less half a cell) from every true wall
    path = np.loadtxt(out / "path.csv", delimiter=",", skiprows=1)
    r = m.resolution
    assert np.linalg.norm(path[0] - traj[-1, 2:4]) <= r * 0.71 + 1e-6
    assert np.linalg.norm(path[-1] - s["goal"]) <= r * 0.71 + 1e-6
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= r * math.sqrt(2) + 1e-5
    assert steps.sum() == pytest.approx(s["path_length_m"], abs=1e-4)
    assert steps.sum() >= np.linalg.norm(path[-1] - path[0])
    cm = np.floor((path - np.asarray(m.origin[:2])) / r).astype(int)
    assert (m.data[cm[:, 1], cm[:, 0]] == FREE).all()
    clear = distance_transform_edt(world.data != OCCUPIED) * world.resolution
    cw = np.floor((path - np.asarray(world.origin[:2])) / world.resolution).astype(int)
    assert clear[cw[:, 1], cw[:, 0]].min() >= 0.25 - 0.5 * world.resolution
    # people: far better than a tracker that reports no one (OSPA c at every scan with a walker)
    assert s["people"] == 3 and s["visible_people_mean"] > 0.5
    assert s["ospa_m"] < 0.5 * s["ospa_no_estimates_m"]  # measured 0.28 vs 0.9
    assert s["cardinality_error"] < 1.0


def test_demo_refuses_bad_input(tmp_path, capsys):
    assert main(["demo", "--people", "9", "--out", str(tmp_path / "a")]) == 2
    assert "people must be 0-8" in capsys.readouterr().err
    assert main(["demo", "--scans", "5", "--out", str(tmp_path / "b")]) == 2
    assert "scans >= 20" in capsys.readouterr().err
