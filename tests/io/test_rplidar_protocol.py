"""RPLIDAR protocol decoding: golden vectors, hand-built bytes, hypothesis fuzzing of the parsers."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxslam.errors import RPLidarError, RPLidarProtocolError
from jaxslam.io import rplidar_protocol as P


@pytest.fixture(scope="module")
def golden(data_file):
    return json.loads(data_file("rplidar", "pyrplidar_capture_vectors.json").read_text())


def _caps(golden):
    return [bytes.fromhex(h) for h in golden["express_capsules_hex"]]


def _golden_table(nodes: P.Nodes, q14: np.ndarray) -> np.ndarray:
    flag = np.where(nodes.start, 1, 2)
    return np.stack([flag, nodes.quality, q14, nodes.distance_q2], -1)


# --------------------------------------------------------------------------- golden vectors
def test_golden_capsule_checksums(golden):
    for c in _caps(golden):
        assert len(c) == P.CAPSULE_SIZE
        x = 0
        for b in c[2:]:
            x ^= b
        assert P.capsule_checksum(c) == x == ((c[0] & 0xF) | ((c[1] & 0xF) << 4))


def test_golden_express_nodes_decode_exactly(golden):
    caps = _caps(golden)
    arr = np.stack([np.frombuffer(c, np.uint8) for c in caps])
    nxt = np.array([struct.unpack("<H", c[2:4])[0] & 0x7FFF for c in caps])
    nodes, q14 = P.decode_capsule_pairs(arr[:-1], nxt[1:])
    expected = np.asarray(golden["express_expected_nodes"]["nodes"]).reshape(-1, 4)
    np.testing.assert_array_equal(_golden_table(nodes, q14), expected)
    # the set exercises the unsigned offset convention: many 6-bit offsets have bit 5 set
    n_high = 0
    for c in caps:
        for k in range(16):
            cab = c[4 + 5 * k : 9 + 5 * k]
            n_high += ((cab[4] & 0xF) | ((cab[0] & 3) << 4)) >= 32
            n_high += ((cab[4] >> 4) | ((cab[2] & 3) << 4)) >= 32
    assert n_high > 0


@pytest.mark.parametrize("chunk", [1, 7, 84, 1000])
def test_golden_express_stream_parser(golden, chunk):
    """Streaming in any chunking, with garbage in front, gives the same 128 nodes."""
    stream = b"\x00\xa5\x5a\x13" + b"".join(_caps(golden))
    p = P.ExpressParser()
    parts = [p.feed(stream[i : i + chunk]) for i in range(0, len(stream), chunk)]
    parts.append(p.flush())
    nodes = P.concat_nodes(parts)
    q14 = (nodes.angle_q6 << 8) // 90
    expected = np.asarray(golden["express_expected_nodes"]["nodes"]).reshape(-1, 4)
    np.testing.assert_array_equal(_golden_table(nodes, q14), expected)
    assert p.stats.dropped_bytes == 4 and p.stats.dropped_packets == 1
    assert p.stats.packets == 5 and p.stats.orphan_capsules == 1  # the last has no successor


def test_golden_descriptors_and_commands(golden):
    for hx, want in golden["descriptors_hex"].items():
        d = P.decode_descriptor(bytes.fromhex(hx))
        assert (d.length, d.mode) == (want["len"], want["mode"])
        assert d.dtype == int(want["type"].split()[0], 16)
        assert P.encode_descriptor(*d).hex() == hx
    cmds = {"STOP": P.CMD_STOP, "RESET": P.CMD_RESET, "GET_INFO": P.CMD_GET_INFO}
    for name, hx in golden["commands_hex"].items():
        assert P.make_request(cmds[name]).hex() == hx


def test_requests_with_payload_checksum():
    # XOR of every byte before the checksum, as in the protocol document
    assert P.make_request(P.CMD_EXPRESS_SCAN, bytes(5)).hex() == "a58205000000000022"
    assert P.make_request(P.CMD_SET_MOTOR_PWM, (660).to_bytes(2, "little")).hex() == "a5f0029402c1"
    with pytest.raises(RPLidarProtocolError):
        P.make_request(0x100)


def test_descriptor_errors_say_what_came():
    with pytest.raises(RPLidarProtocolError, match="a5 5a.*12 34"):
        P.decode_descriptor(bytes.fromhex("1234050000 4081".replace(" ", "")))
    with pytest.raises(RPLidarProtocolError, match="7 bytes"):
        P.decode_descriptor(b"\xa5\x5a")


def test_info_health_samplerate_hand_built():
    raw = bytes([0x18, 29, 1, 7]) + bytes(range(16))
    info = P.decode_info(raw)
    assert (info.model, info.firmware, info.hardware) == (0x18, (1, 29), 7)
    assert info.serial_number == bytes(range(16)).hex().upper()
    assert P.encode_info(info) == raw
    h = P.decode_health(bytes([2, 0x34, 0x12]))
    assert h == (2, 0x1234) and h.status_str == "Error"
    assert P.decode_samplerate(struct.pack("<HH", 508, 254)) == (508, 254)
    for f, n in ((P.decode_info, 19), (P.decode_health, 2), (P.decode_samplerate, 5)):
        with pytest.raises(RPLidarProtocolError):
            f(bytes(n))


def _hand_node(start: int, quality: int, angle_q6: int, dist_q2: int) -> bytes:
    """A standard node written from the protocol document's bit layout."""
    b0 = (quality << 2) | ((1 - start) << 1) | start
    b1 = ((angle_q6 & 0x7F) << 1) | 1
    return struct.pack("<BBBH", b0, b1, angle_q6 >> 7, dist_q2)


def test_standard_nodes_hand_built():
    vals = [
        (1, 15, int(90.5 * 64), int(1234.25 * 4)),
        (0, 47, int(359.98 * 64), 0),
        (0, 0, 0, 65535),
    ]
    raw = b"".join(_hand_node(*v) for v in vals)
    assert P.encode_nodes(*np.array(vals).T) == raw
    n = P.decode_nodes(raw)
    np.testing.assert_array_equal(
        np.stack([n.start, n.quality, n.angle_q6, n.distance_q2], -1), vals
    )
    assert n.angle_deg[0] == 90.5 and n.distance_mm[0] == 1234.25
    with pytest.raises(RPLidarProtocolError):
        P.decode_nodes(raw[:-1])
    with pytest.raises(RPLidarProtocolError, match="node 0"):
        P.decode_nodes(b"\x03" + raw[1:5])  # S and !S both set


def test_express_capsule_encode_decode_roundtrip():
    rng = np.random.default_rng(0)
    d = rng.integers(0, 16000, 32) * 4
    off = rng.integers(0, 64, 32)
    a = P.encode_capsule(int(100.0 * 64), True, d, off)
    b = P.encode_capsule(int(116.0 * 64), False, d, off)
    p = P.ExpressParser()
    nodes = p.feed(a + b)  # capsule a is decoded with b's start angle
    assert p.stats.packets == 2 and len(nodes) == 32
    want = (100.0 + np.arange(32) * 0.5 - off / 8.0) % 360
    np.testing.assert_allclose(nodes.angle_deg, want, atol=1 / 64 + 1e-9)
    np.testing.assert_array_equal(nodes.distance_q2, d)
    # a capsule with the new-scan flag discards the cached one (SDK behaviour): b is an orphan
    nodes = p.feed(P.encode_capsule(int(132.0 * 64), True, d, off))
    assert len(nodes) == 0 and p.stats.orphan_capsules == 1


# --------------------------------------------------------------------------- stream parsers
def _clean_nodes(n: int, seed: int = 0) -> tuple[bytes, np.ndarray]:
    """Nodes as a device sends them: 1 deg apart with jitter, quality 0 exactly at distance 0."""
    rng = np.random.default_rng(seed)
    j = np.arange(n) % 360
    dist = np.where(rng.random(n) < 0.05, 0, rng.integers(1, 40000, n))
    vals = np.stack(
        [
            j == 0,
            np.where(dist > 0, rng.integers(1, 64, n), 0),
            (j * 64 + rng.integers(0, 8, n)) % (360 * 64),
            dist,
        ],
        -1,
    ).astype(np.int64)
    return b"".join(_hand_node(*map(int, v)) for v in vals), vals


def _as_table(n: P.Nodes) -> np.ndarray:
    return np.stack([n.start, n.quality, n.angle_q6, n.distance_q2], -1).astype(np.int64)


def test_standard_parser_clean_stream_any_chunking():
    raw, vals = _clean_nodes(1000)
    for chunk in (1, 3, 64, 5000):
        p = P.StandardParser()
        parts = [p.feed(raw[i : i + chunk]) for i in range(0, len(raw), chunk)] + [p.flush()]
        np.testing.assert_array_equal(_as_table(P.concat_nodes(parts)), vals)
        assert p.stats.dropped_bytes == 0 and p.stats.bytes_accepted == len(raw)


def test_standard_parser_resyncs_after_drops_and_inserts():
    raw, vals = _clean_nodes(400, seed=1)
    b = bytearray(raw)
    del b[1000 * 5 // 5 + 2]  # one byte dropped inside node 200
    b[5 * 100 : 5 * 100] = b"\x13\x57"  # two stale bytes inserted before node 100
    p = P.StandardParser(screen=False)
    got = _as_table(P.concat_nodes([p.feed(bytes(b)), p.flush()]))
    st_ = p.stats
    assert st_.bytes_in == st_.bytes_accepted + st_.dropped_bytes + st_.pending
    # all nodes away from the two faults arrive, in order
    far = [i for i in range(400) if abs(i - 100) > 9 and abs(i - 200) > 9]
    got_set = {tuple(r) for r in got}
    assert all(tuple(vals[i]) in got_set for i in far)
    assert st_.dropped_packets >= 2 and len(got) >= 400 - 2 * 10


# --------------------------------------------------------------------------- hypothesis
_FUZZ = settings(
    max_examples=60,
    deadline=2000,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)


def _feed_all(parser, data: bytes, cuts: list[int]) -> P.Nodes:
    pos, parts = 0, []
    for c in sorted(set(cuts)):
        parts.append(parser.feed(data[pos:c]))
        pos = c
    parts.append(parser.feed(data[pos:]))
    parts.append(parser.flush())
    return P.concat_nodes(parts)


@_FUZZ
@given(data=st.binary(max_size=3000), cuts=st.lists(st.integers(0, 3000), max_size=8))
def test_fuzz_arbitrary_bytes_never_raise_and_counts_add_up(data, cuts):
    for parser in (P.StandardParser(), P.StandardParser(screen=False), P.ExpressParser()):
        nodes = _feed_all(parser, data, [c for c in cuts if c <= len(data)])
        s = parser.stats
        assert s.pending == 0 and s.screen_pending == 0
        assert s.bytes_in == len(data) == s.bytes_accepted + s.dropped_bytes
        assert s.bytes_accepted == s.packets * parser.packet_size
        assert np.all((nodes.angle_q6 >= 0) & (nodes.angle_q6 < 1 << 15))
        if isinstance(parser, P.StandardParser):
            assert s.packets == s.nodes + s.rejected == len(nodes) + s.rejected
            if parser.screen is not None:  # nothing impossible gets through
                assert np.all(nodes.angle_q6 < 360 * 64)
                assert np.all((nodes.quality == 0) == (nodes.distance_q2 == 0))


@_FUZZ
@given(raw=st.binary(min_size=0, max_size=40))
def test_fuzz_decoders_raise_only_named_errors(raw):
    for f in (
        P.decode_descriptor,
        P.decode_info,
        P.decode_health,
        P.decode_samplerate,
        P.decode_nodes,
    ):
        try:
            f(raw)
        except RPLidarError:
            pass


@_FUZZ
@given(
    picks=st.lists(st.integers(0, 59), max_size=6, unique=True),
    junk=st.lists(st.integers(1, 255), min_size=6, max_size=6),
    where=st.lists(st.integers(0, 4), min_size=6, max_size=6),
)
def test_fuzz_standard_corruption_keeps_every_intact_node(picks, junk, where):
    """Byte substitutions (alignment kept), at most one per 10 nodes: without the screen every
    node that passes the byte checks arrives as sent; with it every intact node arrives and every
    delivered node was sent."""
    raw, vals = _clean_nodes(600, seed=2)
    b = bytearray(raw)
    bad = set()
    for k, (blk, x, w) in enumerate(zip(picks, junk, where, strict=False)):
        node = blk * 10 + (k % 3)
        b[node * 5 + w] ^= x
        bad.add(node)
    p = P.StandardParser(screen=False)
    got = _as_table(_feed_all(p, bytes(b), []))
    sent = np.frombuffer(bytes(b), np.uint8).reshape(-1, 5)
    detect = [not P.node_valid(sent[i].tobytes()) for i in range(600)]
    want = np.asarray(
        [_as_table(P.decode_nodes(sent[i].tobytes()))[0] for i in range(600) if not detect[i]]
    )
    np.testing.assert_array_equal(got, want)
    assert p.stats.dropped_packets == sum(detect) and p.stats.dropped_bytes == 5 * sum(detect)
    ps = P.StandardParser()
    screened = {tuple(r) for r in _as_table(_feed_all(ps, bytes(b), []))}
    intact = {tuple(vals[i]) for i in range(600) if i not in bad}
    assert intact <= screened
    # every delivered node was sent, or is a sent node whose contradicted start flag was cleared
    assert screened <= {tuple(r) for r in want} | {(0, *tuple(r)[1:]) for r in want}
    assert ps.stats.nodes + ps.stats.rejected == len(want)


@_FUZZ
@given(
    ops=st.lists(
        st.tuples(
            st.sampled_from(["flip", "insert", "delete"]), st.integers(0, 420), st.integers(0, 255)
        ),
        max_size=10,
    )
)
def test_fuzz_mutated_capsule_stream(golden, ops):
    """Mutated express streams: no exception, counts add up; with substitutions only, every
    capsule that no mutation touched is accepted."""
    caps = _caps(golden)
    b = bytearray(b"".join(caps))
    touched = set()
    for op, pos, val in ops:
        pos = min(pos, len(b) - 1)
        # track which original capsule each mutation lands in (positions shift with edits)
        touched.add(min(pos // 84, 4))
        if op == "flip":
            b[pos] ^= val or 1
        elif op == "insert":
            b.insert(pos, val)
        else:
            del b[pos]
    p = P.ExpressParser()
    _feed_all(p, bytes(b), [])
    s = p.stats
    assert s.bytes_in == s.bytes_accepted + s.dropped_bytes
    if not any(op in ("insert", "delete") for op, _, _ in ops):
        assert s.packets >= 5 - len(touched)
