"""``jaxslam lidar record/replay/calibrate`` (emulator in-process; calibration on the lab tables)."""

from __future__ import annotations

import csv
import json
import statistics

import numpy as np
import pytest
from scipy import stats

from jaxslam.cli.main import main
from jaxslam.io.rplidar_emulator import RPLidarEmulator


def _rows(path):
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def test_calibrate_points_reproduces_thesis_tolerance(data_file, tmp_path):
    path = data_file("rplidar", "calibration_test1.csv")
    assert main(["lidar", "calibrate", str(path), "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "summary.json").read_text())
    assert (tmp_path / "calibration.png").stat().st_size > 0
    rows = _rows(path)
    ea = [r["sensor_angle_deg"] - r["reference_angle_deg"] for r in rows]
    ed = [r["sensor_distance_mm"] - r["reference_distance_mm"] for r in rows]
    o = rep["overall"]
    assert o["n_points"] == 15
    assert o["angle_max_abs_deg"] == pytest.approx(max(map(abs, ea)))
    assert o["distance_max_abs_mm"] == pytest.approx(max(map(abs, ed)))
    assert o["distance_bias_mm"] == pytest.approx(statistics.mean(ed))
    assert o["distance_std_mm"] == pytest.approx(statistics.stdev(ed))
    assert o["angle_std_deg"] == pytest.approx(statistics.stdev(ea))
    pct = [100 * e / r["reference_distance_mm"] for e, r in zip(ed, rows, strict=True)]
    assert rep["points"]["percent_error"] == pytest.approx(pct)
    # the thesis's conclusion: within 0.5 deg and 5 mm
    assert rep["within_tolerance"] is True
    assert o["angle_max_abs_deg"] <= 0.5 and o["distance_max_abs_mm"] <= 5.0
    fit = stats.linregress(
        [r["reference_distance_mm"] for r in rows], [r["sensor_distance_mm"] for r in rows]
    )
    assert rep["fit"]["scale"] == pytest.approx(fit.slope)
    assert rep["fit"]["bias_mm"] == pytest.approx(fit.intercept)
    # a tighter tolerance than the data supports is reported as failed
    assert (
        main(["lidar", "calibrate", str(path), "--tol-distance", "3", "--out", str(tmp_path / "t")])
        == 0
    )
    assert json.loads((tmp_path / "t" / "summary.json").read_text())["within_tolerance"] is False


def test_calibrate_sets_steps_of_100mm(data_file, tmp_path):
    path = data_file("rplidar", "calibration_test2.csv")
    assert main(["lidar", "calibrate", str(path), "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "summary.json").read_text())
    rows = _rows(path)
    s1 = np.array([r["distance_set2_mm"] - r["distance_set1_mm"] for r in rows])
    s2 = np.array([r["distance_set3_mm"] - r["distance_set2_mm"] for r in rows])
    assert rep["overall"]["mean_step_mm"] == pytest.approx([s1.mean(), s2.mean()])
    assert rep["overall"]["step_error_max_abs_mm"] == pytest.approx(
        np.abs(np.r_[s1, s2] - 100).max()
    )
    assert rep["overall"]["step_error_median_abs_mm"] <= 0.1  # "errors near 0.1 mm"
    assert (tmp_path / "calibration_sets.png").exists()


def test_calibrate_bad_input_is_a_named_error(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text(
        "sensor_angle_deg,sensor_distance_mm,reference_angle_deg,reference_distance_mm\n1,2,x,4\n"
    )
    assert main(["lidar", "calibrate", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "DataFormatError" in capsys.readouterr().err
    short = tmp_path / "short.csv"
    short.write_text("sensor_angle_deg,foo\n1,2\n")
    assert main(["lidar", "calibrate", str(short), "--out", str(tmp_path / "o")]) == 2


@pytest.fixture(scope="module")
def emu():
    e = RPLidarEmulator(seed=21, realtime=False)
    e.start()
    yield e
    e.stop()


@pytest.mark.parametrize("express", [False, True])
def test_record_then_replay(emu, tmp_path, express):
    folder = tmp_path / "rec"
    rec = folder / "scans.npz"
    argv = ["lidar", "record", "--port", emu.port, "--scans", "3", "--out", str(folder)]
    assert main(argv + (["--express"] if express else [])) == 0
    z = np.load(rec)
    for k in ("angle_rad", "range_m", "quality", "count", "dropped_packets", "dropped_bytes"):
        assert k in z.files
    assert z["range_m"].shape[0] == 3 and z["angle_rad"].shape == z["range_m"].shape
    n = 720 if express else 360
    assert np.all(np.abs(z["count"] - n) <= 20)
    assert int(z["dropped_bytes"]) == 0
    assert np.all((z["angle_rad"] >= 0) & (z["angle_rad"] < 2 * np.pi))
    summ = json.loads((folder / "summary.json").read_text())
    assert summ["scans"] == 3 and summ["serial_number"] == emu.info.serial_number
    assert sorted(o["path"] for o in summ["outputs"]) == ["scans.npz", "scans.png"]
    out = tmp_path / "replay"
    # replay reads the recording, or the folder that `lidar record` wrote
    assert main(["lidar", "replay", str(folder if express else rec), "--out", str(out)]) == 0
    rs = json.loads((out / "summary.json").read_text())
    assert rs["scans"] == 3 and rs["points"] == int(z["count"].sum())
    assert (out / "scans.png").stat().st_size > 0


def test_replay_bad_file(tmp_path, capsys):
    f = tmp_path / "x.npz"
    np.savez(f, angle_rad=np.zeros((2, 3)))
    assert main(["lidar", "replay", str(f), "--out", str(tmp_path / "o")]) == 2
    assert "lacks" in capsys.readouterr().err
    assert main(["lidar", "replay", str(tmp_path / "none.npz"), "--out", str(tmp_path / "o")]) == 2
    assert "DataFileNotFoundError" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_record_bad_port(tmp_path, capsys):
    assert main(["lidar", "record", "--port", "/nonexistent", "--out", str(tmp_path / "r")]) == 2
    assert "cannot open" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing recorded: no folder
    # --out is a folder: the former FILE.npz form is refused, naming the new one
    assert (
        main(["lidar", "record", "--port", "/nonexistent", "--out", str(tmp_path / "r.npz")]) == 2
    )
    assert "--out takes a folder" in capsys.readouterr().err


def test_record_disconnect_keeps_completed_scans(tmp_path, capsys):
    """The device goes away after ~3.3 revolutions: the completed ones are written, the summary
    says why it is short, the exit status is the named error's (2); --reconnect retries (the pty
    is gone, so every attempt fails) and is bounded."""
    from jaxslam.io.rplidar_emulator import Faults

    with RPLidarEmulator(seed=22, realtime=False, faults=Faults(disconnect_after=6000)) as e:
        rec = tmp_path / "scans.npz"
        argv = ["lidar", "record", "--port", e.port, "--scans", "10", "--timeout", "0.5"]
        assert main(argv + ["--reconnect", "1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "RPLidarError" in err or "RPLidarTimeout" in err
    z = np.load(rec, allow_pickle=False)
    summ = json.loads((tmp_path / "summary.json").read_text())
    assert summ["complete"] is False and summ["error"] and summ["reconnects"] == 1
    assert summ["scans"] == z["count"].shape[0] == 3  # 6000 bytes = 1200 nodes = 3.33 revolutions
    assert np.all(np.abs(z["count"] - 360) <= 2)
    for k in ("rejected", "rejected_angle_range", "rejected_angle_sequence", "start_flags_cleared"):
        assert k in summ


def test_record_scans_reconnects_with_bounded_backoff():
    from jaxslam.errors import RPLidarError
    from jaxslam.io.rplidar import RPLidar, record_scans
    from jaxslam.io.rplidar_emulator import Faults

    waits = []
    with (
        RPLidarEmulator(seed=23, realtime=False, faults=Faults(disconnect_after=4000)) as e1,
        RPLidarEmulator(seed=24, realtime=False) as e2,
    ):
        ports = [e1.port, "/nonexistent", e2.port]
        rec = record_scans(
            lambda: RPLidar(ports.pop(0), timeout=0.5),
            5,
            timeout=0.5,
            reconnect=3,
            sleep=waits.append,
        )
    assert rec.error is None and len(rec.scans) == 5 and rec.reconnects == 2
    assert waits == [0.5, 1.0]  # back-off doubles
    assert all(abs(len(s) - 360) <= 2 for s in rec.scans)
    assert rec.info is not None and rec.stats["nodes"] >= 5 * 360
    # bounded: a port that never opens is tried 1 + reconnect times
    waits.clear()
    rec = record_scans(lambda: RPLidar("/nonexistent"), 2, reconnect=4, sleep=waits.append)
    assert isinstance(rec.error, RPLidarError) and "cannot open" in str(rec.error)
    assert rec.scans == [] and rec.reconnects == 4 and waits == [0.5, 1.0, 2.0, 4.0]


class _Payload:
    """Unpickling this would create the file named in ``marker`` (it must never happen)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_replay_never_unpickles(tmp_path, capsys):
    import pickle

    marker = tmp_path / "executed"
    obj = np.empty(1, dtype=object)
    obj[0] = _Payload(str(marker))
    f = tmp_path / "evil.npz"
    np.savez(f, angle_rad=obj, range_m=np.zeros((1, 3)), quality=np.zeros((1, 3)))
    g = tmp_path / "evil2.npz"
    g.write_bytes(pickle.dumps(_Payload(str(marker))))  # a bare pickle named like a recording
    for path in (f, g):
        assert main(["lidar", "replay", str(path), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert "DataFormatError" in err and str(path) in err
    from jaxslam.errors import DataFormatError
    from jaxslam.io.recording import read_recording

    with pytest.raises(DataFormatError, match="pickled Python objects"):
        read_recording(str(f))
    with pytest.raises(DataFormatError):
        read_recording(str(g))
    assert not marker.exists()


def test_record_at_one_percent_faults_has_no_impossible_angle(tmp_path):
    """The issue's recording (20 revolutions, ``--faults 0.01``: 1 % corrupted bytes, 0.1 %
    dropped, stalls, stale bytes) gave angles up to 8.78 rad. Now every angle is below 2 pi and
    strictly increasing within its revolution, and the summary counts each rejection kind."""
    from jaxslam.io.rplidar_emulator import Faults

    with RPLidarEmulator(seed=100, realtime=False, faults=Faults.from_rate(0.01)) as e:
        rec = tmp_path / "scans.npz"
        argv = ["lidar", "record", "--port", e.port, "--scans", "20", "--out", str(tmp_path)]
        assert main(argv) == 0
        corrupted = e.log.bytes_corrupted
    z = np.load(rec, allow_pickle=False)
    assert z["count"].shape[0] == 20 and corrupted > 300
    for a, c in zip(z["angle_rad"], z["count"], strict=True):
        assert c > 330
        assert np.all((a[:c] >= 0) & (a[:c] < 2 * np.pi))
        assert np.all(np.diff(a[:c]) > 0)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["rejected_angle_range"] > 0 and s["rejected_angle_sequence"] > 0
    assert s["start_flags_cleared"] > 0 and s["complete"] is True
    assert s["rejected"] == (
        s["rejected_angle_range"] + s["rejected_quality_distance"] + s["rejected_angle_sequence"]
    )
    assert int(z["rejected_nodes"]) == s["rejected"]


def test_record_ctrl_c_in_a_subprocess_keeps_the_scans(tmp_path):
    """``jaxslam lidar record`` as its own process, at the device's rate, sent a real SIGINT once
    scans flow: it stops after the revolution in progress, writes the recording and the summary
    (``interrupted: true``) and exits 0."""
    import os
    import signal
    import subprocess
    import sys
    import time

    e = RPLidarEmulator(seed=5, realtime=True)
    e.start()
    try:
        rec = tmp_path / "scans.npz"
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "jaxslam.cli.main",
                "lidar",
                "record",
                "--port",
                e.port,
                "--scans",
                "1000",
                "--out",
                str(tmp_path),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        deadline = time.monotonic() + 120
        while e.log.packets < 3 * 360 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)  # scans flow once the recorder is inside its loop (handler installed)
        assert e.log.packets >= 3 * 360, proc.communicate(timeout=5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        e.stop()
    assert proc.returncode == 0, err[-2000:]
    assert "interrupted" in err
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["interrupted"] is True and s["complete"] is False and s["error"] is None
    with np.load(rec, allow_pickle=False) as z:
        n = z["range_m"].shape[0]
        assert 2 <= n < 1000 and n == s["scans"]
        assert np.all(np.abs(z["count"] - 360) <= 20)  # whole revolutions only
