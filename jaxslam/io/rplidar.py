"""RPLIDAR A1 driver (host side, pyserial): scans as NumPy arrays, with resync and counters.

Typical use::

    from jaxslam.io.rplidar import RPLidar, scans_to_padded
    with RPLidar("/dev/ttyUSB0") as lidar:          # A1: 115200 baud, motor by DTR
        print(lidar.get_info(), lidar.get_health())
        for scan in lidar.iter_scans(max_scans=10):  # starts motor + scan cleanly
            print(scan.angle_rad.shape, scan.range_m.max())
        print(lidar.stats)                           # dropped bytes/packets, overflow, ...

Angles are the device's: clockwise from the sensor's front, in radians in ``[0, 2 pi)``.
:func:`scan_to_points` / :func:`scans_to_padded` turn scans into points in the usual right-handed
sensor frame (x forward, y left; counter-clockwise bearing ``-angle``), padded with a mask, which
is what the registration and SLAM kernels take.

Robustness: every start is a *clean start* (STOP, wait, flush stale input, repeat while bytes keep
coming, then the request), the descriptor is searched for past stale bytes and checked against
the one expected, a reader thread drains the port into a bounded queue (overflow is counted, never
blocks the port, so the stream stays aligned), and every failure reaches the caller as a named error
(:class:`~jaxslam.errors.RPLidarTimeout`, :class:`~jaxslam.errors.RPLidarProtocolError`,
:class:`~jaxslam.errors.RPLidarError`). Standard nodes that pass the byte checks but that the
device cannot send (angle >= 360 deg, out of sequence, quality/distance mismatch) are rejected by
the parser's :class:`~jaxslam.io.rplidar_protocol.NodeScreen` and counted in :attr:`RPLidar.stats`.
:func:`record_scans` keeps the completed revolutions when the device goes away and can reconnect
with a bounded back-off.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from jaxslam.errors import RPLidarError, RPLidarProtocolError, RPLidarTimeout
from jaxslam.io import rplidar_protocol as P
from jaxslam.io.rplidar_protocol import DeviceInfo, Health, Nodes, SampleRate

__all__ = [
    "RPLidar",
    "Scan",
    "DeviceInfo",
    "Health",
    "SampleRate",
    "group_scans",
    "Recording",
    "record_scans",
    "scan_to_points",
    "scans_to_padded",
    "scans_to_arrays",
    "read_calibration_csv",
    "calibration_report",
    "CalibrationReport",
    "points_report",
    "sets_report",
    "DEFAULT_BAUDRATE",
    "FAST_BAUDRATE",
]

DEFAULT_BAUDRATE = 115200  # A1, A2M8
FAST_BAUDRATE = 256000  # A2M7, A3, S1

_EXPECTED = {
    "GET_INFO": P.Descriptor(20, 0, P.TYPE_INFO),
    "GET_HEALTH": P.Descriptor(3, 0, P.TYPE_HEALTH),
    "GET_SAMPLERATE": P.Descriptor(4, 0, P.TYPE_SAMPLERATE),
    "SCAN": P.Descriptor(5, 1, P.TYPE_SCAN),
    "EXPRESS_SCAN": P.Descriptor(84, 1, P.TYPE_EXPRESS),
}


class Scan(NamedTuple):
    """One revolution.

    Attributes:
        angle_rad: (N,) device angle, clockwise from the front, radians.
        range_m: (N,) range in metres (0 = no return).
        quality: (N,) signal quality.
        lost: nodes known to be lost inside this revolution (reader overflow).
    """

    angle_rad: np.ndarray
    range_m: np.ndarray
    quality: np.ndarray
    lost: int = 0

    def __len__(self) -> int:
        return int(self.angle_rad.shape[0])


def _scan_from_nodes(nodes: Nodes, lost: int = 0) -> Scan:
    return Scan(
        np.deg2rad(nodes.angle_q6 / 64.0), nodes.distance_q2 / 4000.0, nodes.quality.copy(), lost
    )


WRAP_DEG = 30.0  # a revolution starts within this many degrees of 0


def group_scans(
    nodes: Nodes,
    carry: Nodes | None = None,
    prev_angle_q6: int | None = None,
    require_wrap: bool = True,
    split_on_wrap: bool = False,
) -> tuple[list[Nodes], Nodes | None]:
    """Split nodes into revolutions at the start flags.

    With ``require_wrap`` (default), a start flag begins a revolution only near 0 deg (within
    ``WRAP_DEG``) and once the open revolution has passed the far side (a node between 90 and
    270 deg): standard nodes carry no checksum, and a corrupted flag bit then does not split a
    revolution.

    Args:
        nodes: new nodes.
        carry: the unfinished revolution so far (``None`` before the first start flag).
        prev_angle_q6: angle of the node just before ``nodes`` when ``carry`` is ``None``.
        require_wrap: check the flag's angle as above; ``False`` trusts every flag.
        split_on_wrap: also start a revolution where the angle wraps (from above ``360 -
            WRAP_DEG`` to below ``WRAP_DEG``) without a flag, e.g. when the capsule holding the
            flagged node was lost (express scans, whose angles are checksummed).

    Returns:
        ``(complete, carry)``: the revolutions closed in ``nodes`` and the new unfinished one.
        Nodes before the first start ever seen are discarded.
    """
    start = np.asarray(nodes.start, bool)
    if (require_wrap and start.any()) or (split_on_wrap and len(nodes)):
        a = np.asarray(nodes.angle_q6)
        near0 = (a < WRAP_DEG * 64) | (a > (360 - WRAP_DEG) * 64)
        mid = (a >= 90 * 64) & (a <= 270 * 64)
        flagged = start & near0 if require_wrap else start
        if split_on_wrap:
            prev = np.empty(len(nodes), np.int64)
            prev[1:] = a[:-1]
            if carry is not None and len(carry):
                prev[0] = int(carry.angle_q6[-1])
            else:
                prev[0] = -1 if prev_angle_q6 is None else int(prev_angle_q6)
            flagged = flagged | ((prev > (360 - WRAP_DEG) * 64) & (a < WRAP_DEG * 64))
        cand = np.flatnonzero(flagged)
        keep = np.zeros(len(nodes), bool)
        if carry is None:
            seen = True  # the first flag ever opens a revolution
        else:
            ca = np.asarray(carry.angle_q6)
            seen = bool(np.any((ca >= 90 * 64) & (ca <= 270 * 64)))
        cmid = np.r_[0, np.cumsum(mid)]  # cmid[j] = mid nodes among nodes[:j]
        last = 0  # the open revolution's nodes in `nodes` begin here
        for i in cand.tolist():
            seen = seen or bool(cmid[i] - cmid[last] > 0)
            if seen:
                keep[i] = True
                last = i
                seen = False
        start = keep
    starts = np.flatnonzero(start)
    out: list[Nodes] = []
    if starts.shape[0] == 0:
        if carry is None:
            return out, None
        return out, P.concat_nodes([carry, nodes])
    first = int(starts[0])
    if carry is not None:
        out.append(P.concat_nodes([carry, _slice(nodes, 0, first)]))
    bounds = list(starts) + [len(nodes)]
    for a, b in zip(bounds[:-2], bounds[1:-1], strict=False):
        out.append(_slice(nodes, int(a), int(b)))
    return out, _slice(nodes, int(bounds[-2]), len(nodes))


def _slice(n: Nodes, a: int, b: int) -> Nodes:
    return Nodes(*(getattr(n, f)[a:b] for f in Nodes._fields))


def scan_to_points(scan: Scan, min_range: float = 0.15, max_range: float = 12.0):
    """Points (N, 2) of one scan in the sensor frame (x forward, y left) and their mask."""
    r = np.asarray(scan.range_m, np.float64)
    a = -np.asarray(scan.angle_rad, np.float64)  # clockwise -> counter-clockwise
    mask = (r >= min_range) & (r <= max_range)
    pts = np.stack([r * np.cos(a), r * np.sin(a)], -1)
    return np.where(mask[:, None], pts, 0.0), mask


def scans_to_arrays(scans: list[Scan], max_points: int | None = None) -> dict[str, np.ndarray]:
    """Pad scans to ``(S, N)`` arrays: ``angle_rad``, ``range_m``, ``quality`` and ``count``.

    Points past ``max_points`` are cut (``count`` says how many were kept).
    """
    counts = np.array([len(s) for s in scans], np.int64)
    n = int(max_points if max_points is not None else (counts.max() if len(scans) else 0))
    S = len(scans)
    ang = np.zeros((S, n))
    rng = np.zeros((S, n))
    qual = np.zeros((S, n), np.int64)
    for i, s in enumerate(scans):
        k = min(len(s), n)
        ang[i, :k] = s.angle_rad[:k]
        rng[i, :k] = s.range_m[:k]
        qual[i, :k] = s.quality[:k]
    return {"angle_rad": ang, "range_m": rng, "quality": qual, "count": np.minimum(counts, n)}


def scans_to_padded(
    scans: list[Scan] | dict[str, np.ndarray],
    max_points: int | None = None,
    min_range: float = 0.15,
    max_range: float = 12.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Padded points ``(S, N, 2)`` (sensor frame, metres) and mask ``(S, N)`` for the kernels.

    Accepts a list of :class:`Scan` or the dict of :func:`scans_to_arrays` (e.g. a recording).
    Padding and out-of-range returns (``range < min_range`` or ``> max_range``, 0 = no return)
    are masked out.
    """
    arr = scans if isinstance(scans, dict) else scans_to_arrays(scans, max_points)
    ang = np.asarray(arr["angle_rad"], np.float64)
    r = np.asarray(arr["range_m"], np.float64)
    cnt = np.asarray(arr["count"])
    if max_points is not None and ang.shape[1] != max_points:
        pad = max_points - ang.shape[1]
        if pad > 0:
            ang = np.pad(ang, ((0, 0), (0, pad)))
            r = np.pad(r, ((0, 0), (0, pad)))
        else:
            ang, r = ang[:, :max_points], r[:, :max_points]
        cnt = np.minimum(cnt, max_points)
    inside = np.arange(ang.shape[1])[None, :] < cnt[:, None]
    mask = inside & (r >= min_range) & (r <= max_range)
    a = -ang
    pts = np.stack([r * np.cos(a), r * np.sin(a)], -1)
    return np.where(mask[..., None], pts, 0.0), mask


class RPLidar:
    """Driver of one RPLIDAR on a serial port.

    Args:
        port: device path (``/dev/ttyUSB0``, a pty path) or an already open ``serial.Serial``-like
            object (``read``, ``write``, ``in_waiting``, ``reset_input_buffer``, ``close``).
        baudrate: 115200 for the A1/A2M8, 256000 for A2M7/A3/S1.
        timeout: seconds to wait for an answer or for scan data before ``RPLidarTimeout``.
        motor: ``"dtr"`` (A1/A2 USB adapter: DTR low = motor on), ``"pwm"`` (SET_MOTOR_PWM command,
            boards that need it), ``"both"`` or ``None`` (the motor is driven elsewhere).
        pwm: duty value for the PWM command (0..1023).
        queue_size: node batches the reader may hold before counting overflow.
        stop_wait: seconds to wait after STOP before flushing input (SDK: >= 1 ms).
        motor_wait: seconds to let the motor spin up before the first scan.
        reset_wait: seconds to wait after RESET (the device reboots).
        express_extrapolate: decode an express capsule whose successor was lost with the last
            start-angle step (see :class:`~jaxslam.io.rplidar_protocol.ExpressParser`).
    """

    def __init__(
        self,
        port,
        baudrate: int = DEFAULT_BAUDRATE,
        timeout: float = 1.0,
        *,
        motor: str | None = "dtr",
        pwm: int = 660,
        queue_size: int = 256,
        stop_wait: float = 0.02,
        motor_wait: float = 0.0,
        reset_wait: float = 0.5,
        express_extrapolate: bool = False,
    ) -> None:
        if motor not in ("dtr", "pwm", "both", None):
            raise RPLidarError(f"motor must be 'dtr', 'pwm', 'both' or None, got {motor!r}")
        if not 0 <= pwm <= 1023:
            raise RPLidarError(f"pwm must be in 0..1023, got {pwm}")
        if timeout <= 0 or queue_size < 1:
            raise RPLidarError("timeout must be > 0 and queue_size >= 1")
        self._port_arg = port
        self.baudrate = int(baudrate)
        self.timeout = float(timeout)
        self.motor = motor
        self.pwm = int(pwm)
        self.queue_size = int(queue_size)
        self.stop_wait = float(stop_wait)
        self.motor_wait = float(motor_wait)
        self.reset_wait = float(reset_wait)
        self.express_extrapolate = bool(express_extrapolate)
        self._ser = None
        self._owns_serial = False
        self._queue: queue.Queue = queue.Queue(self.queue_size)
        self._thread: threading.Thread | None = None
        self._halt = threading.Event()
        self._error: BaseException | None = None
        self._parser: P.StandardParser | P.ExpressParser | None = None
        self._lock = threading.Lock()
        self._counters = {
            "stale_bytes": 0,
            "overflow_batches": 0,
            "overflow_nodes": 0,
            "nodes_delivered": 0,
            "restarts": 0,
        }
        self._pending_lost = 0
        self.dtr_supported: bool | None = None
        self.scanning: str | None = None

    # ------------------------------------------------------------------ connection
    def connect(self) -> RPLidar:
        """Open the port (no-op when open)."""
        if self._ser is not None:
            return self
        if isinstance(self._port_arg, str):
            import serial

            try:
                self._ser = serial.Serial(
                    self._port_arg,
                    self.baudrate,
                    timeout=min(self.timeout, 0.05),
                    write_timeout=self.timeout,
                )
            except (serial.SerialException, OSError, ValueError) as e:
                raise RPLidarError(
                    f"cannot open {self._port_arg!r} at {self.baudrate} baud: {e}"
                ) from e
            self._owns_serial = True
        else:
            self._ser = self._port_arg
        return self

    def close(self) -> None:
        """Stop the reader and close the port (if this driver opened it)."""
        self._stop_reader()
        if self._ser is not None and self._owns_serial:
            try:
                self._ser.close()
            except Exception:  # noqa: BLE001 - closing a dead port
                pass
        self._ser = None

    def __enter__(self) -> RPLidar:
        return self.connect()

    def __exit__(self, *exc) -> None:
        try:
            if self._ser is not None:
                try:
                    self.stop()
                finally:
                    self.stop_motor()
        except RPLidarError:
            pass  # the port may be gone (disconnect); closing must still happen
        finally:
            self.close()

    @property
    def serial(self):
        if self._ser is None:
            raise RPLidarError(
                "not connected: call connect() or use the driver as a context manager"
            )
        return self._ser

    # ------------------------------------------------------------------ low level
    def _write(self, data: bytes) -> None:
        try:
            self.serial.write(data)
            flush = getattr(self.serial, "flush", None)
            if flush is not None:
                flush()
        except RPLidarError:
            raise
        except Exception as e:  # noqa: BLE001 - serial errors differ by backend
            raise RPLidarError(f"serial write failed (device disconnected?): {e}") from e

    def _read_exact(self, n: int, what: str, deadline: float) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            if time.monotonic() > deadline:
                raise RPLidarTimeout(
                    f"timeout waiting for {what}: expected {n} bytes, got {len(buf)}: {bytes(buf).hex(' ')}"
                )
            try:
                chunk = self.serial.read(n - len(buf))
            except Exception as e:  # noqa: BLE001
                raise RPLidarError(f"serial read failed (device disconnected?): {e}") from e
            buf += chunk
        return bytes(buf)

    def _in_waiting(self) -> int:
        try:
            return int(self.serial.in_waiting)
        except Exception as e:  # noqa: BLE001
            raise RPLidarError(f"serial port failed (device disconnected?): {e}") from e

    def _flush_input(self) -> int:
        n = self._in_waiting()
        try:
            self.serial.reset_input_buffer()
        except Exception as e:  # noqa: BLE001
            raise RPLidarError(f"serial port failed (device disconnected?): {e}") from e
        return n

    def clean_start(self, tries: int = 5) -> int:
        """STOP, wait, flush stale input; repeat while bytes keep coming. Returns bytes flushed."""
        self._stop_reader()
        flushed = 0
        for _ in range(tries):
            self._write(P.make_request(P.CMD_STOP))
            time.sleep(self.stop_wait)
            flushed += self._flush_input()
            time.sleep(self.stop_wait)
            if self._in_waiting() == 0:
                break
        else:
            raise RPLidarProtocolError(
                f"device keeps sending after {tries} STOP requests ({flushed} bytes flushed)"
            )
        with self._lock:
            self._counters["stale_bytes"] += flushed
        self.scanning = None
        return flushed

    def _request(self, name: str, cmd: int, payload: bytes | None = None) -> P.Descriptor:
        """Send a request and read its descriptor (skipping stale bytes before ``A5 5A``)."""
        exp = _EXPECTED[name]
        self._write(P.make_request(cmd, payload))
        deadline = time.monotonic() + self.timeout
        skipped = bytearray()
        window = bytearray()
        limit = 4096
        while True:
            b = self._read_exact(1, f"descriptor of {name} (a5 5a ...)", deadline)
            window += b
            if len(window) >= 2 and window[-2] == P.SYNC and window[-1] == P.SYNC2:
                skipped += window[:-2]
                break
            if len(window) > limit:
                raise RPLidarProtocolError(
                    f"{name}: expected descriptor a5 5a, got {len(window)} bytes without it: "
                    f"{bytes(window[:32]).hex(' ')} ..."
                )
        if skipped:
            with self._lock:
                self._counters["stale_bytes"] += len(skipped)
        raw = b"\xa5\x5a" + self._read_exact(5, f"descriptor of {name}", deadline)
        desc = P.decode_descriptor(raw)
        if desc != exp:
            raise RPLidarProtocolError(
                f"{name}: expected descriptor length {exp.length} mode {exp.mode} type 0x{exp.dtype:02x}, "
                f"got length {desc.length} mode {desc.mode} type 0x{desc.dtype:02x} ({raw.hex(' ')})"
            )
        return desc

    def _query(self, name: str, cmd: int) -> bytes:
        self.clean_start()
        desc = self._request(name, cmd)
        return self._read_exact(desc.length, f"{name} answer", time.monotonic() + self.timeout)

    # ------------------------------------------------------------------ commands
    def get_info(self) -> DeviceInfo:
        """Model, firmware, hardware revision and serial number."""
        return P.decode_info(self._query("GET_INFO", P.CMD_GET_INFO))

    def get_health(self) -> Health:
        """Health status (Good/Warning/Error) and error code."""
        return P.decode_health(self._query("GET_HEALTH", P.CMD_GET_HEALTH))

    def get_samplerate(self) -> SampleRate:
        """Microseconds per sample in standard and express scans."""
        return P.decode_samplerate(self._query("GET_SAMPLERATE", P.CMD_GET_SAMPLERATE))

    def _set_dtr(self, value: bool) -> None:
        try:
            self.serial.dtr = value
            self.dtr_supported = True
        except Exception:  # noqa: BLE001 - a pty or an adapter without modem lines
            self.dtr_supported = False

    def start_motor(self) -> None:
        """Spin the motor: DTR low (A1 adapter) and/or the SET_MOTOR_PWM command."""
        if self.motor in ("dtr", "both"):
            self._set_dtr(False)
        if self.motor in ("pwm", "both"):
            self._write(P.make_request(P.CMD_SET_MOTOR_PWM, self.pwm.to_bytes(2, "little")))
        if self.motor_wait:
            time.sleep(self.motor_wait)

    def stop_motor(self) -> None:
        """Stop the motor (PWM 0 and/or DTR high)."""
        if self._ser is None:
            return
        if self.motor in ("pwm", "both"):
            self._write(P.make_request(P.CMD_SET_MOTOR_PWM, (0).to_bytes(2, "little")))
        if self.motor in ("dtr", "both"):
            self._set_dtr(True)

    def reset(self) -> None:
        """Reboot the core (RESET), wait, and flush what it prints while booting."""
        self._stop_reader()
        self._write(P.make_request(P.CMD_RESET))
        time.sleep(self.reset_wait)
        self.clean_start()

    def start(self, express: bool = False, force: bool = False, check_health: bool = True) -> None:
        """Clean start, then SCAN / FORCE_SCAN / EXPRESS_SCAN; starts the reader thread.

        Args:
            express: EXPRESS_SCAN (84-byte capsules, 4,000 samples/s on the A1).
            force: FORCE_SCAN (scan even if the rotation is not stable).
            check_health: ask GET_HEALTH first and refuse to scan in the Error state (the device is
                in its protection stop; :meth:`reset` it).

        Raises:
            RPLidarTimeout: no descriptor in ``timeout``.
            RPLidarProtocolError: the descriptor is not the expected one.
            RPLidarError: the device reports the Error health state.
        """
        if check_health:
            h = self.get_health()
            if h.status == 2:
                raise RPLidarError(
                    f"device health is Error (code 0x{h.error_code:04x}): call reset() before scanning"
                )
        self.clean_start()
        self.start_motor()
        if express:
            self._request("EXPRESS_SCAN", P.CMD_EXPRESS_SCAN, bytes(5))
            self._parser = P.ExpressParser(extrapolate=self.express_extrapolate)
            self.scanning = "express"
        else:
            self._request("SCAN", P.CMD_FORCE_SCAN if force else P.CMD_SCAN)
            self._parser = P.StandardParser()
            self.scanning = "standard"
        self._counters["restarts"] += 1
        self._start_reader()

    def stop(self) -> None:
        """Stop the reader and the scan (STOP + flush); the motor keeps its state."""
        self._stop_reader()
        if self._ser is not None:
            self._write(P.make_request(P.CMD_STOP))
            time.sleep(self.stop_wait)
            try:
                self._flush_input()
            except RPLidarError:
                pass
        self.scanning = None

    # ------------------------------------------------------------------ reader thread
    def _start_reader(self) -> None:
        self._halt.clear()
        self._error = None
        self._queue = queue.Queue(self.queue_size)
        self._pending_lost = 0
        self._thread = threading.Thread(target=self._reader, name="rplidar-reader", daemon=True)
        self._thread.start()

    def _stop_reader(self) -> None:
        t = self._thread
        if t is None:
            return
        self._halt.set()
        t.join(max(1.0, 4 * self.timeout))
        self._thread = None

    def _put(self, nodes: Nodes) -> None:
        item = (nodes, self._pending_lost)
        try:
            self._queue.put_nowait(item)
            self._pending_lost = 0
        except queue.Full:
            with self._lock:
                self._counters["overflow_batches"] += 1
                self._counters["overflow_nodes"] += len(nodes)
            self._pending_lost += len(nodes)

    def _reader(self) -> None:
        ser = self._ser
        parser = self._parser
        try:
            while not self._halt.is_set():
                try:
                    n = ser.in_waiting
                    data = ser.read(max(1, min(int(n), 8192)))
                except Exception as e:  # noqa: BLE001
                    raise RPLidarError(f"serial read failed (device disconnected?): {e}") from e
                if not data:
                    if parser.stats.pending >= P.NODE_SIZE and isinstance(parser, P.StandardParser):
                        with self._lock:  # the line went quiet: decode the look-ahead too
                            nodes = parser.feed(b"", idle=True)
                        if len(nodes):
                            self._put(nodes)
                    continue
                with self._lock:
                    nodes = parser.feed(data)
                if len(nodes):
                    self._put(nodes)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer, never lost
            self._error = (
                e if isinstance(e, RPLidarError) else RPLidarError(f"reader thread failed: {e!r}")
            )
            if not isinstance(e, RPLidarError):
                self._error.__cause__ = e

    # ------------------------------------------------------------------ consumers
    @property
    def stats(self) -> dict[str, int]:
        """Counters: the current scan session's parser (bytes in/accepted, dropped bytes and
        packets, orphan/extrapolated capsules, pending) and the driver's (stale bytes flushed or
        skipped, reader overflow, nodes delivered, restarts)."""
        with self._lock:
            d = dict(self._counters)
            d["lost_unreported"] = self._pending_lost  # overflowed after the last queued batch
            if self._parser is not None:
                d.update(self._parser.stats.as_dict())
        return d

    def iter_nodes(self, timeout: float | None = None) -> Iterator[tuple[Nodes, int]]:
        """Yield ``(nodes, lost_before)`` batches while scanning (``start()`` first).

        ``lost_before`` counts nodes lost to reader overflow right before this batch.

        Raises:
            RPLidarTimeout: no data for ``timeout`` seconds (default: the driver's timeout).
            RPLidarError: the reader thread failed (e.g. the device was disconnected).
        """
        if self._thread is None:
            raise RPLidarError("not scanning: call start() first")
        tmo = self.timeout if timeout is None else float(timeout)
        while True:
            deadline = time.monotonic() + tmo
            item = None
            while item is None:
                try:
                    item = self._queue.get(timeout=min(0.05, tmo))
                    break
                except queue.Empty:
                    pass
                if self._error is not None:
                    raise self._error
                if self._thread is None or not self._thread.is_alive():
                    raise RPLidarError("reader stopped")
                if time.monotonic() > deadline:
                    st = self.stats
                    raise RPLidarTimeout(
                        f"no scan data for {tmo:.2f} s ({self.scanning} scan): expected nodes, "
                        f"got {st.get('bytes_in', 0)} bytes so far, {st.get('pending', 0)} pending"
                    )
            with self._lock:
                self._counters["nodes_delivered"] += len(item[0])
            yield item

    def iter_scans(
        self,
        max_scans: int | None = None,
        *,
        express: bool = False,
        min_points: int = 0,
        timeout: float | None = None,
        restart: bool = True,
        max_rev_nodes: int = 20000,
    ) -> Iterator[Scan]:
        """Yield revolutions as :class:`Scan` arrays, grouping nodes by the start flag (where the
        angle wraps, see :func:`group_scans`).

        Starts the scan when not scanning (or ``restart``) and stops it when the iteration ends
        (``max_scans`` reached, ``break``, error). Revolutions with
        fewer than ``min_points`` nodes are skipped. A revolution longer than ``max_rev_nodes``
        (no start flag ever) raises :class:`~jaxslam.errors.RPLidarProtocolError`.
        """
        if self._thread is None or restart:
            self.start(express=express)
        carry: Nodes | None = None
        prev_angle: int | None = None
        carry_lost = 0
        done = 0
        try:
            for nodes, lost in self.iter_nodes(timeout):
                if carry is not None:
                    carry_lost += lost
                full, carry_new = group_scans(nodes, carry, prev_angle, split_on_wrap=True)
                if len(nodes):
                    prev_angle = int(nodes.angle_q6[-1])
                for k, rev in enumerate(full):
                    if len(rev) >= max(1, min_points):
                        yield _scan_from_nodes(rev, carry_lost if k == 0 else 0)
                        done += 1
                        if max_scans is not None and done >= max_scans:
                            return
                if full:
                    carry_lost = 0
                carry = carry_new
                if carry is not None and len(carry) > max_rev_nodes:
                    raise RPLidarProtocolError(
                        f"expected a revolution start (start flag near 0 deg) at least every "
                        f"{max_rev_nodes} nodes, got none in {len(carry)}"
                    )
        finally:
            try:
                self.stop()
            except RPLidarError:
                pass  # the port may be gone; the original error (if any) propagates


# --------------------------------------------------------------------------- recording
class Recording(NamedTuple):
    """What :func:`record_scans` got.

    Attributes:
        scans: the completed revolutions, in order (across reconnections).
        stats: the counters of every scan session added up (see :attr:`RPLidar.stats`).
        info, health: the device's answers (first session that gave them; ``None`` if none did).
        error: the error that ended the recording early (``None`` when complete).
        reconnects: reconnection attempts made.
        interrupted: stopped early on request (``should_stop``).
    """

    scans: list[Scan]
    stats: dict[str, int]
    info: DeviceInfo | None
    health: Health | None
    error: RPLidarError | None
    reconnects: int
    interrupted: bool = False


def record_scans(
    make_driver,
    n_scans: int,
    *,
    express: bool = False,
    timeout: float | None = None,
    reconnect: int = 0,
    backoff_s: float = 0.5,
    max_backoff_s: float = 8.0,
    on_scan=None,
    sleep=time.sleep,
    should_stop=None,
) -> Recording:
    """Record ``n_scans`` revolutions, keeping what was completed when the device goes away.

    A failure (disconnect, timeout, protocol error) ends the session; the completed revolutions
    are kept (the unfinished one is lost) and, with ``reconnect > 0``, a new driver is made and
    the recording goes on after waiting ``backoff_s``, doubling up to ``max_backoff_s`` per
    attempt, at most ``reconnect`` attempts in all.

    Args:
        make_driver: ``() -> RPLidar`` (not yet connected), called once per session.
        n_scans: revolutions wanted.
        express, timeout: passed to :meth:`RPLidar.iter_scans`.
        reconnect: reconnection attempts allowed after a failure.
        on_scan: called with each revolution as it completes (e.g. a progress bar).
        sleep: the wait function (tests pass a fake).
        should_stop: ``() -> bool`` asked after every revolution; True ends the recording there
            (the device is stopped and the port closed as at the end of a full recording).

    Returns:
        A :class:`Recording`; ``error`` says why it is short, if it is.
    """
    if n_scans < 1 or reconnect < 0 or backoff_s < 0:
        raise RPLidarError("n_scans must be >= 1, reconnect >= 0 and backoff_s >= 0")
    scans: list[Scan] = []
    totals: dict[str, int] = {}
    info = health = None
    error: RPLidarError | None = None
    attempts = 0
    interrupted = False
    while len(scans) < n_scans and not interrupted:
        d = None
        try:
            d = make_driver()
            with d:
                if info is None:
                    info, health = d.get_info(), d.get_health()
                for sc in d.iter_scans(
                    max_scans=n_scans - len(scans), express=express, timeout=timeout
                ):
                    scans.append(sc)
                    if on_scan is not None:
                        on_scan(sc)
                    if len(scans) < n_scans and should_stop is not None and should_stop():
                        interrupted = True
                        break
            error = None
        except RPLidarError as e:
            error = e
        finally:
            if d is not None and d._parser is not None:
                for k, v in d.stats.items():
                    totals[k] = totals.get(k, 0) + int(v)
        if error is None or interrupted or attempts >= reconnect:
            break
        sleep(min(backoff_s * 2**attempts, max_backoff_s))
        attempts += 1
    return Recording(scans, totals, info, health, error, attempts, interrupted)


# --------------------------------------------------------------------------- calibration
_CAL_POINTS = (
    "sensor_angle_deg",
    "sensor_distance_mm",
    "reference_angle_deg",
    "reference_distance_mm",
)


def read_calibration_csv(path) -> dict[str, np.ndarray]:
    """Read a calibration table (comma-separated, header line) into named float64 columns.

    Two layouts are understood: *points* (``sensor_angle_deg, sensor_distance_mm,
    reference_angle_deg, reference_distance_mm`` and optional extra columns) and *sets*
    (``sensor_angle_deg, distance_set1_mm, distance_set2_mm, ...``: one object read at several
    distances).

    Raises:
        DataFormatError: missing file, no header, unknown layout, wrong field count, non-numbers.
    """
    from pathlib import Path

    from jaxslam.errors import DataFormatError
    from jaxslam.io._text import iter_lines, parse_floats

    path = Path(path)
    header = None
    rows: list[list[float]] = []
    for i, s in iter_lines(path):
        toks = [t.strip() for t in s.split(",")]
        if header is None:
            header = toks
            if "sensor_angle_deg" not in header:
                raise DataFormatError(path, i, f"header must name sensor_angle_deg, got {s!r}")
            continue
        if len(toks) != len(header):
            raise DataFormatError(path, i, f"expected {len(header)} fields, found {len(toks)}")
        rows.append(parse_floats(toks, path, i, "field"))
    if header is None or not rows:
        raise DataFormatError(path, None, "no header or no data rows")
    cols = {h: np.asarray([r[k] for r in rows]) for k, h in enumerate(header)}
    is_points = all(c in cols for c in _CAL_POINTS)
    sets = sorted(h for h in header if h.startswith("distance_set"))
    if not is_points and len(sets) < 2:
        raise DataFormatError(
            path,
            1,
            f"unknown layout: need {', '.join(_CAL_POINTS)} or >= 2 distance_set*_mm columns",
        )
    return cols


@dataclass(frozen=True)
class CalibrationReport:
    """:func:`calibration_report`'s result.

    Attributes:
        layout: ``"points"`` or ``"sets"``.
        points: per-point arrays (errors, or the sets and their steps).
        overall: summary figures of the table.
        fit: ``sensor = bias_mm + scale * reference`` least-squares fit (points layout; else None).
        tolerance: the tolerances checked.
        within_tolerance: every error within them.

    ``report["overall"]`` (dict-style access) and :meth:`to_dict` serve JSON writers.
    """

    layout: str
    points: dict
    overall: dict
    tolerance: dict
    within_tolerance: bool
    fit: dict | None = None

    def to_dict(self) -> dict:
        out = {
            "layout": self.layout,
            "points": self.points,
            "overall": self.overall,
            "tolerance": self.tolerance,
            "within_tolerance": self.within_tolerance,
        }
        if self.fit is not None:
            out["fit"] = self.fit
        return out

    def __getitem__(self, key: str):
        return self.to_dict()[key]


def calibration_report(
    cols: dict[str, np.ndarray],
    tol_angle_deg: float = 0.5,
    tol_distance_mm: float = 5.0,
    nominal_step_mm: float = 100.0,
) -> CalibrationReport:
    """Compare sensor readings with reference measurements (the table's layout picks the report).

    *Points* layout (:func:`points_report`): per point and overall angle/distance error (sensor -
    reference), their bias (mean), standard deviation (ddof=1), largest magnitude and percent
    error, and a least-squares fit ``sensor = bias + scale * reference`` with its residuals.
    *Sets* layout (:func:`sets_report`): the step between consecutive sets per point against
    ``nominal_step_mm``.
    """
    if all(c in cols for c in _CAL_POINTS):
        return points_report(cols, tol_angle_deg, tol_distance_mm)
    return sets_report(cols, tol_distance_mm, nominal_step_mm)


def points_report(
    cols: dict[str, np.ndarray], tol_angle_deg: float = 0.5, tol_distance_mm: float = 5.0
) -> CalibrationReport:
    """The *points* layout of :func:`calibration_report`."""
    sa, sd = cols["sensor_angle_deg"], cols["sensor_distance_mm"]
    ra, rd = cols["reference_angle_deg"], cols["reference_distance_mm"]
    ea = (sa - ra + 180.0) % 360.0 - 180.0
    ed = sd - rd
    pct = 100.0 * ed / rd
    A = np.stack([np.ones_like(rd), rd], -1)
    (bias, scale), *_ = np.linalg.lstsq(A, sd, rcond=None)
    resid = sd - (bias + scale * rd)
    n = sd.shape[0]
    overall = {
        "n_points": n,
        "angle_bias_deg": float(ea.mean()),
        "angle_std_deg": float(ea.std(ddof=1)) if n > 1 else 0.0,
        "angle_max_abs_deg": float(np.abs(ea).max()),
        "distance_bias_mm": float(ed.mean()),
        "distance_std_mm": float(ed.std(ddof=1)) if n > 1 else 0.0,
        "distance_max_abs_mm": float(np.abs(ed).max()),
        "distance_rms_mm": float(np.sqrt(np.mean(ed**2))),
        "percent_error_mean": float(pct.mean()),
        "percent_error_max_abs": float(np.abs(pct).max()),
    }
    within = bool(
        overall["angle_max_abs_deg"] <= tol_angle_deg
        and overall["distance_max_abs_mm"] <= tol_distance_mm
    )
    pts = {
        "sensor_angle_deg": sa,
        "sensor_distance_mm": sd,
        "reference_angle_deg": ra,
        "reference_distance_mm": rd,
        "angle_error_deg": ea,
        "distance_error_mm": ed,
        "percent_error": pct,
    }
    for extra in ("sensor_quality", "reference_height_mm"):
        if extra in cols:
            pts[extra] = cols[extra]
    fit = {
        "model": "sensor = bias_mm + scale * reference",
        "bias_mm": float(bias),
        "scale": float(scale),
        "residual_std_mm": float(resid.std(ddof=2)) if n > 2 else 0.0,
        "residual_max_abs_mm": float(np.abs(resid).max()),
    }
    tolerance = {"angle_deg": tol_angle_deg, "distance_mm": tol_distance_mm}
    return CalibrationReport("points", pts, overall, tolerance, within, fit)


def sets_report(
    cols: dict[str, np.ndarray], tol_distance_mm: float = 5.0, nominal_step_mm: float = 100.0
) -> CalibrationReport:
    """The *sets* layout of :func:`calibration_report`."""
    names = sorted(h for h in cols if h.startswith("distance_set"))
    sets = np.stack([cols[h] for h in names], 0)  # (K, N)
    steps = np.diff(sets, axis=0)
    err = steps - nominal_step_mm
    overall = {
        "n_points": int(sets.shape[1]),
        "n_sets": int(sets.shape[0]),
        "mean_step_mm": steps.mean(axis=1),
        "step_std_mm": steps.std(axis=1, ddof=1),
        "step_error_max_abs_mm": float(np.abs(err).max()),
        "step_error_median_abs_mm": float(np.median(np.abs(err))),
        "nominal_step_mm": nominal_step_mm,
    }
    pts = {
        "sensor_angle_deg": cols["sensor_angle_deg"],
        "sets_mm": dict(zip(names, sets, strict=True)),
        "step_mm": steps,
        "step_error_mm": err,
    }
    within = bool(np.abs(err).max() <= tol_distance_mm)
    return CalibrationReport("sets", pts, overall, {"distance_mm": tol_distance_mm}, within)
