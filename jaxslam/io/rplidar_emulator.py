"""A fake RPLIDAR A1 on a pseudo-terminal pair, with fault injection (host side, for tests/demos).

The emulator owns the master end of a pty and serves the RPLIDAR protocol on it; a client opens the
slave path (:attr:`RPLidarEmulator.port`) with a real ``serial.Serial``, so the driver under test is
the real one. Scans come from a small 2D world (walls and boxes as line segments) seen by a NumPy
ray caster from a fixed pose. Everything random comes from ``numpy.random.default_rng(seed)``: the
same seed gives the same bytes.

Faults (:class:`Faults`) are applied to the scan byte stream only: ``corrupt`` replaces a byte
(XOR with a random non-zero value), ``drop`` removes it, ``stall`` pauses the stream, ``stale_scan``
starts the device already scanning (a previous session left it on), ``stale_bytes`` sends garbage
right before the first answer, ``disconnect_after`` closes the port after that many scan bytes.
The emulator logs what it sent (:class:`EmulatorLog`) so tests can check every packet.

``realtime=True`` paces the data at the A1's rate (2,000 samples/s standard, 4,000 express),
``speed`` times faster when asked; ``realtime=False`` sends as fast as the client reads
(back-pressure, no loss), for tests.

With ``scene`` (a :class:`jaxslam.sim.laser.LiveWorld`: an occupancy-image world, a robot driving
a route, walking people) the scans are those of the moving robot instead: each revolution is cast
from the robot's pose at the revolution's start (revolution ``k`` at ``k / 5.5`` s of the device's
clock, so the truth is the same however fast the client reads), with the sensor model of the
scene. The robot stands at its start until the first scan request. Every revolution that begins
(standard: the start-flagged node; express: the sample where the angle wraps, as the driver
splits) is logged in :attr:`EmulatorLog.truth` as ``(scan, t, x, y, theta)`` when its first packet
is sent, and written to ``truth_path`` (CSV) as it goes; ``scan`` counts the logged revolutions
from 0, so in one clean scan session the driver's scan ``k`` is truth row ``k``.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from dataclasses import dataclass, field

import numpy as np

from jaxslam.errors import ConfigError
from jaxslam.io import rplidar_protocol as P

__all__ = ["Faults", "World", "default_world", "raycast", "EmulatorLog", "RPLidarEmulator"]


# --------------------------------------------------------------------------- world
@dataclass(frozen=True)
class World:
    """A 2D world of line segments (metres) and the sensor pose ``[x, y, theta]`` in it."""

    segments: np.ndarray  # (M, 2, 2)
    pose: tuple[float, float, float] = (3.0, 2.5, 0.3)
    max_range: float = 12.0


def _box(x0, y0, x1, y1):
    c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    return [(c[i], c[(i + 1) % 4]) for i in range(4)]


def default_world() -> World:
    """An 8 m x 6 m room with two boxes and a pillar."""
    segs = _box(0.0, 0.0, 8.0, 6.0) + _box(5.0, 3.5, 6.0, 4.2) + _box(1.0, 4.2, 1.6, 4.8)
    segs += _box(4.6, 1.0, 4.8, 1.2)
    return World(np.asarray(segs, np.float64))


def raycast(world: World, bearings_ccw: np.ndarray) -> np.ndarray:
    """Range (m) along each bearing (radians, counter-clockwise from the sensor's x axis).

    Returns ``inf`` where no segment is hit within ``world.max_range``.
    """
    x, y, th = world.pose
    a = th + np.asarray(bearings_ccw, np.float64)
    d = np.stack([np.cos(a), np.sin(a)], -1)  # (N, 2)
    p = world.segments[:, 0]  # (M, 2)
    e = world.segments[:, 1] - p
    o = np.array([x, y])
    # o + t d = p + u e  ->  t d - u e = p - o
    den = d[:, None, 0] * (-e[None, :, 1]) - d[:, None, 1] * (-e[None, :, 0])  # (N, M)
    w = (p - o)[None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * (-e[None, :, 1]) - w[..., 1] * (-e[None, :, 0])) / den
        u = (d[:, None, 0] * w[..., 1] - d[:, None, 1] * w[..., 0]) / den
    hit = (np.abs(den) > 1e-12) & (t > 1e-9) & (u >= 0) & (u <= 1)
    t = np.where(hit, t, np.inf).min(axis=1)
    return np.where(t <= world.max_range, t, np.inf)


# --------------------------------------------------------------------------- faults and log
@dataclass(frozen=True)
class Faults:
    """Fault injection rates (see the module docstring)."""

    corrupt: float = 0.0
    drop: float = 0.0
    stall: float = 0.0
    stall_s: float = 0.05
    stale_scan: bool = False
    stale_bytes: int = 0
    disconnect_after: int | None = None

    def __post_init__(self) -> None:
        for name in ("corrupt", "drop", "stall"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"Faults.{name} must be in [0, 1], got {v}")
        if self.stall_s < 0 or self.stale_bytes < 0:
            raise ConfigError("Faults.stall_s and Faults.stale_bytes must be >= 0")
        if self.disconnect_after is not None and self.disconnect_after < 0:
            raise ConfigError("Faults.disconnect_after must be >= 0")

    @classmethod
    def from_rate(cls, rate: float) -> Faults:
        """The CLI's ``--faults RATE``: corruption ``rate``, drops ``rate/10``, stalls, stale bytes."""
        if rate <= 0:
            return cls()
        return cls(
            corrupt=rate, drop=rate / 10, stall=min(1.0, rate), stale_scan=True, stale_bytes=64
        )


@dataclass
class EmulatorLog:
    """What the emulator sent. Packets are nodes (standard) or capsules (express), in order."""

    mode: list[str] = field(default_factory=list)  # per scan session: "standard" / "express"
    packets: int = 0
    packet_bytes: list[bytes] = field(default_factory=list)  # clean bytes of each packet
    packet_faulty: list[bool] = field(default_factory=list)  # any byte corrupted or dropped
    packet_sent: list[bytes] = field(default_factory=list)  # bytes of each packet as sent
    packet_session: list[int] = field(default_factory=list)
    true_angle_deg: list[np.ndarray] = field(default_factory=list)  # express: per capsule (32,)
    true_dist_mm: list[np.ndarray] = field(default_factory=list)
    bytes_generated: int = 0
    bytes_written: int = 0
    bytes_corrupted: int = 0
    bytes_dropped: int = 0
    bytes_discarded: int = 0  # realtime mode: device-side overflow when the host does not read
    stalls: int = 0
    stale_written: int = 0
    requests: list[int] = field(default_factory=list)
    truth: list[tuple[int, float, float, float, float]] = field(default_factory=list)
    truth_people: list[np.ndarray] = field(default_factory=list)  # (P, 2) per truth row


_INFO = P.DeviceInfo(model=0x18, firmware=(1, 29), hardware=7, serial_number="00" * 16)
_RATE = P.SampleRate(500, 250)
_BOOT = b"RP LIDAR System.\r\nFirmware Ver 1.29 - rc9, HW Ver 7\r\nModel: 18\r\n"


class RPLidarEmulator:
    """A fake RPLIDAR A1 serving on a pty.

    Args:
        seed: seed of every random choice (noise, faults, serial number).
        faults: fault injection, :class:`Faults`.
        realtime: pace the stream at the device rate (else as fast as the client reads).
        max_packets: stop streaming after this many packets in total (``None``: unlimited).
        world: the simulated world (default :func:`default_world`).
        samples_per_rev: standard-scan samples per revolution (A1: ~360 at 5.5 Hz).
        range_noise_mm: standard deviation of the range noise.
        dropout: probability that a sample has no return (distance 0).
        scene: a :class:`jaxslam.sim.laser.LiveWorld` to serve instead of ``world`` (see the module
            docstring); its sensor model replaces ``range_noise_mm`` and ``dropout``.
        speed: with ``realtime``, pace the stream this many times faster than the device.
        truth_path: CSV written with the truth rows (``scan,t,x,y,theta``) while serving a scene.
    """

    def __init__(
        self,
        *,
        seed: int = 0,
        faults: Faults | None = None,
        realtime: bool = True,
        max_packets: int | None = None,
        world: World | None = None,
        samples_per_rev: int = 360,
        range_noise_mm: float = 2.0,
        dropout: float = 0.02,
        chunk_packets: int = 64,
        scene=None,
        speed: float = 1.0,
        truth_path=None,
    ) -> None:
        if samples_per_rev < 32 or chunk_packets < 1:
            raise ConfigError("samples_per_rev must be >= 32 and chunk_packets >= 1")
        if not speed > 0:
            raise ConfigError(f"speed must be > 0, got {speed}")
        if truth_path is not None and scene is None:
            raise ConfigError("truth_path needs a scene (a moving robot in a world)")
        self.seed = int(seed)
        self.faults = faults or Faults()
        self.realtime = bool(realtime)
        self.max_packets = max_packets
        self.world = world or default_world()
        self.samples_per_rev = int(samples_per_rev)
        self.range_noise_mm = float(range_noise_mm)
        self.dropout = float(dropout)
        self.chunk_packets = int(chunk_packets)
        self.scene = scene
        self.speed = float(speed)
        self.truth_path = truth_path
        self._truth_file = None
        self._wq: list[tuple[bytes, object]] = []  # scene mode: packets generated ahead
        self._rev_logged = False  # the scene's current revolution has its truth row
        self._scene_started = False
        self._measure_calls = 0
        self._xprev: float | None = None  # express: angle of the last sample generated
        self._seen_mid = True
        self._rng = np.random.default_rng(self.seed)
        self._fault_rng = np.random.default_rng([self.seed, 1])
        serial = self._rng.integers(0, 256, 16).astype(np.uint8).tobytes().hex().upper()
        self.info = P.DeviceInfo(_INFO.model, _INFO.firmware, _INFO.hardware, serial)
        self.health = P.Health(0, 0)
        self.log = EmulatorLog()
        self.motor_pwm = 0
        self._master: int | None = None
        self._slave: int | None = None
        self.port: str | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._idle = threading.Event()
        self._lock = threading.Lock()
        self._out = bytearray()
        self._mode: str | None = None
        self._rev = 0
        self._sample = 0
        self._cap_angle = 0.0
        self._cap_first = True
        self._scan_bytes = 0
        self._first_request = True
        self._next_emit = 0.0
        self.error: BaseException | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Open the pty and start serving; return the port path."""
        if self._thread is not None:
            return self.port  # type: ignore[return-value]
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        if self.truth_path is not None:
            self._truth_file = open(self.truth_path, "w")  # noqa: SIM115 - closed in stop()
            self._truth_file.write("scan,t,x,y,theta\n")
            self._truth_file.flush()
        if self.faults.stale_scan:
            self._begin_scan("standard")
        self._thread = threading.Thread(target=self._serve, name="rplidar-emulator", daemon=True)
        self._thread.start()
        return self.port

    def stop(self, timeout: float = 2.0) -> None:
        """Stop serving and close the pty (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._close_fds()
        if self._truth_file is not None:
            self._truth_file.close()
            self._truth_file = None

    def disconnect(self) -> None:
        """Simulate unplugging the device: hang the pty up now."""
        self._stop.set()
        if self._thread is not None and threading.current_thread() is not self._thread:
            self._thread.join(2.0)
        self._hang_up()

    def _hang_up(self) -> None:
        """Close the master side only. The emulator keeps its slave descriptor until
        :meth:`stop`, so the pty's number stays taken: a driver that reconnects to the old path
        finds no device, never another process's pty that got the same number (pty numbers are
        reused as soon as both sides are closed)."""
        fd, self._master = self._master, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass

    def _close_fds(self) -> None:
        for name in ("_master", "_slave"):
            fd = getattr(self, name)
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
                setattr(self, name, None)

    def __enter__(self) -> RPLidarEmulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def scanning(self) -> str | None:
        return self._mode

    def wait_done(self, timeout: float) -> bool:
        """Wait until ``max_packets`` were generated and every byte was written to the pty."""
        return self._idle.wait(timeout)

    # ------------------------------------------------------------------ serving
    def _serve(self) -> None:
        inbuf = bytearray()
        try:
            while not self._stop.is_set():
                fd = self._master
                if fd is None:
                    return
                want_w = bool(self._out)
                r, w, _ = select.select(
                    [fd], [fd] if want_w else [], [], 0.005 if self._mode else 0.02
                )
                if r:
                    try:
                        data = os.read(fd, 4096)
                    except BlockingIOError:
                        data = b""
                    except OSError:
                        data = b""
                    if data:
                        inbuf += data
                        self._handle_requests(inbuf)
                if self._mode:
                    self._generate()
                if self._out:
                    try:
                        k = os.write(fd, bytes(self._out[:65536]))
                        del self._out[:k]
                        self.log.bytes_written += k
                    except BlockingIOError:
                        pass
                    except OSError:
                        return
                if (
                    self.max_packets is not None
                    and self.log.packets >= self.max_packets
                    and not self._out
                ):
                    self._mode = None
                    self._idle.set()
                if (
                    self.faults.disconnect_after is not None
                    and self._scan_bytes >= self.faults.disconnect_after
                ):
                    self._hang_up()
                    return
        except BaseException as e:  # noqa: BLE001 - stored for the test to see
            self.error = e

    def _send(self, data: bytes) -> None:
        self._out += data

    def _handle_requests(self, buf: bytearray) -> None:
        while buf:
            i = buf.find(bytes([P.SYNC]))
            if i < 0:
                buf.clear()
                return
            del buf[:i]
            if len(buf) < 2:
                return
            cmd = buf[1]
            if cmd & 0x80:
                if len(buf) < 3 or len(buf) < 4 + buf[2]:
                    return
                size = buf[2]
                pkt = bytes(buf[: 4 + size])
                chk = 0
                for x in pkt[:-1]:
                    chk ^= x
                del buf[: 4 + size]
                if chk != pkt[-1]:
                    continue  # bad checksum: the device ignores the request
                payload = pkt[3:-1]
            else:
                del buf[:2]
                payload = b""
            self._on_request(cmd, payload)

    def _on_request(self, cmd: int, payload: bytes) -> None:
        self.log.requests.append(cmd)
        if self._first_request and self.faults.stale_bytes:
            garbage = self._fault_rng.integers(0, 256, self.faults.stale_bytes).astype(np.uint8)
            self._send(garbage.tobytes())
            self.log.stale_written += self.faults.stale_bytes
        self._first_request = False
        if cmd == P.CMD_STOP:
            self._mode = None
        elif cmd == P.CMD_RESET:
            self._mode = None
            self.motor_pwm = 0
            self._send(_BOOT)
        elif cmd == P.CMD_GET_INFO:
            self._send(P.encode_descriptor(20, 0, P.TYPE_INFO) + P.encode_info(self.info))
        elif cmd == P.CMD_GET_HEALTH:
            self._send(P.encode_descriptor(3, 0, P.TYPE_HEALTH) + P.encode_health(self.health))
        elif cmd == P.CMD_GET_SAMPLERATE:
            self._send(P.encode_descriptor(4, 0, P.TYPE_SAMPLERATE) + P.encode_samplerate(_RATE))
        elif cmd in (P.CMD_SCAN, P.CMD_FORCE_SCAN, P.CMD_EXPRESS_SCAN):
            self._scene_started = True  # the robot starts driving at the first scan request
        if cmd in (P.CMD_SCAN, P.CMD_FORCE_SCAN):
            self._send(P.encode_descriptor(5, 1, P.TYPE_SCAN))
            self._begin_scan("standard")
        elif cmd == P.CMD_EXPRESS_SCAN:
            self._send(P.encode_descriptor(84, 1, P.TYPE_EXPRESS))
            self._begin_scan("express")
        elif cmd == P.CMD_SET_MOTOR_PWM and len(payload) == 2:
            self.motor_pwm = int.from_bytes(payload, "little")

    def _begin_scan(self, mode: str) -> None:
        self._mode = mode
        self.log.mode.append(mode)
        self._sample = 0
        self._cap_first = True
        self._cap_angle = float(self._rng.uniform(0, 360))
        self._next_emit = time.monotonic()
        self._wq.clear()  # a new session: what was generated ahead is never sent
        self._xprev, self._seen_mid = None, True

    def stream(self, n_packets: int, mode: str = "standard") -> bytes:
        """Bytes of one scan session of ``n_packets`` packets with the faults applied, without a
        pty (offline measurements); logged in :attr:`log` like a served session.

        Raises:
            ConfigError: ``mode`` is not ``"standard"`` or ``"express"``, or the emulator serves.
        """
        if mode not in ("standard", "express"):
            raise ConfigError(f"mode must be 'standard' or 'express', got {mode!r}")
        if self._thread is not None:
            raise ConfigError("stream() is for an emulator that is not serving")
        self._scene_started = True  # a stream is a scan session: the robot drives
        self._begin_scan(mode)
        pkts, truth = self._standard(n_packets) if mode == "standard" else self._express(n_packets)
        self._out.clear()
        self._emit_packets(pkts, truth)
        data = bytes(self._out)
        self._out.clear()
        self._mode = None
        return data

    # ------------------------------------------------------------------ data generation
    def _generate(self) -> None:
        if len(self._out) > 16384:  # the client is not reading
            if not self.realtime:
                return
        now = time.monotonic()
        if self.realtime and now < self._next_emit:
            return
        remaining = None if self.max_packets is None else self.max_packets - self.log.packets
        if remaining is not None and remaining <= 0:
            return
        if self._mode == "standard":
            per = 1
            period = 1.0 / 2000.0 / self.speed
        else:
            per = 32
            period = 32.0 / 4000.0 / self.speed
        if self.realtime:
            k = max(1, int((now - self._next_emit) / period) + 1)
            k = min(k, int(self.chunk_packets * max(1.0, self.speed)))
            self._next_emit += k * period
        else:
            k = self.chunk_packets
        if remaining is not None:
            k = min(k, remaining)
        pkts, truth = self._standard(k) if self._mode == "standard" else self._express(k)
        del per
        self._emit_packets(pkts, truth)

    def _ranges_mm(self, angles_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noisy ranges (mm, 0 = no return) for device angles (clockwise degrees)."""
        r = raycast(self.world, -np.deg2rad(angles_deg))
        mm = r * 1000.0 + self._rng.normal(0.0, self.range_noise_mm, r.shape)
        ok = np.isfinite(mm) & (self._rng.random(r.shape) >= self.dropout) & (mm > 150.0)
        return np.where(ok, mm, 0.0), ok

    def _standard(self, k: int) -> tuple[list[bytes], None]:
        if self.scene is not None:
            while len(self._wq) < k:
                self._scene_standard_revolution()
            return self._pop_scene(k), None
        n = self.samples_per_rev
        idx = self._sample + np.arange(k)
        self._sample += k
        j = idx % n
        ang = (j * (360.0 / n) + 0.15 + self._rng.uniform(-0.05, 0.05, k)) % 360.0
        mm, ok = self._ranges_mm(ang)
        q = np.where(ok, self._rng.integers(10, 48, k), 0)
        start = j == 0
        raw = P.encode_nodes(
            start, q, np.round(ang * 64).astype(np.int64), np.round(mm * 4).astype(np.int64)
        )
        return [raw[i * 5 : i * 5 + 5] for i in range(k)], None

    def _express(self, k: int) -> tuple[list[bytes], list[tuple[np.ndarray, np.ndarray]]]:
        if self.scene is not None:
            truth: list[tuple[np.ndarray, np.ndarray]] = []
            while len(self._wq) < k:
                self._scene_express_capsules()
            pkts = self._pop_scene(k, truth)
            return pkts, truth
        pkts, truth = [], []
        for _ in range(k):
            s_q6, first, off, true_ang = self._next_capsule()
            mm, _ = self._ranges_mm(true_ang)
            mm = np.round(mm)
            pkts.append(P.encode_capsule(s_q6, first, mm * 4, off))
            truth.append((true_ang, mm))
        return pkts, truth

    def _next_capsule(self):
        """The next express capsule's start angle (q6), start flag, 32 angle offsets and the true
        angles of its samples; advances the capsule angle (360 * 32 / 720 deg per capsule at 720
        samples per revolution, with jitter)."""
        step = 360.0 * 32 / (2 * self.samples_per_rev)
        s_q6 = int(round(self._cap_angle * 64)) % (360 * 64)
        nxt = (self._cap_angle + step + self._rng.uniform(-0.2, 0.2)) % 360.0
        n_q6 = int(round(nxt * 64)) % (360 * 64)
        diff = (n_q6 - s_q6) / 64.0
        if diff < 0:
            diff += 360.0
        off = self._rng.integers(0, 64, 32)
        true_ang = (s_q6 / 64.0 + np.arange(32) * diff / 32.0 - off / 8.0) % 360.0
        first = self._cap_first
        self._cap_first = False
        self._cap_angle = nxt
        return s_q6, first, off, true_ang

    # ------------------------------------------------------------------ scene (moving robot)
    def _scene_revolution_start(self):
        """A revolution begins: advance the scene unless its current one has no truth row yet.
        Before the first scan request (a device left scanning) the robot stands and nothing is
        logged: the driver flushes those bytes."""
        sc = self.scene
        if sc.revolution < 0 or (self._rev_logged and self._scene_started):
            sc.next_revolution()
        if not self._scene_started:
            return None
        self._rev_logged = True
        pose = np.asarray(sc._robot.pose, np.float64)
        ppl = np.asarray(sc._people.position, np.float64)[: sc.people_count]
        t = sc.revolution * sc.lidar.period
        return (float(t), float(pose[0]), float(pose[1]), float(pose[2])), ppl

    def _scene_measure(self, angles_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.scene.revolution < 0:
            self.scene.next_revolution()  # a partial revolution before the first start: at rest
        self._measure_calls += 1
        r, q = self.scene.measure(-np.deg2rad(angles_deg), self._measure_calls)
        return r * 1000.0, q

    def _log_truth(self, row) -> None:
        (t, x, y, th), ppl = row
        k = len(self.log.truth)
        self.log.truth.append((k, t, x, y, th))
        self.log.truth_people.append(ppl)
        if self._truth_file is not None:
            self._truth_file.write(f"{k},{t:.6f},{x:.6f},{y:.6f},{th:.6f}\n")
            self._truth_file.flush()

    def _pop_scene(self, k: int, truth: list | None = None) -> list[bytes]:
        items, self._wq[:k] = self._wq[:k], []
        pkts = []
        for pkt, extra in items:
            row, tr = extra if truth is not None else (extra, None)
            if row is not None:
                self._log_truth(row)
            if truth is not None:
                truth.append(tr)
            pkts.append(pkt)
        return pkts

    def _scene_standard_revolution(self) -> None:
        n = self.samples_per_rev
        j = np.arange(n)
        ang = (j * (360.0 / n) + 0.15 + self._rng.uniform(-0.05, 0.05, n)) % 360.0
        row = self._scene_revolution_start()
        mm, q = self._scene_measure(ang)
        raw = P.encode_nodes(
            j == 0, q, np.round(ang * 64).astype(np.int64), np.round(mm * 4).astype(np.int64)
        )
        self._wq.extend((raw[i * 5 : i * 5 + 5], row if i == 0 else None) for i in range(n))

    def _scene_express_capsules(self) -> None:
        """Capsules up to the one where the angle wraps (a revolution begins, as the driver's
        grouping sees it: past the far side since the last start), cast from the pose of the
        revolution each sample belongs to."""
        caps, angs, wrap_at = [], [], None
        for _ in range(64):
            s_q6, first, off, true_ang = self._next_capsule()
            caps.append((s_q6, first, off))
            for i, a in enumerate(true_ang):
                if self._xprev is not None and a < self._xprev - 180.0 and self._seen_mid:
                    wrap_at = 32 * (len(caps) - 1) + i
                    self._seen_mid = False
                if 90.0 <= a <= 270.0:
                    self._seen_mid = True
                self._xprev = float(a)
            angs.append(true_ang)
            if wrap_at is not None:
                break
        ang = np.concatenate(angs)
        w = ang.shape[0] if wrap_at is None else wrap_at
        mm = np.zeros(ang.shape[0])
        row = None
        if w > 0:
            mm[:w], _ = self._scene_measure(ang[:w])
        if wrap_at is not None:
            row = self._scene_revolution_start()
            mm[w:], _ = self._scene_measure(ang[w:])
        mm = np.round(mm)
        for c, (s_q6, first, off) in enumerate(caps):
            d = mm[32 * c : 32 * c + 32]
            pkt = P.encode_capsule(s_q6, first, d * 4, off)
            last = c == len(caps) - 1
            self._wq.append((pkt, (row if last else None, (ang[32 * c : 32 * c + 32], d))))

    def _emit_packets(self, pkts: list[bytes], truth) -> None:
        f = self.faults
        raw = np.frombuffer(b"".join(pkts), np.uint8).copy()
        sizes = np.array([len(p) for p in pkts])
        owner = np.repeat(np.arange(len(pkts)), sizes)
        faulty = np.zeros(len(pkts), bool)
        keep = np.ones(raw.shape[0], bool)
        if f.corrupt > 0:
            cm = self._fault_rng.random(raw.shape[0]) < f.corrupt
            raw[cm] ^= self._fault_rng.integers(1, 256, int(cm.sum())).astype(np.uint8)
            faulty[owner[cm]] = True
            self.log.bytes_corrupted += int(cm.sum())
        if f.drop > 0:
            dm = self._fault_rng.random(raw.shape[0]) < f.drop
            keep &= ~dm
            faulty[owner[dm]] = True
            self.log.bytes_dropped += int(dm.sum())
        session = len(self.log.mode) - 1
        sent = raw[keep]
        cuts = np.cumsum(np.bincount(owner[keep], minlength=len(pkts)))[:-1]
        self.log.packet_sent.extend(x.tobytes() for x in np.split(sent, cuts))
        self.log.packet_bytes.extend(pkts)
        self.log.packet_faulty.extend(faulty.tolist())
        self.log.packet_session.extend([session] * len(pkts))
        if truth is not None:
            for a, d in truth:
                self.log.true_angle_deg.append(a)
                self.log.true_dist_mm.append(d)
        self.log.packets += len(pkts)
        self.log.bytes_generated += raw.shape[0]
        data = sent.tobytes()
        if f.stall > 0 and self._fault_rng.random() < f.stall:
            self.log.stalls += 1
            self._next_emit = time.monotonic() + f.stall_s
            if not self.realtime:
                time.sleep(f.stall_s)
        if self.realtime and len(self._out) > 65536:
            self.log.bytes_discarded += len(data)  # device-side overflow: host not reading
        else:
            self._send(data)
        self._scan_bytes += len(data)
