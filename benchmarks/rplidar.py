"""RPLIDAR parser throughput: samples/s decoded vs the A1's maximum sample rate (8,000/s).

Streams are built with the protocol encoders (standard nodes, express capsules), optionally with
1 % of the bytes corrupted, and fed to the streaming parsers in 4 KiB chunks, as the reader thread
does. A plain-Python byte-at-a-time parser in the style of the public drivers (check S/!S and the
check bit per node, restart on failure) is timed on the same clean stream for reference.

Second table: delivered-node quality on corrupted standard streams from the emulator (1 % of
the bytes corrupted; 50 streams of 18,000 nodes, 5 with --quick), with the node screen off (the
parser before the screen existed) and on: the fraction of delivered nodes that differ from what
the device sent, those with an angle >= 360 deg, those with a wrong angle, intact nodes delivered,
and the limit: the fraction of nodes whose corruption the protocol cannot reveal (distance bytes,
quality bits to another non-zero quality, an angle moved by less than the screen's tolerance).
Express streams (checksummed capsules) are measured the same way.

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
from jaxslam.io.rplidar_emulator import Faults, RPLidarEmulator  # noqa: E402

A1_MAX_SAMPLES_PER_S = 8000.0


def standard_stream(n: int, corrupt: float, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    j = np.arange(n) % 360
    raw = np.frombuffer(
        P.encode_nodes(j == 0, rng.integers(1, 64, n), j * 64, rng.integers(600, 40000, n)),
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


def _fields(m: np.ndarray) -> np.ndarray:
    """(K, 5) node bytes -> (K, 4) start, quality, angle_q6, distance_q2 (protocol document)."""
    m = m.astype(np.int64)
    return np.stack(
        [m[:, 0] & 1, m[:, 0] >> 2, (m[:, 1] >> 1) | (m[:, 2] << 7), m[:, 3] | (m[:, 4] << 8)], -1
    )


def corrupted_standard(
    seed: int, n_nodes: int = 18_000, rate: float = 0.01, screen: bool = True, tol: float = 0.25
) -> dict[str, float]:
    """Counts for one corrupted standard stream (corruption only: byte alignment is kept, so a
    delivered node's byte offset names the packet it came from)."""
    emu = RPLidarEmulator(seed=seed, faults=Faults(corrupt=rate), realtime=False)
    data = emu.stream(n_nodes)
    clean_b = np.frombuffer(b"".join(emu.log.packet_bytes), np.uint8).reshape(-1, 5)
    sent_b = np.frombuffer(data, np.uint8).reshape(-1, 5)
    clean, sent = _fields(clean_b), _fields(sent_b)
    parser = P.StandardParser(screen=screen, angle_tolerance=tol)
    got, offs = [], []
    for i in range(0, len(data), 4096):
        nodes = parser.feed(data[i : i + 4096])
        got.append(nodes)
        offs.append(parser.offsets)
    got.append(parser.flush())
    offs.append(parser.offsets)
    nodes = P.concat_nodes(got)
    off = np.concatenate(offs)
    assert np.all(off % 5 == 0)
    k = off // 5
    table = np.stack([nodes.start, nodes.quality, nodes.angle_q6, nodes.distance_q2], -1).astype(
        np.int64
    )
    ref = clean[k]
    wrong = np.any(table != ref, axis=1)
    hit = np.any(clean_b != sent_b, axis=1)  # packets with a corrupted byte
    byte_hit = clean_b != sent_b
    # the limit: corrupted nodes that no check of the protocol can reveal. They pass the byte
    # checks, their angle is < 360 deg and within the screen's tolerance of the true one, their
    # distance is 0 exactly when their quality is, and their distance or quality differ (distances
    # carry no redundancy; a quality may be any non-zero 6-bit value)
    tol_q6 = tol * 64 + P.NodeScreen.ABS_TOL_Q6
    valid = np.array([P.node_valid(b.tobytes()) for b in sent_b])
    qd_ok = (sent[:, 3] == 0) == (sent[:, 1] == 0)
    dang = np.abs(sent[:, 2] - clean[:, 2])
    limit = hit & valid & (sent[:, 2] < 360 * 64) & qd_ok & (dang <= tol_q6)
    limit &= (sent[:, 1] != clean[:, 1]) | (sent[:, 3] != clean[:, 3]) | (dang > 0)
    d_only = limit & ~byte_hit[:, :3].any(1)  # only distance bytes were hit
    delivered = len(nodes)
    intact = ~hit
    intact_delivered = np.zeros(n_nodes, bool)
    intact_delivered[k[~wrong]] = True
    st = parser.stats
    return {
        "sent": n_nodes,
        "delivered": delivered,
        "wrong": int(wrong.sum()),
        "angle_ge_360": int((table[:, 2] >= 360 * 64).sum()),
        "angle_wrong": int((table[:, 2] != ref[:, 2]).sum()),
        "angle_wrong_gt_tol": int(
            (np.abs(table[:, 2] - ref[:, 2]) > tol * 64 + P.NodeScreen.ABS_TOL_Q6).sum()
        ),
        "start_wrong": int((table[:, 0] != ref[:, 0]).sum()),
        "intact": int(intact.sum()),
        "intact_delivered": int((intact & intact_delivered).sum()),
        "limit_nodes": int(limit.sum()),
        "limit_distance_only": int(d_only.sum()),
        "rejected_angle_range": st.rejected_angle_range,
        "rejected_quality_distance": st.rejected_quality_distance,
        "rejected_angle_sequence": st.rejected_angle_sequence,
        "start_flags_cleared": st.start_flags_cleared,
        "start_flags_added": st.start_flags_added,
        "start_flags_missing": st.start_flags_missing,
        "dropped_packets": st.dropped_packets,
    }


def corrupted_express(seed: int, n_caps: int = 560, rate: float = 0.01) -> dict[str, float]:
    """Counts for one corrupted express stream: delivered nodes against the emulator's truth."""
    emu = RPLidarEmulator(seed=seed, faults=Faults(corrupt=rate), realtime=False)
    data = emu.stream(n_caps, mode="express")
    parser = P.ExpressParser()
    got = [parser.feed(data[i : i + 4096]) for i in range(0, len(data), 4096)] + [parser.flush()]
    nodes = P.concat_nodes(got)
    ok = [
        P.capsule_checksum(c) == ((c[0] & 0xF) | ((c[1] & 0xF) << 4))
        and c[0] >> 4 == 0xA
        and c[1] >> 4 == 0x5
        for c in emu.log.packet_sent
    ]
    ok = np.array(ok)
    flag = np.array([len(c) > 3 and bool(c[3] & 0x80) for c in emu.log.packet_sent])
    paired = np.r_[ok[:-1] & ok[1:] & ~flag[1:], False]  # decodable: next accepted, no new scan
    ks = np.flatnonzero(paired)
    assert len(nodes) == 32 * ks.shape[0]
    ta = np.concatenate([emu.log.true_angle_deg[k] for k in ks]) if ks.shape[0] else np.zeros(0)
    td = np.concatenate([emu.log.true_dist_mm[k] for k in ks]) if ks.shape[0] else np.zeros(0)
    err = np.abs((nodes.angle_q6 / 64.0 - ta + 180) % 360 - 180)
    wrong = (err > 1 / 64 + 1e-6) | (nodes.distance_q2 != td * 4)
    faulty = np.asarray(emu.log.packet_faulty)
    return {
        "sent": 32 * n_caps,
        "delivered": len(nodes),
        "wrong": int(wrong.sum()),
        "angle_ge_360": int((nodes.angle_q6 >= 360 * 64).sum()),
        "intact": int(32 * (~faulty).sum()),
        "intact_delivered": int(32 * (~faulty[ks]).sum()),
        "orphans": parser.stats.orphan_capsules,
    }


def corruption_table(n_streams: int) -> dict[str, float]:
    rows = {}
    for name, fn in (
        ("standard, screen off", lambda s: corrupted_standard(s, screen=False)),
        ("standard, screen on", lambda s: corrupted_standard(s, screen=True)),
        ("express (checksum)", corrupted_express),
    ):
        tot: dict[str, int] = {}
        for seed in range(n_streams):
            for k, v in fn(seed).items():
                tot[k] = tot.get(k, 0) + v
        rows[name] = tot
    print(
        f"\n{n_streams} corrupted streams (1 % of bytes), standard: 18,000 nodes each, express: "
        "560 capsules each"
    )
    print(
        f"{'stream':22s} {'delivered':>10s} {'wrong %':>8s} {'ang>=360 %':>10s} "
        f"{'ang wrong %':>11s} {'start wrong':>11s} {'intact kept %':>13s} {'limit %':>8s}"
    )
    out = {}
    for name, t in rows.items():
        dl = max(t["delivered"], 1)
        lim = 100 * t["limit_nodes"] / dl if "limit_nodes" in t else float("nan")
        angw = 100 * t["angle_wrong"] / dl if "angle_wrong" in t else float("nan")
        print(
            f"{name:22s} {t['delivered']:10d} {100 * t['wrong'] / dl:8.3f} "
            f"{100 * t['angle_ge_360'] / dl:10.3f} {angw:11.3f} {t.get('start_wrong', 0):11d} "
            f"{100 * t['intact_delivered'] / t['intact']:13.3f} {lim:8.3f}"
        )
        out[name] = t
    on = rows["standard, screen on"]
    print(
        "screen on: rejected angle>=360 {rejected_angle_range}, quality/distance "
        "{rejected_quality_distance}, out of sequence {rejected_angle_sequence}; start flags "
        "cleared {start_flags_cleared}, restored {start_flags_added}, missing (wrap, no flag) {start_flags_missing}; angle wrong by more than the "
        "tolerance {angle_wrong_gt_tol}; limit (distance bytes only) {limit_distance_only}".format(
            **on
        )
    )
    print(
        "limit: nodes whose corruption no check can reveal (distance bytes; quality bits to another"
    )
    print("non-zero quality; angle moved by <= 0.25 sample), as a share of the delivered nodes")
    return out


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
        (
            "standard clean, no screen",
            standard_stream(n_nodes, 0.0),
            lambda: P.StandardParser(screen=False),
        ),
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
    by = {r[0]: r for r in rows}
    cor = corruption_table(5 if args.quick else 50)
    off, on, ex = (
        cor["standard, screen off"],
        cor["standard, screen on"],
        cor["express (checksum)"],
    )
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
                "anchor_version": "RPLIDAR A1 datasheet (A1M8)",
                "cores_ours": 1,
                "cores_anchor": None,
                "standard_corrupt_samples_per_s": round(by["standard 1% corrupt"][3], 1),
                "express_samples_per_s": round(by["express clean"][3], 1),
                "express_corrupt_samples_per_s": round(by["express 1% corrupt"][3], 1),
                "express_corrupt_extrapolate_samples_per_s": round(
                    by["express 1% extrapolate"][3], 1
                ),
                "express_corrupt_stream_samples_per_s": round(by["express 1% corrupt"][4], 1),
                "python_bytewise_samples_per_s": round(py_rate, 1),
                "standard_no_screen_samples_per_s": round(by["standard clean, no screen"][3], 1),
                "corrupt_streams": 5 if args.quick else 50,
                "wrong_delivered_pct_before": round(100 * off["wrong"] / off["delivered"], 3),
                "wrong_delivered_pct_after": round(100 * on["wrong"] / on["delivered"], 3),
                "undetectable_limit_pct": round(100 * on["limit_nodes"] / on["delivered"], 3),
                "distance_bytes_only_pct": round(
                    100 * on["limit_distance_only"] / on["delivered"], 3
                ),
                "angle_ge_360_pct_before": round(100 * off["angle_ge_360"] / off["delivered"], 3),
                "angle_ge_360_after": on["angle_ge_360"],
                "intact_delivered_pct": round(100 * on["intact_delivered"] / on["intact"], 4),
                "express_wrong_delivered": ex["wrong"],
            }
        )
    )


if __name__ == "__main__":
    main()
