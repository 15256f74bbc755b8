"""Victoria Park loader: real-data counts, bearing convention, step merging, malformed files."""

from __future__ import annotations

import numpy as np
import pytest

from jaxslam.errors import ConfigError, DataFormatError, DataNotFoundError
from jaxslam.io.utias import DataFileNotFoundError
from jaxslam.io.victoria import (
    MAX_DETECTIONS_PER_SCAN,
    VictoriaCar,
    load_victoria,
    victoria_sequence,
)

DS = ("ekf", "victoria_park")


@pytest.fixture(scope="module")
def vp(data_file):
    return load_victoria(data_file(*DS))


@pytest.fixture(scope="module")
def seq(vp):
    return victoria_sequence(vp)


# ------------------------------------------------------------------------------------ real data


def test_real_counts_and_ranges(data_file, vp):
    raw = np.loadtxt(data_file(*DS, "rfs_slam_ascii", "measurements.dat"))
    assert vp.meas.shape == (52974, 4) and vp.inputs.shape == (61945, 3)
    assert vp.gps.shape == (4466, 3) and vp.scan_times.shape == (7230,)
    np.testing.assert_array_equal(vp.meas[:, [0, 1, 3]], raw[:, [0, 1, 3]])
    np.testing.assert_allclose(vp.meas[:, 2], raw[:, 2] - np.pi / 2, atol=1e-15)
    assert vp.meas[0, 0] == pytest.approx(0.852) and vp.meas[-1, 0] == pytest.approx(1549.241)
    assert vp.inputs[0, 0] == pytest.approx(0.973) and vp.inputs[-1, 0] == pytest.approx(1549.573)
    assert vp.gps[-1, 0] == pytest.approx(1549.226)
    np.testing.assert_allclose(np.diff(vp.inputs[:, 0]), 0.025, atol=1e-9)  # 40 Hz
    assert -np.pi / 2 < vp.meas[:, 2].min() < -1.4 and 1.5 < vp.meas[:, 2].max() < np.pi / 2
    _, counts = np.unique(raw[:, 0], return_counts=True)
    assert counts.max() == MAX_DETECTIONS_PER_SCAN
    assert vp.car == VictoriaCar(L=2.83, H=0.76, a=0.95, b=0.5)


def test_real_sequence_counts(vp, seq):
    s = seq
    assert len(s) == np.union1d(vp.inputs[:, 0], vp.scan_times).size == 68890
    assert s.z.shape == (68890, MAX_DETECTIONS_PER_SCAN, 2) and s.max_obs == 18
    near = vp.meas[:, 1] <= 30.0
    assert s.mask.sum() == near.sum() == 37398 and s.dropped_range == (~near).sum()
    assert s.overflow.sum() == 0 and s.mask.sum(1).max() == 14 and s.has_scan.sum() == 7230
    np.testing.assert_allclose(s.controls[1:, 2], np.diff(s.times))
    assert s.controls[0, 2] == 0.0 and s.controls[:, 2].max() == pytest.approx(0.121)
    assert s.gps.shape == (4466, 3)
    s10 = victoria_sequence(vp, max_obs=10)
    assert s10.overflow.sum() > 0 and s10.mask.sum() + s10.overflow.sum() == 37398
    s_all = victoria_sequence(vp, max_range=100.0)
    assert s_all.mask.sum() == 52974 and s_all.overflow.sum() == 0  # 18 slots always suffice


def _reference_steps(inputs, meas, max_obs, max_range, t_end):
    """Plain event loop: the independent reference of victoria_sequence."""
    events = sorted(
        {float(t) for t in inputs[:, 0] if t <= t_end}
        | {float(t) for t in meas[:, 0] if t <= t_end}
    )
    controls, zs = [], []
    prev = events[0]
    for t in events:
        held = [row for row in inputs if row[0] <= prev]
        u = held[-1] if held else inputs[0]
        controls.append([u[1], u[2], t - prev])
        zs.append([(r[1], r[2]) for r in meas if r[0] == t and r[1] <= max_range][:max_obs])
        prev = t
    return np.array(events), np.array(controls), zs


def test_sequence_matches_event_loop_reference(vp):
    t_end = 20.0
    s = victoria_sequence(vp, max_obs=4, max_range=25.0, t_end=t_end)
    times, controls, zs = _reference_steps(vp.inputs[:1000], vp.meas[:2000], 4, 25.0, t_end)
    np.testing.assert_array_equal(s.times, times)
    np.testing.assert_allclose(s.controls, controls, atol=1e-12)
    for k, zk in enumerate(zs):
        n = len(zk)
        assert s.mask[k].sum() == n and s.mask[k, :n].all()
        if n:
            np.testing.assert_allclose(s.z[k, :n], np.array(zk))
    assert s.gps[-1, 0] <= t_end and s.times[-1] <= t_end


def test_bearing_convention_against_dead_reckoning(seq, vp):
    """Trees seen ~1 s apart while turning land on each other in the world frame only with the
    counter-clockwise bearing (laser - pi/2) and the laser L + a ahead of the rear axle."""
    s, car = seq, vp.car
    v, steer, dt = s.controls.T
    vc = v / (1 - np.tan(steer) * car.H / car.L)
    dphi = dt * vc / car.L * np.tan(steer)
    phi_prev = np.concatenate([[0.0], np.cumsum(dphi)[:-1]])
    pose = np.column_stack(
        [
            np.cumsum(dt * vc * np.cos(phi_prev)),
            np.cumsum(dt * vc * np.sin(phi_prev)),
            phi_prev + dphi,
        ]
    )
    idx = np.nonzero(s.has_scan & (s.mask.sum(1) >= 3))[0]
    pairs = [
        (i, j)
        for i, j in zip(idx[:-5], idx[5:], strict=True)
        if abs(steer[j]) > 0.15 and s.times[j] - s.times[i] < 3.0
    ]
    assert len(pairs) > 500

    def spread(sign, fwd):
        out = []
        for i, j in pairs:
            pts = []
            for k in (i, j):
                x, y, th = pose[k]
                c, sn = np.cos(th), np.sin(th)
                lx, ly = x + c * fwd - sn * car.b, y + sn * fwd + c * car.b
                r, b = s.z[k, s.mask[k], 0], sign * s.z[k, s.mask[k], 1]
                pts.append(np.column_stack([lx + r * np.cos(th + b), ly + r * np.sin(th + b)]))
            out.append(np.median(np.linalg.norm(pts[1][:, None] - pts[0][None], axis=-1).min(1)))
        return np.median(out)

    good = spread(+1, car.laser_forward)
    assert good < 1.0
    assert spread(-1, car.laser_forward) > 4 * good
    assert spread(+1, 0.0) > 2 * good


def test_car_constants_and_validation(tmp_path):
    car = VictoriaCar()
    assert (car.L, car.H, car.a, car.b) == (2.83, 0.76, 0.95, 0.5)
    assert car.laser_forward == pytest.approx(3.78) and car.laser_left == 0.5
    assert hash(car) == hash(VictoriaCar())  # usable as a static argument
    for kw in ({"L": 0.0}, {"H": float("nan")}, {"a": "1"}, {"b": True}):
        with pytest.raises(ConfigError):
            VictoriaCar(**kw)
    with pytest.raises(DataNotFoundError):
        load_victoria(tmp_path / "nope")


# ------------------------------------------------------------------------------------ synthetic

GOOD = {
    "measurements.dat": "0.5 10 1.5707963 0.3\n0.5 40 0.5 0.2\n1.0 5 2.0 0.1\n",
    "inputs.dat": "0.4 1.0 0.0\n0.6 2.0 0.1\n0.8 3.0 -0.1\n",
    "gps.dat": "0.0 1 2\n0.7 3 4\n1.2 5 6\n",
}


def _write(folder, files):
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (folder / name).write_text(text)
    return folder


def test_synthetic_merge(tmp_path):
    d = load_victoria(_write(tmp_path / "vp" / "rfs_slam_ascii", GOOD).parent)
    assert d.folder == str(tmp_path / "vp" / "rfs_slam_ascii")
    s = victoria_sequence(d, max_obs=1, max_range=30.0)
    np.testing.assert_allclose(s.times, [0.4, 0.5, 0.6, 0.8, 1.0])
    np.testing.assert_allclose(
        s.controls,
        [[1, 0, 0], [1, 0, 0.1], [1, 0, 0.1], [2, 0.1, 0.2], [3, -0.1, 0.2]],
        atol=1e-12,
    )
    np.testing.assert_array_equal(s.mask[:, 0], [False, True, False, False, True])
    np.testing.assert_allclose(s.z[1, 0], [10, 1.5707963 - np.pi / 2])
    np.testing.assert_allclose(s.z[4, 0], [5, 2.0 - np.pi / 2])
    np.testing.assert_allclose(s.diameter[[1, 4], 0], [0.3, 0.1])
    assert s.dropped_range == 1 and s.overflow.sum() == 0
    np.testing.assert_array_equal(s.has_scan, [False, True, False, False, True])
    s2 = victoria_sequence(d, max_obs=1, max_range=50.0, t_end=0.55)
    np.testing.assert_array_equal(s2.overflow, [0, 1])
    np.testing.assert_allclose(s2.gps, [[0, 1, 2]])
    for kw in ({"max_obs": 0}, {"max_range": 0.0}, {"max_range": "x"}, {"t_end": 0.1}):
        with pytest.raises(ConfigError):
            victoria_sequence(d, **kw)


# ------------------------------------------------------------------------------------ malformed

SUBST = {
    "columns": lambda toks: toks[:-1],
    "nan": lambda toks: [toks[0], "nan", *toks[2:]],
    "inf": lambda toks: [toks[0], "-inf", *toks[2:]],
    "text": lambda toks: [toks[0], "1.0.0", *toks[2:]],
}


@pytest.mark.parametrize("defect", list(SUBST))
@pytest.mark.parametrize("name", list(GOOD))
def test_malformed_file_names_path_and_line(tmp_path, name, defect):
    lines = GOOD[name].splitlines()
    lines[1] = " ".join(SUBST[defect](lines[1].split()))
    folder = _write(tmp_path, {**GOOD, name: "\n".join(lines) + "\n"})
    with pytest.raises(DataFormatError) as ei:
        load_victoria(folder)
    assert ei.value.path == str(folder / name) and ei.value.line == 2


@pytest.mark.parametrize("name", list(GOOD))
def test_empty_and_missing_file(tmp_path, name):
    folder = _write(tmp_path, {**GOOD, name: "\n\n"})
    with pytest.raises(DataFormatError, match="at least") as ei:
        load_victoria(folder)
    assert ei.value.path == str(folder / name) and ei.value.line is None
    (folder / name).unlink()
    with pytest.raises(DataFileNotFoundError) as ei:
        load_victoria(folder)
    assert ei.value.path == str(folder / name) and isinstance(ei.value, DataNotFoundError)


@pytest.mark.parametrize(
    "name, text, msg",
    [
        ("measurements.dat", "1 10 1 0.3\n0.5 10 1 0.3\n", "before the previous"),
        ("measurements.dat", "1 10 1 0.3\n1 0 1 0.3\n", "range is not positive"),
        ("measurements.dat", "1 10 1 0.3\n1 10 3.2 0.3\n", r"outside \[0, pi\]"),
        ("measurements.dat", "1 10 1 0.3\n1 10 1 -0.1\n", "diameter is negative"),
        ("inputs.dat", "1 0 0\n1 0 0\n", "is not after"),
        ("gps.dat", "1 0 0\n0.5 0 0\n", "before the previous"),
    ],
)
def test_semantic_errors(tmp_path, name, text, msg):
    folder = _write(tmp_path, {**GOOD, name: "# header comment\n" + text})
    with pytest.raises(DataFormatError, match=msg) as ei:
        load_victoria(folder)
    assert ei.value.path == str(folder / name) and ei.value.line == 3
