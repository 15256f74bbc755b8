"""The real driver against the emulated A1 over a pseudo-terminal (and a few scripted fakes)."""

from __future__ import annotations

import os
import select
import struct
import subprocess
import sys
import threading
import time
import tty

import numpy as np
import pytest

from jaxslam.errors import RPLidarError, RPLidarProtocolError, RPLidarTimeout
from jaxslam.io.rplidar import RPLidar, scans_to_arrays, scans_to_padded
from jaxslam.io.rplidar_emulator import Faults, RPLidarEmulator, default_world, raycast


def _decode_node(b: bytes) -> tuple[int, int, int, int]:
    """Independent decoding of one standard node, from the protocol document."""
    b0, b1, b2, d = struct.unpack("<BBBH", b)
    return b0 & 1, b0 >> 2, (b1 >> 1) | (b2 << 7), d


@pytest.fixture(scope="module")
def emu():
    e = RPLidarEmulator(seed=3, realtime=False, faults=Faults(stale_scan=True, stale_bytes=40))
    e.start()
    yield e
    e.stop()


@pytest.fixture
def lidar(emu):
    d = RPLidar(emu.port, timeout=1.0, motor="pwm")
    d.connect()
    yield d
    d.__exit__(None, None, None)


def test_info_health_rate_after_stale_stream(emu, lidar):
    """The device was left scanning and sends stale bytes: the clean start still gets answers."""
    info = lidar.get_info()
    assert info == emu.info
    assert lidar.get_health().status_str == "Good"
    assert lidar.get_samplerate() == (500, 250)
    assert lidar.stats["stale_bytes"] >= 40


def test_standard_scans_match_what_was_sent(emu, lidar):
    before = emu.log.packets
    scans = list(lidar.iter_scans(max_scans=3, timeout=2.0))
    assert [len(s) for s in scans] == [360, 360, 360]
    sent = [_decode_node(b) for b in emu.log.packet_bytes[before:]]
    starts = [i for i, v in enumerate(sent) if v[0] == 1]
    for k, s in enumerate(scans):
        ref = np.array(sent[starts[k] : starts[k + 1]])
        np.testing.assert_array_equal(np.round(np.rad2deg(s.angle_rad) * 64), ref[:, 2])
        np.testing.assert_array_equal(np.round(s.range_m * 4000), ref[:, 3])
        np.testing.assert_array_equal(s.quality, ref[:, 1])
    # ranges agree with the world the emulator ray-casts (noise sigma 2 mm, 1/4 mm steps)
    s = scans[0]
    truth = raycast(default_world(), -s.angle_rad)
    ok = s.range_m > 0
    assert ok.mean() > 0.9
    assert np.max(np.abs(s.range_m[ok] - truth[ok])) < 0.012
    assert lidar.stats["dropped_bytes"] == 0


def test_express_scans_recover_true_angles(emu, lidar):
    before = len(emu.log.true_angle_deg)
    scans = list(lidar.iter_scans(max_scans=2, express=True, timeout=2.0))
    assert all(700 <= len(s) <= 740 for s in scans)
    true_a = np.concatenate(emu.log.true_angle_deg[before:])
    true_d = np.concatenate(emu.log.true_dist_mm[before:])
    got_a = np.rad2deg(np.concatenate([s.angle_rad for s in scans]))
    got_d = np.concatenate([s.range_m for s in scans]) * 1000
    # locate the first delivered node in the truth sequence (same distance pattern)
    key = tuple(np.round(got_d[:12]))
    off = next(i for i in range(len(true_d) - 12) if tuple(true_d[i : i + 12]) == key)
    ta, td = true_a[off : off + len(got_a)], true_d[off : off + len(got_a)]
    np.testing.assert_array_equal(np.round(got_d), td)
    err = (got_a - ta + 180) % 360 - 180
    assert np.max(np.abs(err)) <= 1 / 64 + 1e-6


def test_padded_points_lie_on_the_world(emu, lidar):
    scans = list(lidar.iter_scans(max_scans=2, timeout=2.0))
    arr = scans_to_arrays(scans)
    assert arr["range_m"].shape == (2, 360) and list(arr["count"]) == [360, 360]
    pts, mask = scans_to_padded(scans, max_points=400)
    assert pts.shape == (2, 400, 2) and mask.shape == (2, 400) and not mask[:, 360:].any()
    w = default_world()
    x, y, th = w.pose
    c, s = np.cos(th), np.sin(th)
    p = pts[0][mask[0]]
    world_pts = np.stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1]], -1)
    a, b = w.segments[:, 0], w.segments[:, 1]
    t = np.clip(
        np.einsum("nmk,mk->nm", world_pts[:, None] - a, b - a) / np.sum((b - a) ** 2, -1), 0, 1
    )
    dist = np.linalg.norm(world_pts[:, None] - (a + t[..., None] * (b - a)), axis=-1).min(1)
    assert np.max(dist) < 0.012


def test_context_manager_stops_scan_and_motor(emu):
    with RPLidar(emu.port, timeout=1.0, motor="pwm") as d:
        d.start(force=True)
        next(d.iter_nodes())
        assert emu.motor_pwm == 660 and emu.scanning == "standard"
        assert 0x21 in emu.log.requests  # FORCE_SCAN
    time.sleep(0.1)
    assert emu.motor_pwm == 0 and emu.scanning is None
    assert emu.log.requests[-2:] == [0x25, 0xF0]


def test_overflow_is_counted_and_stream_stays_aligned():
    with RPLidarEmulator(seed=5, realtime=False, max_packets=6000) as e:
        with RPLidar(e.port, timeout=1.0, queue_size=2) as d:
            d.start()
            it = d.iter_nodes()
            got = [next(it)]
            assert e.wait_done(10.0)
            time.sleep(0.3)  # slow consumer: the reader fills the queue and overflows
            try:
                while True:
                    nodes, lost_before = next(it)
                    got.append((nodes, lost_before))
            except RPLidarTimeout:
                pass
            st = d.stats
            sent = {tuple(_decode_node(b)) for b in e.log.packet_bytes}
    assert st["overflow_nodes"] > 0 and st["overflow_batches"] > 0
    delivered = sum(len(g[0]) for g in got)
    assert delivered + st["overflow_nodes"] == st["nodes"] == 6000
    assert st["dropped_bytes"] == 0
    # every delivered node is one that was sent (alignment kept through the overflow)
    for nodes, _ in got[1:]:
        for row in zip(nodes.start, nodes.quality, nodes.angle_q6, nodes.distance_q2, strict=True):
            assert tuple(int(v) for v in row) in sent
    # losses are reported on the next batch (or as unreported when none followed)
    assert sum(g[1] for g in got[1:]) + st["lost_unreported"] == st["overflow_nodes"]


def test_disconnect_raises_named_error():
    with RPLidarEmulator(seed=6, realtime=False, faults=Faults(disconnect_after=5000)) as e:
        with RPLidar(e.port, timeout=1.0) as d:
            with pytest.raises(RPLidarError) as ei:
                for _ in d.iter_scans(timeout=2.0):
                    pass
            assert not isinstance(ei.value, RPLidarTimeout)
            assert "disconnected" in str(ei.value)


class _ScriptedDevice:
    """A pty that answers requests with scripted bytes (or nothing)."""

    def __init__(self, answers: dict[int, bytes]):
        self.m, self.s = os.openpty()
        tty.setraw(self.s)
        self.port = os.ttyname(self.s)
        self.answers = answers
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self):
        while not self.stop.is_set():
            r, _, _ = select.select([self.m], [], [], 0.02)
            if r:
                data = os.read(self.m, 1024)
                for i in range(len(data) - 1):
                    if data[i] == 0xA5 and data[i + 1] in self.answers:
                        os.write(self.m, self.answers[data[i + 1]])

    def close(self):
        self.stop.set()
        self.t.join(1.0)
        os.close(self.m)
        os.close(self.s)


@pytest.fixture
def scripted():
    devs = []

    def make(answers):
        devs.append(_ScriptedDevice(answers))
        return devs[-1]

    yield make
    for d in devs:
        d.close()


def test_timeout_says_what_was_expected(scripted):
    dev = scripted({})
    with RPLidar(dev.port, timeout=0.2) as d:
        t0 = time.monotonic()
        with pytest.raises(RPLidarTimeout, match="descriptor of GET_INFO"):
            d.get_info()
        assert time.monotonic() - t0 < 1.5


def test_wrong_descriptor_is_a_protocol_error(scripted):
    dev = scripted({0x50: bytes.fromhex("a55a0500004081")})
    with RPLidar(dev.port, timeout=0.3) as d:
        with pytest.raises(
            RPLidarProtocolError, match="expected descriptor length 20.*got length 5"
        ):
            d.get_info()


def test_reader_exception_reaches_consumer():
    class BadSerial:
        in_waiting = 0

        def __init__(self):
            self.n = 0

        def write(self, b):
            return len(b)

        def reset_input_buffer(self):
            pass

        def read(self, n):
            self.n += 1
            if self.n == 1:
                return bytes.fromhex("a55a0500004081")[:n]
            if self.n <= 7:
                return bytes.fromhex("a55a0500004081")[self.n - 1 : self.n]
            raise ValueError("boom")

    d = RPLidar(BadSerial(), timeout=0.5, motor=None, stop_wait=0.0)
    d.connect()
    d.start(check_health=False)
    with pytest.raises(RPLidarError, match="boom"):
        next(d.iter_nodes())
    d.close()


def test_bad_constructor_arguments():
    with pytest.raises(RPLidarError):
        RPLidar("/dev/null", motor="spin")
    with pytest.raises(RPLidarError):
        RPLidar("/dev/null", pwm=5000)
    with pytest.raises(RPLidarError, match="cannot open"):
        RPLidar("/nonexistent/tty", timeout=0.1).connect()


def test_emulator_is_deterministic_with_seed():
    logs = []
    for _ in range(2):
        with RPLidarEmulator(
            seed=11, realtime=False, max_packets=800, faults=Faults(corrupt=0.02, drop=0.002)
        ) as e:
            with RPLidar(e.port, timeout=1.0) as d:
                d.start()
                assert e.wait_done(5.0)
            logs.append(b"".join(e.log.packet_sent[-800:]))
    assert logs[0] == logs[1]


def test_cli_emulate_prints_port_first(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "jaxslam.cli.main",
            "lidar",
            "emulate",
            "--seed",
            "1",
            "--out",
            str(tmp_path),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    try:
        r, _, _ = select.select([proc.stdout], [], [], 30)
        assert r, "no port line within 30 s"
        port = proc.stdout.readline().decode().strip()
        assert port.startswith("/dev/")
        with RPLidar(port, timeout=1.0) as d:
            assert d.get_health().status == 0
            scan = next(d.iter_scans(max_scans=1, timeout=2.0))
            assert 300 < len(scan) <= 400  # realtime: one revolution at 2,000 samples/s
    finally:
        proc.terminate()
        proc.wait(10)
    assert (tmp_path / "summary.json").exists()


def test_health_error_refuses_scan_until_reset():
    from jaxslam.io.rplidar_protocol import Health

    with RPLidarEmulator(seed=12, realtime=False) as e:
        e.health = Health(2, 0x8001)
        with RPLidar(e.port, timeout=1.0, reset_wait=0.05) as d:
            with pytest.raises(RPLidarError, match="health is Error.*0x8001"):
                d.start()
            d.reset()  # the boot banner it prints is flushed by the clean start
            assert 0x40 in e.log.requests
            e.health = Health(0, 0)
            scan = next(d.iter_scans(max_scans=1, timeout=2.0))
            assert len(scan) == 360


def test_group_scans_splits_at_start_flags():
    from jaxslam.io.rplidar import group_scans
    from jaxslam.io.rplidar_protocol import Nodes

    # three revolutions of 10 nodes (angles 0..324 deg), a corrupted start flag in the middle
    ang = np.tile(np.arange(10) * 36 * 64, 3)
    flags = np.zeros(30, bool)
    flags[[0, 10, 20]] = True
    flags[15] = True  # no angle wrap there: not a revolution start
    nodes = Nodes(flags, np.arange(30), ang, np.arange(30))
    full1, carry = group_scans(Nodes(*(f[:14] for f in nodes)), None)
    full2, carry = group_scans(Nodes(*(f[14:] for f in nodes)), carry)
    revs = [list(r.distance_q2) for r in full1 + full2]
    assert revs == [list(range(0, 10)), list(range(10, 20))]
    assert list(carry.distance_q2) == list(range(20, 30))
    # trusting the flag alone splits the revolution at the corrupted one
    full, _ = group_scans(nodes, None, require_wrap=False)
    assert [len(r) for r in full] == [10, 5, 5]


def test_group_scans_split_on_wrap_without_flag():
    from jaxslam.io.rplidar import group_scans
    from jaxslam.io.rplidar_protocol import Nodes

    ang = (np.tile(np.arange(10) * 36 + 10, 3) % 360) * 64  # 10, 46, ..., 334 deg, 3 times
    flags = np.zeros(30, bool)
    flags[[0, 20]] = True  # the flagged node of the 2nd revolution was lost
    nodes = Nodes(flags, np.arange(30), ang, np.arange(30))
    full, _ = group_scans(nodes, None)
    assert [len(r) for r in full] == [20]
    full, _ = group_scans(nodes, None, split_on_wrap=True)
    assert [len(r) for r in full] == [10, 10]
