"""RPLIDAR serial protocol, pure decoding (no I/O), host side.

Follows the Slamtec RPLIDAR protocol (interface protocol document and the public SDK):

- Request: ``A5 cmd`` or, with a payload, ``A5 cmd len payload xor`` where ``xor`` is the XOR of
  every byte before it.
- Response descriptor: ``A5 5A`` + little-endian u32 (low 30 bits: length of one response,
  high 2 bits: send mode, 0 = single, 1 = multiple) + one data-type byte.
- Standard scan node (5 bytes): ``b0 = quality << 2 | !S << 1 | S``, ``b1 = angle_q6[6:0] << 1 | C``
  (check bit ``C`` = 1), ``b2 = angle_q6[14:7]``, ``b3..b4 = distance_q2`` (u16 LE). Angle in
  degrees = ``angle_q6 / 64``, distance in mm = ``distance_q2 / 4``.
- Express scan capsule (84 bytes): ``b0 = 0xA << 4 | chk[3:0]``, ``b1 = 0x5 << 4 | chk[7:4]``
  where ``chk`` is the XOR of bytes 2..83; ``b2..b3`` = start angle q6 (bit 15: new-scan flag); 16
  cabins of 5 bytes ``(u16 d1, u16 d2, u8 offsets)``. Capsule ``k`` is decoded with the start angle of
  capsule ``k + 1`` (as the SDK does); the 6-bit angle offsets are read *unsigned* and subtracted
  (the SDK's convention, which the golden vectors confirm).

The stream parsers resynchronise on corruption, count every dropped byte and packet, and never
raise on arbitrary input: they only drop bytes. Counters always satisfy
``bytes_in == bytes_accepted + dropped_bytes + pending``.

Standard nodes carry 2 check bits in 40, so most corruption passes the byte checks. The standard
parser therefore screens the nodes that pass them (:class:`NodeScreen`) against what the device
can send: an angle below 360 deg; distance 0 (no return) exactly when quality is 0 (the protocol
document: distance 0 marks an invalid sample; the SDK's own conversion of express samples sets
quality 0 exactly there); an angle in sequence with its neighbours (samples come at a fixed rate
from a spinning head, so a sample's angle lies between its neighbours', at the fraction its
position says); and a start flag only where a revolution can begin (near 0 deg). Each kind of
rejection and flag repair is counted in :class:`ParserStats`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from jaxslam.errors import RPLidarProtocolError

__all__ = [
    "SYNC",
    "SYNC2",
    "CMD_STOP",
    "CMD_SCAN",
    "CMD_FORCE_SCAN",
    "CMD_RESET",
    "CMD_GET_INFO",
    "CMD_GET_HEALTH",
    "CMD_GET_SAMPLERATE",
    "CMD_EXPRESS_SCAN",
    "CMD_SET_MOTOR_PWM",
    "TYPE_SCAN",
    "TYPE_EXPRESS",
    "TYPE_INFO",
    "TYPE_HEALTH",
    "TYPE_SAMPLERATE",
    "NODE_SIZE",
    "CAPSULE_SIZE",
    "Descriptor",
    "DeviceInfo",
    "Health",
    "SampleRate",
    "Nodes",
    "ParserStats",
    "make_request",
    "encode_descriptor",
    "decode_descriptor",
    "decode_info",
    "encode_info",
    "decode_health",
    "encode_health",
    "decode_samplerate",
    "encode_samplerate",
    "encode_nodes",
    "decode_nodes",
    "node_valid",
    "capsule_checksum",
    "encode_capsule",
    "decode_capsule_pairs",
    "StandardParser",
    "ExpressParser",
    "NodeScreen",
    "empty_nodes",
    "concat_nodes",
]

SYNC = 0xA5
SYNC2 = 0x5A

CMD_STOP = 0x25
CMD_SCAN = 0x20
CMD_FORCE_SCAN = 0x21
CMD_RESET = 0x40
CMD_GET_INFO = 0x50
CMD_GET_HEALTH = 0x52
CMD_GET_SAMPLERATE = 0x59
CMD_EXPRESS_SCAN = 0x82
CMD_SET_MOTOR_PWM = 0xF0

TYPE_SCAN = 0x81
TYPE_EXPRESS = 0x82
TYPE_INFO = 0x04
TYPE_HEALTH = 0x06
TYPE_SAMPLERATE = 0x15

NODE_SIZE = 5
CAPSULE_SIZE = 84
DESCRIPTOR_SIZE = 7

HEALTH_STATUS = {0: "Good", 1: "Warning", 2: "Error"}


# --------------------------------------------------------------------------- requests/descriptors
def make_request(cmd: int, payload: bytes | None = None) -> bytes:
    """Bytes of one request: ``A5 cmd`` or ``A5 cmd len payload xor``.

    Raises:
        RPLidarProtocolError: ``cmd`` not a byte or payload longer than 255 bytes.
    """
    if not 0 <= int(cmd) <= 0xFF:
        raise RPLidarProtocolError(f"command must be a byte, got {cmd!r}")
    if payload is None:
        return bytes([SYNC, cmd])
    payload = bytes(payload)
    if len(payload) > 255:
        raise RPLidarProtocolError(f"payload too long: {len(payload)} bytes (max 255)")
    body = bytes([SYNC, cmd, len(payload)]) + payload
    chk = 0
    for b in body:
        chk ^= b
    return body + bytes([chk])


class Descriptor(NamedTuple):
    """A response descriptor: ``length`` of one response (bytes), send ``mode``, data ``dtype``."""

    length: int
    mode: int
    dtype: int


def encode_descriptor(length: int, mode: int, dtype: int) -> bytes:
    """Bytes ``A5 5A`` + u32 (30-bit length | 2-bit mode << 30) + type."""
    word = (int(length) & 0x3FFFFFFF) | ((int(mode) & 0x3) << 30)
    return bytes([SYNC, SYNC2]) + struct.pack("<I", word) + bytes([dtype & 0xFF])


def decode_descriptor(raw: bytes) -> Descriptor:
    """Decode a 7-byte response descriptor.

    Raises:
        RPLidarProtocolError: wrong size or starting bytes (saying what came).
    """
    raw = bytes(raw)
    if len(raw) != DESCRIPTOR_SIZE:
        raise RPLidarProtocolError(
            f"descriptor must be {DESCRIPTOR_SIZE} bytes, got {len(raw)}: {raw.hex(' ')}"
        )
    if raw[0] != SYNC or raw[1] != SYNC2:
        raise RPLidarProtocolError(
            f"descriptor must start with a5 5a, got {raw[:2].hex(' ')} (whole: {raw.hex(' ')})"
        )
    (word,) = struct.unpack("<I", raw[2:6])
    return Descriptor(word & 0x3FFFFFFF, word >> 30, raw[6])


# --------------------------------------------------------------------------- info/health/rate
@dataclass(frozen=True)
class DeviceInfo:
    """GET_INFO answer: model id, firmware (major, minor), hardware revision, 16-byte serial."""

    model: int
    firmware: tuple[int, int]
    hardware: int
    serial_number: str

    @property
    def firmware_str(self) -> str:
        return f"{self.firmware[0]}.{self.firmware[1]:02d}"


def decode_info(raw: bytes) -> DeviceInfo:
    """Decode the 20-byte GET_INFO answer (model, fw minor, fw major, hardware, serial[16])."""
    raw = bytes(raw)
    if len(raw) != 20:
        raise RPLidarProtocolError(f"info answer must be 20 bytes, got {len(raw)}: {raw.hex(' ')}")
    return DeviceInfo(raw[0], (raw[2], raw[1]), raw[3], raw[4:20].hex().upper())


def encode_info(info: DeviceInfo) -> bytes:
    """Inverse of :func:`decode_info` (used by the emulator)."""
    serial = bytes.fromhex(info.serial_number)
    if len(serial) != 16:
        raise RPLidarProtocolError("serial number must be 16 bytes")
    return bytes([info.model, info.firmware[1], info.firmware[0], info.hardware]) + serial


class Health(NamedTuple):
    """GET_HEALTH answer: status (0 Good, 1 Warning, 2 Error) and error code."""

    status: int
    error_code: int

    @property
    def status_str(self) -> str:
        return HEALTH_STATUS.get(self.status, f"Unknown({self.status})")


def decode_health(raw: bytes) -> Health:
    """Decode the 3-byte GET_HEALTH answer (u8 status, u16 error code)."""
    raw = bytes(raw)
    if len(raw) != 3:
        raise RPLidarProtocolError(f"health answer must be 3 bytes, got {len(raw)}: {raw.hex(' ')}")
    return Health(raw[0], struct.unpack("<H", raw[1:3])[0])


def encode_health(h: Health) -> bytes:
    return bytes([h.status]) + struct.pack("<H", h.error_code)


class SampleRate(NamedTuple):
    """GET_SAMPLERATE answer: time per sample (microseconds) in standard and express scans."""

    standard_us: int
    express_us: int


def decode_samplerate(raw: bytes) -> SampleRate:
    raw = bytes(raw)
    if len(raw) != 4:
        raise RPLidarProtocolError(
            f"sample-rate answer must be 4 bytes, got {len(raw)}: {raw.hex(' ')}"
        )
    return SampleRate(*struct.unpack("<HH", raw))


def encode_samplerate(r: SampleRate) -> bytes:
    return struct.pack("<HH", r.standard_us, r.express_us)


# --------------------------------------------------------------------------- nodes
class Nodes(NamedTuple):
    """A batch of measurements, as the device reports them (sensor frame, clockwise angles).

    Attributes:
        start: (K,) bool, the node begins a new revolution.
        quality: (K,) int64, signal quality (6 bits for standard nodes, 188 for express ones).
        angle_q6: (K,) int64, angle in 1/64 degree.
        distance_q2: (K,) int64, distance in 1/4 mm (0 = no return).
    """

    start: np.ndarray
    quality: np.ndarray
    angle_q6: np.ndarray
    distance_q2: np.ndarray

    def __len__(self) -> int:
        return int(self.start.shape[0])

    @property
    def angle_deg(self) -> np.ndarray:
        return self.angle_q6 / 64.0

    @property
    def distance_mm(self) -> np.ndarray:
        return self.distance_q2 / 4.0


def empty_nodes() -> Nodes:
    z = np.zeros(0, np.int64)
    return Nodes(np.zeros(0, bool), z, z.copy(), z.copy())


def concat_nodes(parts: list[Nodes]) -> Nodes:
    parts = [p for p in parts if len(p)]
    if not parts:
        return empty_nodes()
    if len(parts) == 1:
        return parts[0]
    return Nodes(*(np.concatenate([getattr(p, f) for p in parts]) for f in Nodes._fields))


def encode_nodes(start, quality, angle_q6, distance_q2) -> bytes:
    """Encode standard scan nodes (5 bytes each); inputs are arrays of equal length."""
    s = np.asarray(start, bool).astype(np.uint8)
    q = np.asarray(quality, np.int64) & 0x3F
    a = np.asarray(angle_q6, np.int64) & 0x7FFF
    d = np.asarray(distance_q2, np.int64) & 0xFFFF
    out = np.empty((s.shape[0], 5), np.uint8)
    out[:, 0] = (q << 2) | ((1 - s) << 1) | s
    out[:, 1] = ((a & 0x7F) << 1) | 1
    out[:, 2] = a >> 7
    out[:, 3] = d & 0xFF
    out[:, 4] = d >> 8
    return out.tobytes()


def _valid_mask(b: np.ndarray) -> np.ndarray:
    """valid[i] for every i with i + 5 <= len(b): S != !S at b[i] and check bit at b[i+1]."""
    n = b.shape[0] - NODE_SIZE + 1
    if n <= 0:
        return np.zeros(0, bool)
    b0 = b[:n]
    b1 = b[1 : n + 1]
    return (((b0 ^ (b0 >> 1)) & 1) & (b1 & 1)).astype(bool)


def node_valid(raw: bytes) -> bool:
    """Whether 5 bytes pass a standard node's checks (start flag vs complement, check bit)."""
    raw = bytes(raw)
    return len(raw) == 5 and bool(((raw[0] ^ (raw[0] >> 1)) & 1) and (raw[1] & 1))


def decode_nodes(raw: bytes | np.ndarray) -> Nodes:
    """Decode contiguous, aligned standard nodes (no resync; length must be a multiple of 5).

    Raises:
        RPLidarProtocolError: length not a multiple of 5, or a node fails its checks.
    """
    b = np.frombuffer(bytes(raw), np.uint8) if not isinstance(raw, np.ndarray) else raw
    if b.shape[0] % NODE_SIZE:
        raise RPLidarProtocolError(f"standard nodes are 5 bytes each, got {b.shape[0]} bytes")
    m = b.reshape(-1, NODE_SIZE)
    ok = (((m[:, 0] ^ (m[:, 0] >> 1)) & 1) & (m[:, 1] & 1)).astype(bool)
    if not ok.all():
        k = int(np.argmin(ok))
        raise RPLidarProtocolError(
            f"node {k} fails its checks (S/!S and check bit): {m[k].tobytes().hex(' ')}"
        )
    return _nodes_from_matrix(m)


def _nodes_from_matrix(m: np.ndarray) -> Nodes:
    m = m.astype(np.int64)
    return Nodes(
        (m[:, 0] & 1).astype(bool),
        m[:, 0] >> 2,
        (m[:, 1] >> 1) | (m[:, 2] << 7),
        m[:, 3] | (m[:, 4] << 8),
    )


# --------------------------------------------------------------------------- capsules
def capsule_checksum(capsule: bytes | np.ndarray) -> int:
    """XOR of bytes 2..83 of a capsule."""
    b = np.frombuffer(bytes(capsule), np.uint8) if not isinstance(capsule, np.ndarray) else capsule
    return int(np.bitwise_xor.reduce(b[2:CAPSULE_SIZE]))


def encode_capsule(start_angle_q6: int, new_scan: bool, dist_q2, offsets_q3) -> bytes:
    """Encode one express capsule.

    Args:
        start_angle_q6: start angle in 1/64 degree (15 bits).
        new_scan: the S flag (set on the first capsule of an express stream).
        dist_q2: (32,) distances in 1/4 mm; the low 2 bits are dropped (1 mm resolution).
        offsets_q3: (32,) unsigned 6-bit angle offsets in 1/8 degree (subtracted when decoding).
    """
    d = np.asarray(dist_q2, np.int64).reshape(16, 2) & 0xFFFC
    o = np.asarray(offsets_q3, np.int64).reshape(16, 2) & 0x3F
    w = d | (o >> 4)  # offset bits 5:4 go into the distance word's low bits
    body = np.empty((16, 5), np.uint8)
    body[:, 0] = w[:, 0] & 0xFF
    body[:, 1] = w[:, 0] >> 8
    body[:, 2] = w[:, 1] & 0xFF
    body[:, 3] = w[:, 1] >> 8
    body[:, 4] = (o[:, 0] & 0xF) | ((o[:, 1] & 0xF) << 4)
    sa = (int(start_angle_q6) & 0x7FFF) | (0x8000 if new_scan else 0)
    payload = struct.pack("<H", sa) + body.tobytes()
    chk = 0
    for x in payload:
        chk ^= x
    return bytes([0xA0 | (chk & 0xF), 0x50 | (chk >> 4)]) + payload


def decode_capsule_pairs(caps: np.ndarray, next_start_q6: np.ndarray) -> tuple[Nodes, np.ndarray]:
    """Decode capsules with the start angle of the capsule that follows each (SDK formulas).

    Args:
        caps: (K, 84) uint8 capsules.
        next_start_q6: (K,) start angle (q6, 15 bits) of the capsule after each.

    Returns:
        ``(nodes, angle_z_q14)``: 32 K nodes in order (express quality 188 where the distance is
        non-zero, else 0) and the SDK's ``angle_z_q14 = (angle_q6 << 8) // 90`` of each.
    """
    caps = np.asarray(caps, np.uint8).reshape(-1, CAPSULE_SIZE).astype(np.int64)
    k = caps.shape[0]
    cur_q8 = (caps[:, 2] | ((caps[:, 3] & 0x7F) << 8)) << 2
    nxt_q8 = (np.asarray(next_start_q6, np.int64) & 0x7FFF) << 2
    diff_q8 = nxt_q8 - cur_q8
    diff_q8 = np.where(cur_q8 > nxt_q8, diff_q8 + (360 << 8), diff_q8)
    inc_q16 = diff_q8 << 3  # (diff / 32) in q16
    cab = caps[:, 4:].reshape(k, 16, 5)
    w1 = cab[:, :, 0] | (cab[:, :, 1] << 8)
    w2 = cab[:, :, 2] | (cab[:, :, 3] << 8)
    ob = cab[:, :, 4]
    dist = np.stack([w1 & 0xFFFC, w2 & 0xFFFC], axis=-1).reshape(k, 32)
    off = np.stack([(ob & 0xF) | ((w1 & 0x3) << 4), (ob >> 4) | ((w2 & 0x3) << 4)], -1).reshape(
        k, 32
    )
    j = np.arange(32, dtype=np.int64)
    raw_q16 = (cur_q8 << 8)[:, None] + j[None, :] * inc_q16[:, None]
    angle_q6 = (raw_q16 - (off << 13)) >> 10
    sync = ((raw_q16 + inc_q16[:, None]) % (360 << 16)) < inc_q16[:, None]
    angle_q6 = np.where(angle_q6 < 0, angle_q6 + (360 << 6), angle_q6)
    angle_q6 = np.where(angle_q6 >= (360 << 6), angle_q6 - (360 << 6), angle_q6)
    quality = np.where(dist > 0, 0x2F << 2, 0)
    nodes = Nodes(sync.reshape(-1), quality.reshape(-1), angle_q6.reshape(-1), dist.reshape(-1))
    return nodes, (angle_q6.reshape(-1) << 8) // 90


# --------------------------------------------------------------------------- stream parsers
@dataclass
class ParserStats:
    """Counters of a stream parser.

    ``bytes_in == bytes_accepted + dropped_bytes + pending`` always holds. ``dropped_packets``
    counts ``ceil(run / packet_size)`` for every maximal run of dropped bytes.
    """

    bytes_in: int = 0
    bytes_accepted: int = 0
    dropped_bytes: int = 0
    dropped_packets: int = 0
    packets: int = 0
    nodes: int = 0
    orphan_capsules: int = 0  # express: valid capsules not decodable (no adjacent successor)
    extrapolated_capsules: int = 0  # express: decoded with the last angle step (extrapolate=True)
    pending: int = 0
    # standard, NodeScreen: nodes that passed the byte checks but that the device cannot send
    rejected_angle_range: int = 0  # angle >= 360 deg
    rejected_quality_distance: int = 0  # distance 0 with quality > 0, or the reverse
    rejected_angle_sequence: int = 0  # angle not between its neighbours' (out of sequence)
    start_flags_cleared: int = 0  # start flag on a node far from 0 deg (the angles contradict it)
    start_flags_added: int = 0  # flag restored on the sample right after the wrap past 0 deg
    start_flags_missing: int = 0  # a wrap without a flag whose flagged sample may have been lost
    screen_pending: int = 0  # nodes waiting for the neighbours that decide them

    @property
    def rejected(self) -> int:
        """Nodes rejected by the screen, all kinds (``packets == nodes + rejected +
        screen_pending``)."""
        return (
            self.rejected_angle_range
            + self.rejected_quality_distance
            + self.rejected_angle_sequence
        )

    def as_dict(self) -> dict[str, int]:
        d = dict(self.__dict__)
        d["rejected"] = self.rejected
        return d


class _ParserBase:
    packet_size = NODE_SIZE

    def __init__(self) -> None:
        self.stats = ParserStats()
        self._buf = bytearray()
        self._run = 0  # current run of dropped bytes

    def _drop(self, n: int) -> None:
        self.stats.dropped_bytes += n
        self._run += n

    def _close_run(self) -> None:
        if self._run:
            self.stats.dropped_packets += -(-self._run // self.packet_size)
            self._run = 0

    def reset(self) -> None:
        """Drop the pending bytes (counted) and forget the alignment, e.g. after a restart."""
        self._drop(len(self._buf))
        self._buf.clear()
        self._close_run()
        self.stats.pending = 0


class StandardParser(_ParserBase):
    """Streaming parser of standard (and force) scan nodes with resynchronisation.

    The node checks are weak (2 bits of 40), so the parser keeps its byte phase and scores it over
    ``window`` nodes ahead: a node that fails the checks in phase is dropped whole (5 bytes, one
    dropped packet); the phase moves only when another phase validates clearly more nodes ahead
    (``margin``). Corruption that keeps the alignment therefore never costs an intact node; a
    dropped or inserted byte can cost the few nodes around it until the phase is found again.

    Nodes that pass the byte checks then go through a :class:`NodeScreen` (``screen=True``,
    the default), which holds back ``NodeScreen.SIDE`` more nodes of look-ahead.

    Args:
        window: look-ahead in nodes; nodes are emitted once ``window`` nodes follow them (or on
            ``flush``).
        margin: how many more valid nodes another phase must show before the phase moves.
        screen: reject nodes the device cannot send (see :class:`NodeScreen`); ``False``
            delivers every node that passes the byte checks.
        angle_tolerance: passed to :class:`NodeScreen`.

    Attributes:
        offsets: (K,) stream byte offset of each node returned by the last ``feed``.
    """

    packet_size = NODE_SIZE

    def __init__(
        self,
        window: int = 8,
        margin: int = 2,
        *,
        screen: bool = True,
        angle_tolerance: float = 0.25,
    ) -> None:
        super().__init__()
        if window < 2 or margin < 1:
            raise RPLidarProtocolError("window must be >= 2 and margin >= 1")
        self.window = int(window)
        self.margin = int(margin)
        self.screen = NodeScreen(self.stats, angle_tolerance) if screen else None
        self._offset = 0  # stream offset of self._buf[0]
        self.offsets = np.zeros(0, np.int64)

    def reset(self) -> None:
        self._offset += len(self._buf)
        super().reset()
        if self.screen is not None:
            self.screen.reset()

    def feed(self, data: bytes, final: bool = False, idle: bool = False) -> Nodes:
        """Add bytes; return the nodes now complete (and screened).

        ``final`` decodes the tail with a partial look-ahead and drops an incomplete last node;
        ``idle`` (the line went quiet) decodes with a partial look-ahead but keeps the
        incomplete tail pending.
        """
        nodes, offsets = self._feed_raw(data, final, idle)
        if self.screen is not None:
            nodes, offsets = self.screen.feed(nodes, offsets, final or idle)
        self.stats.nodes += len(nodes)
        self.offsets = offsets
        return nodes

    def _feed_raw(self, data: bytes, final: bool, idle: bool) -> tuple[Nodes, np.ndarray]:
        self.stats.bytes_in += len(data)
        self._buf += data
        n = len(self._buf)
        W = self.window
        need = NODE_SIZE * (W + 1)
        partial = final or idle
        if n < NODE_SIZE or (not partial and n < need):
            if final and n:
                self._drop(n)
                self._offset += n
                self._buf.clear()
            if final:
                self._close_run()
            self.stats.pending = len(self._buf)
            return empty_nodes(), np.zeros(0, np.int64)
        b = np.frombuffer(bytes(self._buf), np.uint8)
        valid = _valid_mask(b)  # valid[i]: a node could start at i (length n - 4)
        nv = valid.shape[0]
        # score[i] = sum_k valid[i + 5k], k < W. Past the end: valid when decoding a tail
        # (partial look-ahead), invalid otherwise (only full windows are used then).
        R = -(-nv // NODE_SIZE)
        vp = np.full((R + W) * NODE_SIZE, 1 if partial else 0, np.int32)
        vp[:nv] = valid
        cs = np.zeros((R + W + 1, NODE_SIZE), np.int32)
        np.cumsum(vp.reshape(-1, NODE_SIZE), axis=0, out=cs[1:])
        score = (cs[W : W + R] - cs[:R]).reshape(-1)[:nv]
        limit = (n - NODE_SIZE) if partial else (n - need)  # last start position allowed
        # a phase can only move where the in-phase score is low enough for another phase to
        # beat it by `margin`; elsewhere a node is taken (valid) or dropped whole (invalid).
        thr = W - self.margin + 1
        bad = np.flatnonzero(score < thr)
        bad_by_phase = [bad[bad % NODE_SIZE == p] for p in range(NODE_SIZE)]
        starts: list[np.ndarray] = []
        st = self.stats
        pos = 0
        while pos <= limit:
            bp = bad_by_phase[pos % NODE_SIZE]
            k = int(np.searchsorted(bp, pos))
            stop = min(int(bp[k]) if k < bp.shape[0] else limit + 1, limit + 1)
            if stop > pos:  # fast path: no phase change possible over [pos, stop)
                cnt = (stop - pos + NODE_SIZE - 1) // NODE_SIZE
                p = pos + NODE_SIZE * np.arange(cnt)
                v = valid[p]
                if v.all():
                    starts.append(p)
                    self._close_run()
                elif not v.any():
                    self._drop(NODE_SIZE * cnt)
                else:
                    first = int(np.argmax(v))
                    last = cnt - 1 - int(np.argmax(v[::-1]))
                    self._drop(NODE_SIZE * first)
                    self._close_run()
                    inner = int(np.count_nonzero(~v[first : last + 1]))
                    st.dropped_bytes += NODE_SIZE * inner  # whole nodes, each run closed
                    st.dropped_packets += inner
                    self._drop(NODE_SIZE * (cnt - 1 - last))
                    starts.append(p[v])
                pos += NODE_SIZE * cnt
                continue
            # slow path: the in-phase window holds several invalid nodes
            s0 = int(score[pos])
            best_a, best_s = 0, s0
            for a in range(1, NODE_SIZE):
                if pos + a < nv:
                    sa = int(score[pos + a])
                    if sa > best_s:
                        best_a, best_s = a, sa
            if best_a and best_s >= s0 + self.margin:
                self._drop(best_a)
                pos += best_a
            elif valid[pos]:
                starts.append(np.array([pos]))
                self._close_run()
                pos += NODE_SIZE
            else:
                self._drop(NODE_SIZE)
                pos += NODE_SIZE
        if final:
            rest = n - pos
            if rest > 0:
                self._drop(rest)
                pos = n
            self._close_run()
        idx = np.concatenate(starts) if len(starts) > 1 else (starts[0] if starts else None)
        if idx is None or idx.shape[0] == 0:
            out = empty_nodes()
            k = 0
            offsets = np.zeros(0, np.int64)
        else:
            offsets = self._offset + idx.astype(np.int64)
            k = int(idx.shape[0])
            if int(idx[-1]) - int(idx[0]) == NODE_SIZE * (k - 1):  # one contiguous run
                mat = b[int(idx[0]) : int(idx[0]) + NODE_SIZE * k].reshape(k, NODE_SIZE)
            else:
                mat = b[idx[:, None] + np.arange(NODE_SIZE)[None, :]]
            out = _nodes_from_matrix(mat)
        del self._buf[:pos]
        self._offset += pos
        st.bytes_accepted += NODE_SIZE * k
        st.packets += k
        st.pending = len(self._buf)
        return out, offsets

    def flush(self) -> Nodes:
        """Decode what is left (partial look-ahead) and drop an incomplete tail (counted)."""
        return self.feed(b"", final=True)


class NodeScreen:
    """Rejects standard nodes that passed the byte checks but that the device cannot send.

    Checks, in order (each rejection counted in the :class:`ParserStats` given):

    1. ``angle >= 360 deg`` (``rejected_angle_range``);
    2. distance 0 with quality > 0 or distance > 0 with quality 0 (``rejected_quality_distance``);
    3. sequence (``rejected_angle_sequence``): node ``i`` is kept when, for some predecessor ``p``
       and successor ``q`` among its ``SIDE`` nearest on each side (stream positions ``s`` from
       the byte offsets, so dropped nodes leave gaps), the forward angle ``D = a_q - a_p`` (mod
       360) is positive, at most ``MAX_STEP_DEG`` per sample, and ``a_i - a_p`` (mod 360) is
       within ``angle_tolerance`` samples of ``D (s_i - s_p) / (s_q - s_p)``. Neighbours that
       are themselves corrupted fail their pairs, and an intact node keeps one clean pair
       unless ``SIDE`` neighbours in a row on one side are corrupted. At the ends of the stream
       (fewer than ``SIDE`` nodes on one side) the node may also pass as the end of a triple;
    4. start flags: cleared where the angles contradict them, on a node farther than
       ``WRAP_DEG`` from 0 deg or not the first kept node past the wrap of the angles through
       0 deg (``start_flags_cleared``); set on the first node past the wrap when the node before
       it is the sample right before (``start_flags_added``), else counted
       (``start_flags_missing``) and left to the grouping (:func:`jaxslam.io.rplidar.group_scans`
       with ``split_on_wrap``).

    What it cannot see: a corrupted distance byte (distances carry no redundancy), a quality
    changed to another non-zero value, and an angle moved by less than ``angle_tolerance``
    samples.

    Args:
        stats: the counters to update.
        angle_tolerance: allowed deviation from the interpolated angle, in sample spacings.
    """

    SIDE = 3
    MAX_STEP_DEG = 5.0  # A1: 2,000 samples/s at <= 10 Hz is 1.8 deg per sample
    WRAP_DEG = 30.0
    ABS_TOL_Q6 = 2  # angle quantisation and jitter floor (1/64 deg units)

    def __init__(self, stats: ParserStats, angle_tolerance: float = 0.25) -> None:
        if not 0 < angle_tolerance < 1:
            raise RPLidarProtocolError(f"angle_tolerance must be in (0, 1), got {angle_tolerance}")
        self.stats = stats
        self.tol = float(angle_tolerance)
        self.reset()

    def reset(self) -> None:
        """Forget the neighbours (a new scan session); held nodes are dropped as rejected."""
        held = getattr(self, "_held", None)
        if held is not None and held[0].shape[0]:
            self.stats.rejected_angle_sequence += int(held[0].shape[0])
        z = np.zeros(0, np.int64)
        # context: the last SIDE screened candidates (angle, slot), kept or not
        self._ctx_a = z
        self._ctx_s = z
        # held: candidates waiting for look-ahead: (start, quality, angle, dist, offset)
        self._held = (np.zeros(0, bool), z, z, z, z)
        self._last_kept_angle: int | None = None
        self._last_kept_slot: int | None = None
        self.stats.screen_pending = 0

    def feed(self, nodes: Nodes, offsets: np.ndarray, partial: bool) -> tuple[Nodes, np.ndarray]:
        """Screen new nodes; return the ones decided and kept (and their offsets).

        ``partial``: decide every held node with the look-ahead there is (end of data or the line
        went quiet); otherwise the last ``SIDE`` nodes wait for successors.
        """
        st = self.stats
        if not len(nodes) and not partial:
            return nodes, np.zeros(0, np.int64)
        a = np.asarray(nodes.angle_q6, np.int64)
        q = np.asarray(nodes.quality, np.int64)
        d = np.asarray(nodes.distance_q2, np.int64)
        bad_range = a >= 360 * 64
        bad_qd = ~bad_range & ((d == 0) != (q == 0))
        st.rejected_angle_range += int(bad_range.sum())
        st.rejected_quality_distance += int(bad_qd.sum())
        ok = ~(bad_range | bad_qd)
        hs, hq, ha, hd, ho = self._held
        cs = np.concatenate([hs, np.asarray(nodes.start, bool)[ok]])
        cq = np.concatenate([hq, q[ok]])
        ca = np.concatenate([ha, a[ok]])
        cd = np.concatenate([hd, d[ok]])
        co = np.concatenate([ho, np.asarray(offsets, np.int64)[ok]])
        n = ca.shape[0]
        S = self.SIDE
        ndec = n if partial else max(0, n - S)
        if ndec == 0:
            self._held = (cs, cq, ca, cd, co)
            st.screen_pending = n
            return empty_nodes(), np.zeros(0, np.int64)
        slot = (co + NODE_SIZE // 2) // NODE_SIZE  # stream position in samples
        nc = self._ctx_a.shape[0]
        A = np.concatenate([self._ctx_a, ca])
        T = np.concatenate([self._ctx_s, slot])
        keep = self._sequence_ok(A, T, nc, ndec)
        st.rejected_angle_sequence += int(ndec - keep.sum())
        # context for the next call: the last S candidates before the held ones
        self._ctx_a = A[: nc + ndec][-S:]
        self._ctx_s = T[: nc + ndec][-S:]
        self._held = tuple(x[ndec:] for x in (cs, cq, ca, cd, co))
        st.screen_pending = n - ndec
        idx = np.flatnonzero(keep)
        out = Nodes(cs[idx].copy(), cq[idx], ca[idx], cd[idx])
        self._fix_flags(out, slot[idx])
        return out, co[idx]

    def _sequence_ok(self, A: np.ndarray, T: np.ndarray, nc: int, ndec: int) -> np.ndarray:
        """keep[k] for candidates k < ndec (A, T: context + candidates, angles and slots)."""
        S = self.SIDE
        full = 360 * 64
        N = A.shape[0]
        # padded copies: index shift so that neighbour offsets -S..S are always in range
        pad_a = np.concatenate([np.zeros(S, np.int64), A, np.zeros(S, np.int64)])
        pad_t = np.concatenate([np.zeros(S, np.int64), T, np.zeros(S, np.int64)])
        exists = np.concatenate([np.zeros(S, bool), np.ones(N, bool), np.zeros(S, bool)])
        i = nc + np.arange(ndec) + S  # positions of the candidates in the padded arrays
        max_step = self.MAX_STEP_DEG * 64

        def consistent(p, m, r):
            """Node m between p and r (padded indices, p < m < r in stream order)."""
            D = (pad_a[r] - pad_a[p]) % full
            G = pad_t[r] - pad_t[p]
            g = pad_t[m] - pad_t[p]
            dm = (pad_a[m] - pad_a[p]) % full
            good = exists[p] & exists[r] & exists[m] & (G > 0) & (g > 0) & (g < G) & (D > 0)
            Gs = np.maximum(G, 1)
            step = D / Gs
            good &= step <= max_step
            tol = np.maximum(self.tol * step, self.ABS_TOL_Q6)
            return good & (np.abs(dm - g * step) <= tol)

        # the nearest pair decides almost every node; the others only where it fails
        keep = consistent(i - 1, i, i + 1)
        for kp in range(1, S + 1):
            for kq in range(1, S + 1):
                if kp == kq == 1:
                    continue
                rest = np.flatnonzero(~keep)
                if not rest.shape[0]:
                    break
                ir = i[rest]
                keep[rest] = consistent(ir - kp, ir, ir + kq)
        has_before = np.zeros(ndec, bool)
        has_after = np.zeros(ndec, bool)
        for k in range(1, S + 1):
            has_before |= exists[i - k]
            has_after |= exists[i + k]
        # near the ends of the stream (fewer than SIDE neighbours on one side): the node may also
        # be the first or last of a triple
        n_before = sum(exists[i - k].astype(np.int64) for k in range(1, S + 1))
        n_after = sum(exists[i + k].astype(np.int64) for k in range(1, S + 1))
        ends_first = ~keep & (n_before < S) & has_after
        ends_last = ~keep & (n_after < S) & has_before
        if ends_first.any() or ends_last.any():
            e1 = np.zeros(ndec, bool)
            e2 = np.zeros(ndec, bool)
            for k1 in range(1, S):
                for k2 in range(k1 + 1, S + 1):
                    e1 |= consistent(i, i + k1, i + k2)
                    e2 |= consistent(i - k2, i - k1, i)
            keep |= (ends_first & e1) | (ends_last & e2)
        keep |= ~has_before & ~has_after  # a lone node: nothing to compare with
        return keep

    def _fix_flags(self, out: Nodes, slots: np.ndarray) -> None:
        """Start flags against the angles of the kept nodes (modifies ``out.start``)."""
        st = self.stats
        a = out.angle_q6
        s = out.start
        k = s.shape[0]
        if not k:
            return
        half = 180 * 64
        prev = np.empty_like(a)
        prev[1:] = a[:-1]
        has_prev = np.ones(k, bool)
        if self._last_kept_angle is None:
            prev[0] = a[0]
            has_prev[0] = False
        else:
            prev[0] = self._last_kept_angle
        wrap_before = has_prev & (prev - a > half)  # the angle passed 0 deg just before
        near0 = (a < self.WRAP_DEG * 64) | (a > (360 - self.WRAP_DEG) * 64)
        # a flag the angles contradict: far from 0 deg, or (with a kept node before it to compare)
        # not on the first node past the wrap (the device flags the first sample of a revolution)
        wrong = s & (~near0 | (has_prev & ~wrap_before))
        if wrong.any():
            st.start_flags_cleared += int(wrong.sum())
            s[wrong] = False
        # a wrap without a flag: when the node before it was kept (adjacent samples) this is the
        # first sample past 0 deg, which the device flags; otherwise the flagged sample may be
        # the one lost in between, so it is only counted (group_scans(split_on_wrap=True) starts
        # the revolution at the wrap either way)
        prev_slot = np.empty_like(slots)
        prev_slot[1:] = slots[:-1]
        prev_slot[0] = slots[0] - 2 if self._last_kept_slot is None else self._last_kept_slot
        unflagged = wrap_before & ~s
        add = unflagged & (slots - prev_slot == 1)
        if add.any():
            st.start_flags_added += int(add.sum())
            s[add] = True
        st.start_flags_missing += int((unflagged & ~add).sum())
        self._last_kept_angle = int(a[-1])
        self._last_kept_slot = int(slots[-1])


class ExpressParser(_ParserBase):
    """Streaming parser of express scan capsules (84 bytes, XOR checksum) with resync.

    A capsule is accepted when its sync nibbles (``A``, ``5``) and checksum match; anything else
    is dropped byte by byte up to the next valid capsule. Capsule ``k`` is decoded when capsule
    ``k + 1`` arrives right after it; a valid capsule followed by a gap (dropped bytes) or by a
    capsule with the new-scan flag cannot be decoded and is counted in ``orphan_capsules`` (the
    SDK discards it the same way).

    Args:
        extrapolate: decode a capsule followed by a gap with the last measured start-angle step
            instead of discarding it (beyond the SDK; the interpolated angles are then off by up
            to the change of rotation speed over one capsule, ~0.2 deg on the emulator).
    """

    packet_size = CAPSULE_SIZE
    MAX_STEP_Q6 = 60 * 64  # a start-angle step above 60 deg is not a plausible capsule step

    def __init__(self, extrapolate: bool = False) -> None:
        super().__init__()
        self.extrapolate = bool(extrapolate)
        self._step_q6: int | None = None  # last start-angle step between adjacent capsules
        self._prev: np.ndarray | None = None  # last accepted capsule, not yet decoded
        self._offset = 0  # stream offset of self._buf[0]
        self._phase = 0  # stream offset (mod 84) where the next in-phase capsule starts

    def reset(self) -> None:
        self._offset += len(self._buf)
        super().reset()
        if self._prev is not None:
            self.stats.orphan_capsules += 1
        self._prev = None

    def feed(self, data: bytes, final: bool = False, idle: bool = False) -> Nodes:
        """Add bytes; return the nodes of every capsule that is now decodable (``idle``: no-op
        flag, for the same interface as :class:`StandardParser`)."""
        self.stats.bytes_in += len(data)
        self._buf += data
        n = len(self._buf)
        C = CAPSULE_SIZE
        if n < C:
            if final:
                self._drop(n)
                self._offset += n
                self._buf.clear()
                self._close_run()
            self.stats.pending = len(self._buf)
            return empty_nodes()
        b = np.frombuffer(bytes(self._buf), np.uint8)
        npos = n - C + 1
        x = np.zeros(n + 1, np.uint8)
        np.bitwise_xor.accumulate(b, out=x[1:])
        chk = x[np.arange(npos) + C] ^ x[np.arange(npos) + 2]
        b0 = b[:npos]
        b1 = b[1 : npos + 1]
        ok = ((b0 >> 4) == 0xA) & ((b1 >> 4) == 0x5) & (((b0 & 0xF) | ((b1 & 0xF) << 4)) == chk)
        good = np.flatnonzero(ok)
        caps: list[int] = []
        pairs_cur: list[np.ndarray] = []
        pairs_next: list[int] = []
        pos = 0
        gi = 0
        waiting = False
        run0 = np.zeros(0, np.int64)
        while True:
            gi = int(np.searchsorted(good, pos, side="left"))
            # a candidate is taken when it is in phase with the last capsule, or confirmed by a
            # valid capsule right after it (a false sync + checksum match in garbage, 1 in 65536
            # per offset, is then not enough)
            g = -1
            while gi < good.shape[0]:
                c = int(good[gi])
                if (self._offset + c - self._phase) % C == 0:
                    g = c
                    break
                if c + C < npos:
                    if ok[c + C]:
                        g = c
                        break
                elif not final:
                    waiting = True  # cannot confirm yet: keep the bytes from here
                    break
                gi += 1
            if g < 0:
                break
            if g > pos:
                self._drop(g - pos)
                pos = g
            cap = b[g : g + C]
            start_q6 = int(cap[2]) | ((int(cap[3]) & 0x7F) << 8)
            new_scan = bool(cap[3] & 0x80)
            gap = self._run > 0
            self._close_run()
            if self._prev is not None:
                prev_q6 = int(self._prev[2]) | ((int(self._prev[3]) & 0x7F) << 8)
                if not (gap or new_scan):
                    pairs_cur.append(self._prev[None])
                    pairs_next.append(np.array([start_q6]))
                    step = (start_q6 - prev_q6) % (360 * 64)
                    if 0 < step <= self.MAX_STEP_Q6:
                        self._step_q6 = step
                elif gap and self.extrapolate and self._step_q6 is not None:
                    pairs_cur.append(self._prev[None])
                    pairs_next.append(np.array([(prev_q6 + self._step_q6) % (360 * 64)]))
                    self.stats.extrapolated_capsules += 1
                else:
                    self.stats.orphan_capsules += 1
            if new_scan:
                self._step_q6 = None
            self._prev = cap.copy()
            caps.append(g)
            pos = g + C
            self._phase = (self._offset + pos) % C
            # bulk path: the run of valid, in-phase capsules right after this one
            run = np.arange(pos, npos, C) if pos + C < npos and ok[pos] and ok[pos + C] else run0
            if run.shape[0]:
                okr = ok[run]
                r = int(okr.shape[0] if okr.all() else np.argmin(okr))
                if r:
                    block = b[run[:r, None] + np.arange(C)[None, :]]
                    flags = (block[:, 3] & 0x80) != 0
                    if flags.any():
                        r = int(np.argmax(flags))  # stop before a new-scan capsule
                        block = block[:r]
                if r:
                    starts = block[:, 2].astype(np.int64) | (
                        (block[:, 3].astype(np.int64) & 0x7F) << 8
                    )
                    pairs_cur.append(np.concatenate([self._prev[None], block[:-1]]))
                    pairs_next.append(starts)
                    prev_start = int(self._prev[2]) | ((int(self._prev[3]) & 0x7F) << 8)
                    steps = np.diff(np.r_[prev_start, starts]) % (360 * 64)
                    plaus = np.flatnonzero((steps > 0) & (steps <= self.MAX_STEP_Q6))
                    if plaus.shape[0]:
                        self._step_q6 = int(steps[plaus[-1]])
                    self._prev = block[-1].copy()
                    caps.extend(run[:r].tolist())
                    pos = int(run[r - 1]) + C
                    self._phase = (self._offset + pos) % C
        if final:
            if n > pos:
                self._drop(n - pos)
                pos = n
            self._close_run()
        else:
            # keep an undecided tail: bytes that may still begin a capsule
            keep_from = int(good[gi]) if waiting else max(pos, n - C + 1)
            if keep_from > pos:
                self._drop(keep_from - pos)
                pos = keep_from
        del self._buf[:pos]
        self._offset += pos
        self.stats.bytes_accepted += C * len(caps)
        self.stats.packets += len(caps)
        self.stats.pending = len(self._buf)
        if not pairs_cur:
            return empty_nodes()
        nodes, _ = decode_capsule_pairs(np.concatenate(pairs_cur), np.concatenate(pairs_next))
        self.stats.nodes += len(nodes)
        return nodes

    def flush(self) -> Nodes:
        """Drop the undecided tail (counted); the last capsule stays an orphan."""
        out = self.feed(b"", final=True)
        if self._prev is not None:
            self.stats.orphan_capsules += 1
            self._prev = None
        return out
