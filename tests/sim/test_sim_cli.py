"""``jaxslam sim world``: the files it writes are the generator's world."""

from __future__ import annotations

import json

import numpy as np

from jaxslam.cli.main import main
from jaxslam.io.mapserver import read_map
from jaxslam.sim.gridworld import free_components, generate_world, read_people


def test_sim_world_writes_the_generated_world(tmp_path, capsys):
    out = tmp_path / "w"
    assert main(["sim", "world", "--seed", "7", "--people", "3", "--out", str(out)]) == 0
    m = read_map(out / "world.yaml")
    ref = generate_world(7)
    np.testing.assert_array_equal(m.data, ref.data)
    assert m.resolution == ref.resolution and tuple(m.origin) == ref.origin
    assert free_components(m)[1] == 1
    ppl = read_people(out / "people.json")
    assert ppl.position.shape == (3, 2)
    s = json.loads((out / "summary.json").read_text())
    assert {"command", "version", "inputs", "outputs", "time_s"} <= set(s)
    assert s["command"] == "sim world" and s["inputs"]["seed"] == 7 and s["free_components"] == 1
    assert (out / "world.png").stat().st_size > 0
    # bad input is a named error before anything is written
    assert (
        main(["sim", "world", "--seed", "1", "--resolution", "0", "--out", str(tmp_path / "x")])
        == 2
    )
    assert "ConfigError" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
