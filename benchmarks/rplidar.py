"""RPLIDAR parser throughput: samples/s decoded vs the A1's maximum sample rate (8,000/s).

Streams are built with the protocol encoders (standard nodes, express capsules), optionally with
1 % of the bytes corrupted, and fed to the streaming parsers in 4 KiB chunks, as the reader thread
does. A plain-Python byte-at-a-time parser in the style of the public drivers (check S/!S and the
check bit per node, restart on failure) is timed on the same clean stream for reference.

    python benchmarks/rplidar.py [--quick]

Last line: one JSON object (ratio = our standard-scan samples/s / 8,000).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxslam.io import rplidar_protocol as P  # noqa: E402

A1_MAX_SAMPLES_PER_S = 8000.0


def standard_stream(n: int, corrupt: float, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    j = np.arange(n) % 360
    raw = np.frombuffer(
        P.encode_nodes(j == 0, rng.integers(0, 64, n), j * 64, rng.integers(600, 40000, n)),
        np.uint8,
    ).copy()
    if corrupt:
        m = rng.random(raw.shape[0]) < corrupt
        raw[m] ^= rng.integers(1, 256, int(m.sum())).astype(np.uint8)
    return raw.tobytes()


def express_stream(n_caps: int, corrupt: float, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    caps = [
        P.encode_capsule(
            int((k * 16.0 % 360) * 64),
            k == 0,
            rng.integers(150, 12000, 32) * 4,
            rng.integers(0, 64, 32),
        )
        for k in range(n_caps)
    ]
    raw = np.frombuffer(b"".join(caps), np.uint8).copy()
    if corrupt:
        m = rng.random(raw.shape[0]) < corrupt
        raw[m] ^= rng.integers(1, 256, int(m.sum())).astype(np.uint8)
    return raw.tobytes()


def run_parser(make, data: bytes, chunk: int = 4096) -> tuple[float, int]:
    p = make()
    t0 = time.perf_counter()
    n = 0
    for i in range(0, len(data), chunk):
        n += len(p.feed(data[i : i + chunk]))
    n += len(p.flush())
    return time.perf_counter() - t0, n


def python_bytewise(data: bytes) -> tuple[float, int]:
    """Byte-at-a-time state machine, as in the public Python drivers."""
    t0 = time.perf_counter()
    out = []
    node = bytearray()
    for b in data:
        if not node:
            if ((b ^ (b >> 1)) & 1) == 0:
                continue
        elif len(node) == 1 and not (b & 1):
            node.clear()
            continue
        node.append(b)
        if len(node) == 5:
            out.append(
                (
                    node[0] & 1,
                    node[0] >> 2,
                    ((node[1] >> 1) | (node[2] << 7)) / 64.0,
                    (node[3] | (node[4] << 8)) / 4.0,
                )
            )
            node = bytearray()
    return time.perf_counter() - t0, len(out)


def median_rate(fn, repeats: int) -> tuple[float, int]:
    rates, n = [], 0
    for _ in range(repeats):
        dt, n = fn()
        rates.append(n / dt)
    return float(np.median(rates)), n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    n_nodes = 100_000 if args.quick else 400_000
    n_caps = 3_000 if args.quick else 12_000
    reps = 3 if args.quick else 5
    rows = []
    for name, data, make in (
        ("standard clean", standard_stream(n_nodes, 0.0), P.StandardParser),
        ("standard 1% corrupt", standard_stream(n_nodes, 0.01), P.StandardParser),
        ("express clean", express_stream(n_caps, 0.0), P.ExpressParser),
        ("express 1% corrupt", express_stream(n_caps, 0.01), P.ExpressParser),
        (
            "express 1% extrapolate",
            express_stream(n_caps, 0.01),
            lambda: P.ExpressParser(extrapolate=True),
        ),
    ):
        rate, n = median_rate(lambda d=data, m=make: run_parser(m, d), reps)
        per_byte = 1 / 5 if name.startswith("standard") else 32 / 84
        rows.append((name, len(data), n, rate, rate * len(data) * per_byte / max(n, 1)))
    py_rate, py_n = median_rate(lambda: python_bytewise(standard_stream(n_nodes // 4, 0.0)), reps)
    print(
        f"{'stream':24s} {'bytes':>10s} {'samples':>9s} {'samples/s':>12s} {'x A1 max':>9s}"
        f" {'stream samples/s':>17s} {'x A1 max':>9s}"
    )
    for name, nb, n, rate, in_rate in rows:
        print(
            f"{name:24s} {nb:10d} {n:9d} {rate:12.0f} {rate / A1_MAX_SAMPLES_PER_S:9.1f}"
            f" {in_rate:17.0f} {in_rate / A1_MAX_SAMPLES_PER_S:9.1f}"
        )
    print(
        f"{'python bytewise (ref)':24s} {5 * py_n:10d} {py_n:9d} {py_rate:12.0f} {py_rate / A1_MAX_SAMPLES_PER_S:9.1f}"
    )
    print("samples/s: decoded samples out; stream samples/s: the rate of samples sent (lost ones")
    print("included) that the parser keeps up with; ref: a byte-at-a-time Python parser")
    print(
        f"anchor: RPLIDAR A1 maximum sample rate {A1_MAX_SAMPLES_PER_S:.0f} samples/s; goal >= 100x"
    )
    ours = rows[0][3]
    print(
        json.dumps(
            {
                "benchmark": "rplidar_parser",
                "metric": "samples_per_s",
                "ours": round(ours, 1),
                "anchor": A1_MAX_SAMPLES_PER_S,
                "anchor_name": "RPLIDAR A1 max sample rate (8000 samples/s)",
                "ratio": round(ours / A1_MAX_SAMPLES_PER_S, 2),
                "higher_is_better": True,
                "standard_corrupt_samples_per_s": round(rows[1][3], 1),
                "express_samples_per_s": round(rows[2][3], 1),
                "express_corrupt_samples_per_s": round(rows[3][3], 1),
                "express_corrupt_extrapolate_samples_per_s": round(rows[4][3], 1),
                "express_corrupt_stream_samples_per_s": round(rows[3][4], 1),
                "python_bytewise_samples_per_s": round(py_rate, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
