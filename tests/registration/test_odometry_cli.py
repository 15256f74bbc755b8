"""``jaxslam odometry FOLDER`` on KITTI 00 Velodyne scans (the 3D path): the relative pose of
frames 94 -> 95 against the KITTI ground truth, and the timestamps taken from ``times.txt`` (or
flagged as frame numbers when there is none)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxslam.cli._common import contract_problems
from jaxslam.cli.main import main
from jaxslam.errors import DataFormatError
from jaxslam.io.trajectory import read_kitti, read_kitti_times, read_tum
from jaxslam.pipelines.odometry import FRAME_INDEX

# KITTI 00 calib.txt Tr (velodyne -> cam0), as in /work/shared/data/lidar/SOURCES.md
TR = np.eye(4)
TR[:3] = [
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
]


def _relative_error(T, gt):
    D = np.linalg.inv(gt) @ np.linalg.inv(T[0]) @ T[1]
    angle = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return np.linalg.norm(D[:3, 3]), angle


def test_kitti_folder_odometry_and_times(data_file, tmp_path, capsys):
    f94 = data_file("lidar", "kitti00", "000094.bin")
    f95 = data_file("lidar", "kitti00", "000095.bin")
    P = read_kitti(data_file("lidar", "kitti00", "poses_00_cam0.csv"))
    gt = np.linalg.inv(TR) @ np.linalg.inv(P[94]) @ P[95] @ TR  # |t| = 0.475 m

    # KITTI layout: sequences/00/times.txt beside sequences/00/velodyne/*.bin
    seq = tmp_path / "00"
    (seq / "velodyne").mkdir(parents=True)
    for f in (f94, f95):
        (seq / "velodyne" / f.name).symlink_to(f)
    times = 0.5 + 0.1036 * np.arange(120) + 1e-3 * np.sin(np.arange(120))  # not 0.1 k
    np.savetxt(seq / "times.txt", times, fmt="%.6e")
    out = tmp_path / "with_times"
    assert main(["odometry", str(seq / "velodyne"), "--out", str(out)]) == 0
    # the CLI contract (tests/cli/test_contract.py lists this test as the one that covers "odometry")
    assert contract_problems(out, "odometry") == []
    closing = [
        ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("jaxslam odometry: ")
    ]
    assert len(closing) == 1 and closing[0].startswith(
        f"jaxslam odometry: wrote 2 files to {out} (trajectory.tum, trajectory.png); 2 scans"
    )
    s = json.loads((out / "summary.json").read_text())
    assert s["scans"] == 2 and s["dimension"] == 3
    assert s["timestamps"] == f"times.txt ({seq / 'times.txt'})"
    t, T = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(t, np.loadtxt(seq / "times.txt")[[94, 95]], atol=1e-9)
    et, er = _relative_error(T, gt)
    # measured 0.74 cm / 0.017 deg; no registration (the constant-velocity guess) is 47.5 cm off
    assert et < 0.03 and er < 0.1, (et, er)
    assert s["converged_fraction"] == 0.5  # the first scan only starts the map

    # the shared folder has no times.txt: frame numbers, flagged; the same poses
    out2 = tmp_path / "no_times"
    capsys.readouterr()
    assert main(["odometry", str(f94.parent), "--max-scans", "2", "--out", str(out2)]) == 0
    assert "frame number" in capsys.readouterr().err
    s2 = json.loads((out2 / "summary.json").read_text())
    assert s2["timestamps"] == FRAME_INDEX
    t2, T2 = read_tum(out2 / "trajectory.tum")
    np.testing.assert_array_equal(t2, [94.0, 95.0])
    np.testing.assert_allclose(T2, T, atol=1e-8)


def test_kitti_times_errors(data_file, tmp_path, capsys):
    f94 = data_file("lidar", "kitti00", "000094.bin")
    seq = tmp_path / "s"
    seq.mkdir()
    (seq / f94.name).symlink_to(f94)
    (seq / "times.txt").write_text("0.0\n0.1\n")  # too short for frame 94
    assert main(["odometry", str(seq), "--out", str(tmp_path / "o")]) == 2
    assert "reach frame 94" in capsys.readouterr().err
    log = tmp_path / "x.log"
    log.write_text("")
    assert (
        main(
            ["odometry", str(log), "--times", str(seq / "times.txt"), "--out", str(tmp_path / "o")]
        )
        == 2
    )
    assert "ConfigError" in capsys.readouterr().err
    bad = tmp_path / "times.txt"
    bad.write_text("0.0\n0.1 2\n")
    with pytest.raises(DataFormatError, match=r"times.txt:2: .*1 value"):
        read_kitti_times(bad)
    bad.write_text("0.0\n0.2\n0.1\n")
    with pytest.raises(DataFormatError, match=r"times.txt:3: .*before"):
        read_kitti_times(bad)
    bad.write_text("# nothing\n")
    with pytest.raises(DataFormatError, match="no times"):
        read_kitti_times(bad)
    bad.write_text("1.5e+00\n 2.0 \n")
    np.testing.assert_array_equal(read_kitti_times(bad), [1.5, 2.0])
