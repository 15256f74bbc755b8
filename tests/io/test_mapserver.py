"""map_server PGM + YAML: round trip and a hand-written map read correctly."""

from __future__ import annotations

import numpy as np
import pytest

from jaxslam.errors import DataFormatError
from jaxslam.io.mapserver import FREE, OCCUPIED, UNKNOWN, read_map, write_map


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    data = rng.choice(np.array([FREE, OCCUPIED, UNKNOWN], np.int8), size=(7, 11))
    pgm, yml = write_map(tmp_path / "m", data, 0.05, (-1.5, 2.25, 0.0))
    m = read_map(yml)
    np.testing.assert_array_equal(m.data, data)
    assert m.resolution == pytest.approx(0.05) and m.origin == pytest.approx((-1.5, 2.25, 0.0))
    raw = pgm.read_bytes()
    body = np.frombuffer(raw[-77:], np.uint8).reshape(7, 11)
    # top image row is the largest y (last row of data); pixel values 0 / 254 / 205
    lut = {FREE: 254, OCCUPIED: 0, UNKNOWN: 205}
    np.testing.assert_array_equal(body[0], [lut[int(v)] for v in data[-1]])


def test_hand_written_map(tmp_path):
    # 3 x 2 ASCII PGM: top row (largest y) = occupied, free, unknown; bottom row all free
    (tmp_path / "room.pgm").write_text("P2\n# by hand\n3 2\n255\n0 254 205\n254 254 254\n")
    (tmp_path / "room.yaml").write_text(
        "image: room.pgm\nresolution: 0.1\norigin: [1.0, -2.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )
    m = read_map(tmp_path / "room.yaml")
    assert m.data.shape == (2, 3)
    np.testing.assert_array_equal(m.data[1], [OCCUPIED, FREE, UNKNOWN])  # row 1 = larger y
    np.testing.assert_array_equal(m.data[0], [FREE, FREE, FREE])
    assert m.origin == (1.0, -2.0, 0.0) and m.resolution == 0.1


def test_bad_yaml(tmp_path):
    (tmp_path / "a.yaml").write_text("image: a.pgm\nresolution: x\norigin: [0, 0, 0]\n")
    with pytest.raises(DataFormatError, match="resolution"):
        read_map(tmp_path / "a.yaml")
    (tmp_path / "b.yaml").write_text("resolution: 0.1\norigin: [0, 0, 0]\n")
    with pytest.raises(DataFormatError, match="image"):
        read_map(tmp_path / "b.yaml")
