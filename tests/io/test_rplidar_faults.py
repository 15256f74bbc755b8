"""Fault injection through the emulator: every intact packet arrives, every loss is counted."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest

from jaxslam.errors import RPLidarTimeout
from jaxslam.io import rplidar_protocol as P
from jaxslam.io.rplidar import RPLidar
from jaxslam.io.rplidar_emulator import Faults, RPLidarEmulator


def _node_ok(b: bytes) -> bool:
    """The protocol document's node checks, written independently of the parser."""
    return len(b) == 5 and ((b[0] & 1) != ((b[0] >> 1) & 1)) and (b[1] & 1) == 1


def _decode_node(b: bytes) -> tuple[int, int, int, int]:
    b0, b1, b2, d = struct.unpack("<BBBH", b)
    return b0 & 1, b0 >> 2, (b1 >> 1) | (b2 << 7), d


def _capsule_ok(c: bytes) -> bool:
    x = 0
    for v in c[2:]:
        x ^= v
    return (
        len(c) == 84
        and c[0] >> 4 == 0xA
        and c[1] >> 4 == 0x5
        and ((c[0] & 0xF) | ((c[1] & 0xF) << 4)) == x
    )


def _collect(emu: RPLidarEmulator, lidar: RPLidar, express: bool = False):
    lidar.start(express=express)
    assert emu.wait_done(30.0), "emulator did not finish"
    batches = []
    t_end = time.monotonic() + 30.0
    while time.monotonic() < t_end:  # until the line is quiet and everything was parsed
        try:
            for nodes, _ in lidar.iter_nodes(timeout=0.5):
                batches.append(nodes)
        except RPLidarTimeout:
            if lidar.serial.in_waiting == 0 and lidar.stats["pending"] < 5:
                break
    st = lidar.stats
    lidar.stop()
    return batches, st


def _table(batches) -> np.ndarray:
    if not batches:
        return np.zeros((0, 4), np.int64)
    return np.concatenate(
        [
            np.stack([b.start, b.quality, b.angle_q6, b.distance_q2], -1).astype(np.int64)
            for b in batches
        ]
    )


N_PACKETS = 10_000


@pytest.fixture(scope="module")
def corrupted_run():
    with RPLidarEmulator(
        seed=7, realtime=False, max_packets=N_PACKETS, faults=Faults(corrupt=0.01)
    ) as emu:
        with RPLidar(emu.port, timeout=1.0) as lidar:
            batches, st = _collect(emu, lidar)
        yield emu.log, _table(batches), st


ANGLE_TOL_Q6 = 0.25 * 64 + 2  # the screen's default tolerance (a quarter sample) + its floor


def _match(got: np.ndarray, sent: list[tuple]) -> np.ndarray:
    """Index of the sent packet each delivered node is (greedy, in order), allowing a start flag
    cleared by the screen."""
    out = np.empty(len(got), np.int64)
    j = 0
    for k, r in enumerate(map(tuple, got)):
        while j < len(sent) and not (sent[j] == r or (sent[j][0] == 1 and (0, *sent[j][1:]) == r)):
            j += 1
        assert j < len(sent), f"delivered node {k} {r} was never sent"
        out[k] = j
        j += 1
    return out


def test_one_percent_corruption_through_the_driver(corrupted_run):
    """Over the pty: every intact packet arrives, every delivered node was sent, nothing
    impossible is delivered, and every node is counted once (delivered, rejected or dropped)."""
    log, got, st = corrupted_run
    assert log.packets == N_PACKETS
    sent = [_decode_node(b) for b in log.packet_sent]
    clean = np.array([_decode_node(b) for b in log.packet_bytes])
    faulty = np.asarray(log.packet_faulty)
    detected = np.array([not _node_ok(b) for b in log.packet_sent])
    k = _match(got, sent)
    assert set(np.flatnonzero(~faulty)) <= set(k.tolist())  # every intact packet, in order
    assert np.all(got[:, 2] < 360 * 64)
    assert np.abs(got[:, 2] - clean[k, 2]).max() <= 2 * ANGLE_TOL_Q6
    assert np.all(got[:, 0] == clean[k, 0])  # start flags as the device sent them
    assert np.all((got[:, 1] == 0) == (got[:, 3] == 0))
    # counts add up
    # all but the GET_HEALTH answer (7 + 3 bytes) and the scan descriptor (7 bytes)
    assert st["bytes_in"] == log.bytes_written - 17
    assert st["bytes_in"] == st["bytes_accepted"] + st["dropped_bytes"] + st["pending"]
    assert st["pending"] == 0 and st["screen_pending"] == 0
    assert st["dropped_packets"] == detected.sum()
    assert st["dropped_bytes"] == 5 * detected.sum()
    assert st["packets"] == st["nodes"] + st["rejected"] == len(got) + st["rejected"]
    assert st["nodes"] + st["rejected"] + st["dropped_packets"] == N_PACKETS
    assert st["rejected"] == (
        st["rejected_angle_range"] + st["rejected_quality_distance"] + st["rejected_angle_sequence"]
    )
    assert st["rejected_angle_range"] > 0 and st["rejected_angle_sequence"] > 0
    assert 0.03 < faulty.mean() < 0.07  # ~1 - 0.99^5 of the packets were hit
    print(
        f"\n[fault run] packets {N_PACKETS}, corrupted {faulty.sum()}, dropped (byte checks) "
        f"{st['dropped_packets']}, rejected (screen) {st['rejected']}, delivered {len(got)}, "
        f"wrong {int(np.any(got != clean[k], 1).sum())}; intact {(~faulty).sum()} all delivered"
    )


def _fields(m: np.ndarray) -> np.ndarray:
    m = m.astype(np.int64)
    return np.stack(
        [m[:, 0] & 1, m[:, 0] >> 2, (m[:, 1] >> 1) | (m[:, 2] << 7), m[:, 3] | (m[:, 4] << 8)], -1
    )


def _corrupted_stream(seed: int, screen: bool, n: int = 18_000):
    """One emulator stream at 1 % byte corruption through the parser as the reader feeds it."""
    emu = RPLidarEmulator(seed=seed, faults=Faults(corrupt=0.01), realtime=False)
    data = emu.stream(n)
    clean_b = np.frombuffer(b"".join(emu.log.packet_bytes), np.uint8).reshape(-1, 5)
    sent_b = np.frombuffer(data, np.uint8).reshape(-1, 5)
    p = P.StandardParser(screen=screen)
    parts, offs = [], []
    for i in range(0, len(data), 4096):
        parts.append(p.feed(data[i : i + 4096]))
        offs.append(p.offsets)
    parts.append(p.flush())
    offs.append(p.offsets)
    nodes = P.concat_nodes(parts)
    got = np.stack([nodes.start, nodes.quality, nodes.angle_q6, nodes.distance_q2], -1)
    return got.astype(np.int64), np.concatenate(offs) // 5, clean_b, sent_b, p.stats


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_corrupted_streams_deliver_only_what_no_check_can_see(seed):
    """The measurement of benchmarks/rplidar.py (50 streams there, 1 per case here): at 1 % byte
    corruption no delivered node has an angle >= 360 deg, a wrong start flag or an angle off by
    more than the screen's tolerance; the wrong-node fraction is at most the share of nodes whose
    corruption the protocol cannot reveal (computed here from the bytes); no intact node is lost.
    Without the screen (the parser before) more than 3 % of the delivered nodes are wrong."""
    got, k, clean_b, sent_b, st = _corrupted_stream(seed, screen=True)
    clean, sent = _fields(clean_b), _fields(sent_b)
    ref = clean[k]
    wrong = np.any(got != ref, 1)
    hit = np.any(clean_b != sent_b, 1)
    assert not np.any(got[:, 2] >= 360 * 64)
    assert np.all(got[:, 0] == ref[:, 0])
    assert np.abs(got[:, 2] - ref[:, 2]).max() <= 2 * ANGLE_TOL_Q6  # within half a sample
    assert set(np.flatnonzero(~hit)) <= set(k[~wrong].tolist())  # no intact node lost
    # the limit: corrupted nodes that pass every check the protocol allows
    valid = np.array([_node_ok(b.tobytes()) for b in sent_b])
    dang = np.abs(sent[:, 2] - clean[:, 2])
    limit = hit & valid & (sent[:, 2] < 360 * 64) & ((sent[:, 3] == 0) == (sent[:, 1] == 0))
    limit &= dang <= ANGLE_TOL_Q6
    limit &= (sent[:, 1] != clean[:, 1]) | (sent[:, 3] != clean[:, 3]) | (dang > 0)
    assert wrong.sum() <= limit.sum() + 0.0005 * len(got)
    assert st.rejected > 0 and st.start_flags_cleared > 0
    before, kb, *_ = _corrupted_stream(seed, screen=False)
    wrong_before = np.any(before != clean[kb], 1).mean()
    assert wrong_before > 0.03 and (before[:, 2] >= 360 * 64).any()
    assert wrong.mean() < 0.75 * wrong_before
    print(
        f"\n[corrupted stream {seed}] wrong delivered {100 * wrong_before:.2f} % -> "
        f"{100 * wrong.mean():.2f} % (limit {100 * limit.sum() / len(got):.2f} %)"
    )


def test_mixed_faults_realign_and_count(tmp_path):
    """Corruption, dropped bytes, stalls, stale bytes: counts add up; intact packets away from
    a fault arrive intact and in order."""
    faults = Faults(corrupt=0.01, drop=0.001, stall=0.02, stall_s=0.01, stale_bytes=100)
    with RPLidarEmulator(seed=8, realtime=False, max_packets=5000, faults=faults) as emu:
        with RPLidar(emu.port, timeout=1.0) as lidar:
            batches, st = _collect(emu, lidar)
        log = emu.log
    got = _table(batches)
    assert log.bytes_dropped > 0 and log.stalls > 0
    assert st["bytes_in"] == st["bytes_accepted"] + st["dropped_bytes"] + st["pending"]
    assert st["stale_bytes"] >= 100
    faulty = np.asarray(log.packet_faulty)
    near = np.convolve(faulty.astype(int), np.ones(23, int), mode="same") > 0  # within 11 packets
    far = [_decode_node(b) for b, nr in zip(log.packet_bytes, near, strict=True) if not nr]
    rows = [tuple(r) for r in got]
    j = 0
    for r in far:  # each must appear, in order (greedy subsequence match)
        k = next((k for k in range(j, len(rows)) if rows[k] == r), -1)
        assert k >= 0, f"intact packet {r} (far from every fault) missing after delivered node {j}"
        j = k + 1
    assert len(far) > 1000
    # every byte that came is accounted for, and no packet is both lost and uncounted
    assert st["bytes_accepted"] == 5 * (len(got) + st["rejected"])
    lost = len(log.packet_sent) - len(got)
    assert st["dropped_packets"] + st["rejected"] >= lost - log.bytes_dropped


@pytest.mark.parametrize("extrapolate", [False, True])
def test_express_corruption_checksum_catches_all(extrapolate):
    n_caps = 1500
    with RPLidarEmulator(
        seed=9, realtime=False, max_packets=n_caps, faults=Faults(corrupt=0.01)
    ) as emu:
        with RPLidar(emu.port, timeout=1.0, express_extrapolate=extrapolate) as lidar:
            batches, st = _collect(emu, lidar, express=True)
        log = emu.log
    ok = np.array([_capsule_ok(c) for c in log.packet_sent])  # pass the checks as sent
    faulty = np.asarray(log.packet_faulty)
    assert not (~ok & ~faulty).any()  # an intact capsule always passes
    undetected = int((ok & faulty).sum())  # an 8-bit checksum misses ~1/256 of corrupted ones
    assert undetected <= 5
    assert st["packets"] == ok.sum()
    assert st["packets"] + st["dropped_packets"] == n_caps
    assert st["dropped_bytes"] == 84 * (~ok).sum()
    # capsule k decodes when capsule k+1 also arrived right after it (SDK rule) ...
    paired = np.r_[ok[:-1] & ok[1:], False]
    # ... or, with extrapolate, when an earlier adjacent pair gave the start-angle step
    seen_pair = np.r_[False, np.cumsum(paired[:-1]) > 0]
    gap_after = np.r_[ok[:-1] & ~ok[1:], False]
    extrap = gap_after & seen_pair if extrapolate else np.zeros(n_caps, bool)
    decoded = paired | extrap
    assert st["nodes"] == 32 * decoded.sum()
    assert st["extrapolated_capsules"] == extrap.sum()
    assert st["orphan_capsules"] + st["extrapolated_capsules"] == gap_after.sum()
    got = _table(batches).reshape(-1, 32, 4)
    ks = np.flatnonzero(decoded)
    # the pair (or the last pair, for an extrapolated one) that fixed the angles must be intact
    last_pair = np.maximum.accumulate(np.where(paired, np.arange(n_caps), -1))
    src = np.where(paired[ks], ks, last_pair[np.maximum(ks - 1, 0)])
    clean = ~faulty[ks] & ~faulty[src] & ~faulty[np.minimum(src + 1, n_caps - 1)]
    assert clean.sum() > 0.1 * n_caps  # (1 - 0.99^84)^2 of the pairs survive 1 % corruption
    ta = np.stack([log.true_angle_deg[k] for k in ks[clean]])
    td = np.stack([log.true_dist_mm[k] for k in ks[clean]])
    np.testing.assert_array_equal(got[clean][..., 3], td * 4)
    err = np.abs((got[clean][..., 2] / 64.0 - ta + 180) % 360 - 180)
    by_pair = paired[ks[clean]]
    assert err[by_pair].max() <= 1 / 64 + 1e-6  # exact up to the q6 step
    if extrapolate:
        # the emulator's start-angle step varies by +-0.2 deg per capsule: error <= 0.4 deg
        assert err[~by_pair].max() <= 0.4 + 1 / 64
        assert extrap.sum() > 0.5 * gap_after.sum()
    print(
        f"\n[express fault run, extrapolate={extrapolate}] capsules {n_caps}, corrupted "
        f"{faulty.sum()}, dropped {st['dropped_packets']}, undetected {undetected}, decoded "
        f"{decoded.sum()} ({extrap.sum()} extrapolated), orphans {st['orphan_capsules']}"
    )


def test_an_unplugged_port_is_never_another_processs_pty():
    """After ``disconnect`` the old path finds no device, and a pty opened meanwhile (by another
    test, on another worker) never gets the unplugged one's number while the emulator lives: a
    driver reconnecting to the old path must not read someone else's stream."""
    import os

    import serial

    emu = RPLidarEmulator(seed=1, realtime=False)
    port = emu.start()
    try:
        emu.disconnect()
        with pytest.raises(serial.SerialException):
            serial.Serial(port, 115200, timeout=0.1)
        master, slave = os.openpty()
        try:
            assert os.ttyname(slave) != port
        finally:
            os.close(master)
            os.close(slave)
    finally:
        emu.stop()
