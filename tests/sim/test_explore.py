"""Frontier exploration of the emulator's robot: it covers a generated world and stops, keeps off
the walls, and the walls it saw are checked by an independent ray count from its true poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from jaxslam.cli.main import main
from jaxslam.errors import ConfigError
from jaxslam.io.mapserver import FREE, OCCUPIED, write_map
from jaxslam.pipelines.map_metrics import seen_world_cells
from jaxslam.sim.explore import Explorer
from jaxslam.sim.gridworld import clearance_map, generate_world
from jaxslam.sim.laser import LiveWorld


@pytest.fixture(scope="module")
def world():
    return generate_world(5, width=10.0, height=7.0, min_room=2.6, pillars=2)


@pytest.fixture(scope="module")
def explored(world):
    scene = LiveWorld(world, explore=True, seed=2, people=0, warm=False)
    poses = []
    for _ in range(2500):
        poses.append(scene.next_revolution()[2])
        if scene.route_done:
            break
    return scene, np.asarray(poses)


def test_exploration_covers_the_world_and_stops(world, explored):
    scene, poses = explored
    ex = scene.explorer
    assert scene.route_done and ex.finished
    assert len(ex.goals) >= 4  # several rooms: several frontiers
    assert ex.coverage(scene.start) > 0.97
    # independent: the walls bordering the robot's free space, counted hit by at least one of
    # 360 noise-free beams from every 5th true pose (jax ray caster, not the explorer's marking)
    free = np.asarray(world.data) == FREE
    lab, _ = ndimage.label(free)
    c = np.floor(scene.start[:2] / world.resolution).astype(int)
    room = lab == lab[c[1], c[0]]
    border = ndimage.binary_dilation(room, np.ones((3, 3), bool)) & (
        np.asarray(world.data) == OCCUPIED
    )
    hit = seen_world_cells(world, poses[::5], min_hits=1)
    assert (hit & border).sum() / border.sum() > 0.9
    # a robot that stood still sees much less: the bound above can fail
    still = seen_world_cells(world, poses[:1], min_hits=1)
    assert (still & border).sum() / border.sum() < 0.6
    # the robot (0.2 m radius) kept off the walls: cell-centre distance, less one cell of
    # controller overshoot
    cl = clearance_map(world)
    cell = np.floor(poses[:, :2] / world.resolution).astype(int)
    assert cl[cell[:, 1], cell[:, 0]].min() >= 0.2 - world.resolution
    # after the last frontier it stands still
    np.testing.assert_allclose(poses[-1], scene.next_revolution()[2], atol=1e-6)


def test_explore_refusals(world, tmp_path, capsys):
    with pytest.raises(ConfigError, match="exclude"):
        LiveWorld(world, explore=True, route=np.array([[1.0, 1.0]]), warm=False)
    with pytest.raises(ConfigError, match="stand_off"):
        Explorer(world, stand_off=2.0)
    write_map(tmp_path / "w", world.data, world.resolution, world.origin)
    assert main(["lidar", "emulate", "--world", str(tmp_path / "w.yaml"), "--explore",
                 "--route", str(tmp_path / "r.csv")]) == 2  # fmt: skip
    assert "exclude each other" in capsys.readouterr().err
    assert main(["lidar", "emulate", "--explore"]) == 2
    assert "need --world" in capsys.readouterr().err
