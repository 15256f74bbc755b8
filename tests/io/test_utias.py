"""UTIAS MRCLAM loader: real-data counts and geometry, synthetic semantics, malformed files."""

from __future__ import annotations

import numpy as np
import pytest

from jaxslam.errors import ConfigError, DataFormatError, DataNotFoundError
from jaxslam.io.utias import DataFileNotFoundError, load_utias, utias_sequence

DS = ("ekf", "utias_mrclam", "MRCLAM_Dataset1")
RAW_ROWS = {1: 5723, 2: 6699}  # SOURCES.md


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture(scope="module")
def folder(data_file):
    return data_file(*DS)


@pytest.fixture(scope="module")
def robot1(folder):
    return load_utias(folder, 1)


@pytest.fixture(scope="module")
def seq1(robot1):
    return utias_sequence(robot1)


# ------------------------------------------------------------------------------------ real data


def test_real_counts_and_ranges(folder, robot1):
    d = robot1
    assert d.robot == 1 and d.odometry.shape == (75000, 3) and d.groundtruth.shape == (75000, 4)
    assert d.landmarks.shape == (15, 2) and d.n_landmarks == 15
    np.testing.assert_array_equal(d.landmark_subjects, np.arange(6, 21))
    lm = np.loadtxt(folder / "Landmark_Groundtruth.dat")
    np.testing.assert_array_equal(d.landmarks, lm[np.argsort(lm[:, 0]), 1:3])
    # independent count: raw rows whose barcode belongs to a landmark subject (6..20)
    raw = np.loadtxt(folder / "Robot1_Measurement.dat")
    bc = np.loadtxt(folder / "Barcodes.dat").astype(int)
    subject = dict(zip(bc[:, 1], bc[:, 0], strict=True))
    subj = np.array([subject.get(int(c), -1) for c in raw[:, 1]])
    assert raw.shape[0] == RAW_ROWS[1]
    assert d.measurements.shape == (int((subj >= 6).sum()), 4) == (4771, 4)
    assert d.dropped_robot_measurements == int(((subj >= 1) & (subj <= 5)).sum()) == 952
    assert d.dropped_unknown_barcodes == 0
    np.testing.assert_array_equal(d.measurements[:, 1], subj[subj >= 6] - 6)  # 6..20 -> 0..14
    np.testing.assert_array_equal(d.measurements[:, 2:], raw[subj >= 6, 2:])
    assert d.odometry[:, 0].min() == 0.0 and d.odometry[-1, 0] == pytest.approx(1499.98)
    assert 0.9 < d.measurements[:, 2].min() and d.measurements[:, 2].max() < 9.3
    assert np.abs(d.measurements[:, 3]).max() < 0.6
    assert np.abs(d.groundtruth[:, 3]).max() <= np.pi


def test_time_column_is_5_digit_rounding_of_50hz_grid(folder, robot1):
    """The file's times are the '%.5g' printing of k * 0.02 s; the loader restores the grid."""
    raw_t = np.loadtxt(folder / "Robot1_Odometry.dat", usecols=0)
    grid = 0.02 * np.arange(raw_t.size)
    printed = np.array([float(f"{g:.5g}") for g in grid])
    np.testing.assert_allclose(raw_t, printed, rtol=0, atol=1e-9)
    assert (np.diff(raw_t) == 0).sum() > 19000  # the defect: 0.1 s resolution after 1000 s
    assert robot1.time_regridded and robot1.sample_period == pytest.approx(0.02, abs=1e-12)
    np.testing.assert_allclose(robot1.odometry[:, 0], grid, atol=1e-9)
    np.testing.assert_allclose(robot1.groundtruth[:, 0], grid, atol=1e-9)
    np.testing.assert_allclose(
        robot1.odometry[:, 1:], np.loadtxt(folder / "Robot1_Odometry.dat")[:, 1:]
    )


def test_robot2_loads(folder):
    d = load_utias(folder, robot=2)
    raw = np.loadtxt(folder / "Robot2_Measurement.dat")
    assert raw.shape[0] == RAW_ROWS[2]
    assert d.measurements.shape[0] + d.dropped_robot_measurements == RAW_ROWS[2]
    assert d.time_regridded


def test_real_sequence_shapes(robot1, seq1):
    s = seq1
    assert len(s) == 74999 and s.z.shape == (74999, 8, 2) and s.max_obs == 8
    np.testing.assert_allclose(s.controls[:, 2], 0.02, atol=1e-9)
    np.testing.assert_allclose(s.times, 0.02 * np.arange(1, 75000), atol=1e-9)
    assert s.overflow.sum() == 0 and s.mask.sum(axis=1).max() == 6
    assert s.mask.sum() == robot1.measurements.shape[0]
    assert s.ids.dtype == np.int32 and s.overflow.dtype == np.int32 and s.mask.dtype == bool
    assert (s.ids[~s.mask] == -1).all() and (s.ids[s.mask] >= 0).all() and (s.ids < 15).all()
    np.testing.assert_allclose(s.initial_pose, robot1.groundtruth[0, 1:])
    np.testing.assert_allclose(s.truth[:, :2], robot1.groundtruth[1:, 1:3])


def test_real_measurements_agree_with_vicon_geometry(seq1):
    """Range/bearing predicted from the Vicon pose and landmark map match the measurements."""
    s = seq1
    k, j = np.nonzero(s.mask)
    p, lm = s.truth[k], s.landmarks[s.ids[k, j]]
    d = lm - p[:, :2]
    er = s.z[k, j, 0] - np.hypot(d[:, 0], d[:, 1])
    eb = _wrap(s.z[k, j, 1] - (np.arctan2(d[:, 1], d[:, 0]) - p[:, 2]))
    assert abs(np.median(er)) < 0.05 and np.median(np.abs(er)) < 0.15
    assert np.median(np.abs(eb)) < 0.04
    # with the bearing sign flipped the same check fails clearly
    eb_flip = _wrap(-s.z[k, j, 1] - (np.arctan2(d[:, 1], d[:, 0]) - p[:, 2]))
    assert np.median(np.abs(eb_flip)) > 0.3


@pytest.mark.parametrize("decimate", [1, 5])
def test_real_dead_reckoning_follows_vicon(robot1, seq1, decimate):
    """Unicycle dead reckoning over 10 s windows from the Vicon pose stays near the Vicon path."""
    s = seq1 if decimate == 1 else utias_sequence(robot1, decimate=decimate)
    n = 500 // decimate
    errs = []
    for st in range(0, len(s) - n, len(s) // 25):
        x = (s.initial_pose if st == 0 else s.truth[st - 1]).copy()
        for v, w, dt in s.controls[st : st + n]:
            x = x + np.array([v * dt * np.cos(x[2]), v * dt * np.sin(x[2]), w * dt])
        errs.append(np.hypot(*(x[:2] - s.truth[st + n - 1, :2])))
    assert np.median(errs) < 0.15 and np.max(errs) < 0.4


def test_real_decimate_and_window(robot1):
    s = utias_sequence(robot1, decimate=5, t_start=100.0, t_end=200.0, max_obs=2)
    odo = robot1.odometry
    rows = np.nonzero((odo[:, 0] >= 100 - 1e-9) & (odo[:, 0] <= 200 + 1e-9))[0]
    assert len(s) == (rows.size - 1) // 5 == 1000 and s.start_time == pytest.approx(100.0)
    np.testing.assert_allclose(s.controls[:, 2], 0.1, atol=1e-9)
    np.testing.assert_allclose(s.controls[:, 0], odo[rows[:-1], 1].reshape(-1, 5).mean(1))
    np.testing.assert_allclose(s.controls[:, 1], odo[rows[:-1], 2].reshape(-1, 5).mean(1))
    np.testing.assert_allclose(s.initial_pose, robot1.groundtruth[rows[0], 1:])
    m = robot1.measurements
    n_in = int(((m[:, 0] > 100 + 1e-6) & (m[:, 0] <= s.times[-1] + 1e-6)).sum())
    assert s.mask.sum() + s.overflow.sum() == n_in
    assert s.overflow.sum() > 0 and s.mask.sum(1).max() == 2  # overflow is counted, not silent


# ------------------------------------------------------------------------------------ synthetic

BARCODES = "# header\n# Subject # Barcode #\n" + "".join(
    f"{s} {c}\n" for s, c in zip(range(1, 8), (5, 14, 41, 32, 23, 72, 27), strict=True)
)
LANDMARKS = "# header\n7 2.0 1.0 0.001 0.001\n6 1.0 0.0 0.001 0.001\n"


def _write(folder, files):
    folder.mkdir(exist_ok=True)
    for name, text in files.items():
        (folder / name).write_text(text)
    return folder


def _tiny(tmp_path, **over):
    files = {
        "Barcodes.dat": BARCODES,
        "Landmark_Groundtruth.dat": LANDMARKS,
        "Robot1_Odometry.dat": "0 1 0\n1 1 0.5\n2 0 0\n3 2 0\n",
        "Robot1_Groundtruth.dat": "0 0 0 2.95\n4 2 0 -3.0\n",
        "Robot1_Measurement.dat": "0 72 1 0\n1 72 1.5 0.1\n1.5 27 2 0.2\n1.5 5 3 0\n"
        "1.5 99 3 0\n3 27 2.5 -0.1\n3.5 72 1 0\n",
    }
    files.update(over)
    return _write(tmp_path / "ds", files)


def test_synthetic_mapping_assignment_and_interpolation(tmp_path):
    d = load_utias(_tiny(tmp_path))
    np.testing.assert_array_equal(d.landmark_subjects, [6, 7])
    np.testing.assert_array_equal(d.landmarks, [[1.0, 0.0], [2.0, 1.0]])
    np.testing.assert_array_equal(d.landmark_barcodes, [72, 27])
    assert d.dropped_robot_measurements == 1 and d.dropped_unknown_barcodes == 1
    np.testing.assert_array_equal(d.measurements[:, 1], [0, 0, 1, 1, 0])
    s = utias_sequence(d, max_obs=1)
    # steps (0,1], (1,2], (2,3]: t=0 and t=3.5 belong to none; t=1 -> 0; t=1.5 -> 1; t=3 -> 2
    np.testing.assert_array_equal(s.times, [1, 2, 3])
    np.testing.assert_array_equal(s.controls, [[1, 0, 1], [1, 0.5, 1], [0, 0, 1]])
    np.testing.assert_array_equal(s.mask[:, 0], [True, True, True])
    np.testing.assert_array_equal(s.ids[:, 0], [0, 1, 1])
    np.testing.assert_allclose(s.z[:, 0], [[1.5, 0.1], [2.0, 0.2], [2.5, -0.1]])
    np.testing.assert_array_equal(s.overflow, [0, 0, 0])
    # heading 2.95 -> -3.0 over 4 s is a +0.333 rad turn through pi (not -5.95 rad backwards)
    th = 2.95 + s.times * (2 * np.pi - 5.95) / 4
    np.testing.assert_allclose(s.truth, np.column_stack([s.times / 2, 0 * th, _wrap(th)]))
    assert s.truth[2, 2] < -3.0  # wrapped past pi
    np.testing.assert_allclose(s.initial_pose, [0, 0, 2.95])
    assert not d.time_regridded  # exact times: nothing to repair


def test_synthetic_overflow_counted(tmp_path):
    meas = "1 72 1 0\n1 27 1 0\n1 72 2 0\n"
    d = load_utias(_tiny(tmp_path, **{"Robot1_Measurement.dat": meas}))
    s = utias_sequence(d, max_obs=2)
    np.testing.assert_array_equal(s.overflow, [1, 0, 0])
    np.testing.assert_array_equal(s.ids[0], [0, 1])  # file order kept


def test_dt_weighted_merge_with_irregular_times(tmp_path):
    odo = "0 1 0\n1 3 1\n3 0 0\n"
    d = load_utias(_tiny(tmp_path, **{"Robot1_Odometry.dat": odo}))
    s = utias_sequence(d, decimate=2)
    np.testing.assert_allclose(s.controls, [[(1 * 1 + 3 * 2) / 3, 2 / 3, 3.0]])


def test_argument_validation(tmp_path):
    folder = _tiny(tmp_path)
    for bad in (0, 6, 1.0, True, "1"):
        with pytest.raises(ConfigError):
            load_utias(folder, robot=bad)
    with pytest.raises(DataFileNotFoundError) as ei:
        load_utias(folder, robot=2)
    assert isinstance(ei.value, DataNotFoundError) and isinstance(ei.value, DataFormatError)
    assert ei.value.path == str(folder / "Robot2_Odometry.dat")
    with pytest.raises(DataNotFoundError):
        load_utias(tmp_path / "nope")
    d = load_utias(folder)
    for kw in ({"max_obs": 0}, {"decimate": 0}, {"decimate": 2.0}, {"t_start": 2, "t_end": 1}):
        with pytest.raises(ConfigError):
            utias_sequence(d, **kw)
    with pytest.raises(ConfigError, match="need at least"):
        utias_sequence(d, t_start=0.5, t_end=1.5)
    with pytest.raises(ConfigError, match="need at least 5"):
        utias_sequence(d, decimate=4)


# ------------------------------------------------------------------------------------ malformed

GOOD = {
    "Robot1_Odometry.dat": ("0 1 0\n1 1 0\n2 1 0\n", "1 x 0", "1 1"),
    "Robot1_Groundtruth.dat": ("0 0 0 0\n1 1 0 0\n2 2 0 0\n", "1 x 0 0", "1 1 0"),
    "Robot1_Measurement.dat": ("0.5 72 1 0\n1 72 1 0\n1.5 27 1 0\n", "1 72 x 0", "1 72 1"),
    "Barcodes.dat": (BARCODES, "6 x", "6"),
    "Landmark_Groundtruth.dat": ("# h\n6 1 0 0 0\n7 2 1 0 0\n", "7 x 1 0 0", "7 2 1 0"),
}
DEFECTS = ["columns", "nan", "inf", "text"]


def _bad_line(name, defect):
    good, text, short = GOOD[name]
    lines = good.splitlines()
    k = next(i for i, s in enumerate(lines) if not s.startswith("#")) + 1  # 2nd data line
    repl = {
        "columns": short,
        "text": text,
        "nan": text.replace("x", "nan"),
        "inf": text.replace("x", "inf"),
    }[defect]
    if name == "Barcodes.dat":
        repl = {"columns": "6", "text": "6 x", "nan": "6 nan", "inf": "6 inf"}[defect]
        k = 7  # subject 6's line
    lines[k] = repl
    return "\n".join(lines) + "\n", k + 1


@pytest.mark.parametrize("defect", DEFECTS)
@pytest.mark.parametrize("name", list(GOOD))
def test_malformed_file_names_path_and_line(tmp_path, name, defect):
    text, line = _bad_line(name, defect)
    files = {n: g for n, (g, _, _) in GOOD.items()}
    files[name] = text
    folder = _write(tmp_path / "ds", files)
    load_utias(_write(tmp_path / "ok", {n: g for n, (g, _, _) in GOOD.items()}))  # control
    with pytest.raises(DataFormatError) as ei:
        load_utias(folder)
    assert ei.value.path == str(folder / name) and ei.value.line == line


@pytest.mark.parametrize("name", list(GOOD))
def test_empty_and_missing_file(tmp_path, name):
    files = {n: g for n, (g, _, _) in GOOD.items()}
    files[name] = "# only a comment\n"
    folder = _write(tmp_path / "ds", files)
    with pytest.raises(DataFormatError, match="data rows|at least") as ei:
        load_utias(folder)
    assert ei.value.path == str(folder / name) and ei.value.line is None
    (folder / name).unlink()
    with pytest.raises(DataFileNotFoundError, match="does not exist") as ei:
        load_utias(folder)
    assert ei.value.path == str(folder / name) and ei.value.line is None


@pytest.mark.parametrize(
    "name, text, line, msg",
    [
        ("Robot1_Odometry.dat", "0 1 0\n2 1 0\n1 1 0\n", 3, "before the previous"),
        ("Robot1_Groundtruth.dat", "# c\n0 0 0 0\n\n2 0 0 0\n1 0 0 0\n", 5, "before"),
        ("Robot1_Measurement.dat", "1 72 1 0\n1 72.5 1 0\n", 2, "not an integer"),
        ("Robot1_Measurement.dat", "1 72 1 0\n1 72 -1 0\n", 2, "not positive"),
        ("Barcodes.dat", "1 5\n6 72\n7 72\n", 3, "appears twice"),
        ("Landmark_Groundtruth.dat", "6 1 0 0 0\n6 2 0 0 0\n", 2, "twice"),
        ("Landmark_Groundtruth.dat", "6 1 0 0 0\n2 2 0 0 0\n", 2, "is a robot"),
    ],
)
def test_semantic_errors(tmp_path, name, text, line, msg):
    files = {n: g for n, (g, _, _) in GOOD.items()}
    files[name] = text
    folder = _write(tmp_path / "ds", files)
    with pytest.raises(DataFormatError, match=msg) as ei:
        load_utias(folder)
    assert ei.value.path == str(folder / name) and ei.value.line == line
