"""Every figure of ``jaxslam.plot`` rendered on small inputs and inspected, not only written:
axis labels on every data axes, a title, a legend wherever more than one series is labelled,
and distinct colours for the labelled series of one axes."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.figure  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402

RNG = np.random.default_rng(0)


@pytest.fixture
def figures(monkeypatch):
    """The figures saved while a test runs (checked after the plot function closed them)."""
    seen = []
    orig = matplotlib.figure.Figure.savefig

    def spy(self, *a, **k):
        seen.append(self)
        return orig(self, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    return seen


def _series(ax, style=True):
    """(label, look) of the labelled lines and collections of an axes: the look is the colour
    with (``style``) the kind of mark (line style and marker, or points), so that a truth drawn
    as a line and as points in one colour counts as two looks."""
    out = []
    for a in [*ax.get_lines(), *ax.collections]:
        lab = a.get_label()
        if lab and not lab.startswith("_"):
            line = hasattr(a, "get_xydata")
            col = a.get_color() if line else a.get_facecolor()
            col = (
                np.asarray(col).reshape(-1, 4)[0]
                if np.ndim(col) and np.size(col) >= 4
                else to_rgba(col)
            )
            look = tuple(np.round(col, 3).tolist())
            if style:
                look += (a.get_linestyle(), str(a.get_marker())) if line else ("points",)
            out.append((lab, look))
    return out


def check(fig, *, distinct=True):
    sup = fig._suptitle.get_text() if fig._suptitle is not None else ""
    data_axes = [ax for ax in fig.axes if ax.has_data()]
    assert data_axes, "an empty figure"
    assert sup or any(ax.get_title() for ax in fig.axes), "a figure without a title"
    for ax in data_axes:
        if ax.images and not ax.get_lines() and not ax.collections:
            continue  # an image panel (descriptor) has its own axes convention, checked apart
        assert ax.get_xlabel() or ax.get_ylabel(), f"axes {ax.get_title()!r} without labels"
        s = _series(ax)
        if len(s) > 1:
            assert ax.get_legend() is not None, f"{len(s)} labelled series and no legend"
            if distinct:
                cols = [c for _, c in s]
                assert len(set(cols)) == len(cols), f"series look the same: {s}"


def test_ekf_figures(tmp_path, figures):
    from jaxslam.plot.ekf import plot_nees, plot_slam_map, plot_trajectories

    tr = np.cumsum(RNG.normal(size=(50, 3)), 0)
    lm = RNG.normal(size=(6, 2)) * 5
    plot_slam_map(tmp_path / "a.png", true_traj=tr, est_traj=tr + 0.1, true_landmarks=lm, est_landmarks=lm + 0.1,
                  est_landmark_covs=np.tile(np.eye(2) * 0.01, (6, 1, 1)), mask=np.ones(6, bool),
                  est_pose_cov=np.eye(3) * 0.01)  # fmt: skip
    plot_nees(tmp_path / "b.png", RNG.uniform(1, 5, 50), (2.5, 3.5), 10, 0.4)
    # Victoria Park's picture: GPS, estimate, dead reckoning and trees in four colours
    plot_trajectories(tmp_path / "c.png", {"GPS": tr, "EKF": tr + 1, "dead reckoning": tr * 1.1},
                      landmarks={"trees": lm}, title="Victoria Park")  # fmt: skip
    assert len(figures) == 3
    for f in figures:
        check(f)
    cols = [c for _, c in _series(figures[2].axes[0], style=False)]
    assert len(set(cols)) == len(cols) == 4  # Victoria Park: four series, four colours


def test_registration_and_posegraph_figures(tmp_path, figures):
    from jaxslam.plot.posegraph import plot_before_after
    from jaxslam.plot.registration import plot_overlay, plot_trajectory

    tgt = RNG.uniform(-80, 80, (3000, 3))
    plot_overlay(
        tgt, tgt + [0.4, 0.2, 0.0], tgt + [0.01, 0.0, 0.0], tmp_path / "o.png", title="ICP"
    )
    ref = np.cumsum(RNG.normal(size=(40, 2)), 0)
    plot_trajectory(
        ref + RNG.normal(0, 0.1, ref.shape), tmp_path / "t.png", ref, title="freiburg-079"
    )
    before = np.column_stack([np.cumsum(RNG.normal(size=(60, 2)), 0), np.zeros(60)])
    plot_before_after(
        before, before * 0.9, np.arange(59), np.arange(1, 60), path=tmp_path / "p.png", title="pgo"
    )
    o, t, p = figures
    for f in figures:
        check(f)
    # the overlay's zoom row shows a window scaled to the 0.45 m correction, not the 160 m scene
    zoom = o.axes[2]
    assert np.diff(zoom.get_xlim())[0] < 20.0 < np.diff(o.axes[0].get_xlim())[0]
    # before / after share their limits, and the optimised panel shows the initial one too
    assert p.axes[0].get_xlim() == p.axes[1].get_xlim()
    assert {lab for lab, _ in _series(p.axes[1])} == {"initial", "optimised"}
    assert "moved by up to" in p.axes[1].get_title()
    assert "ATE" in t.axes[0].get_title()  # the odometry picture names its error


def test_place_tracking_lidar_and_sim_figures(tmp_path, figures):
    import matplotlib.pyplot as plt

    from jaxslam.io.mapserver import FREE, OCCUPIED, OccupancyMap
    from jaxslam.plot.lidar import plot_scans, plot_world
    from jaxslam.plot.place import plot_descriptor, plot_loops, plot_pr, plot_roc, save
    from jaxslam.plot.sim import plot_grid_world
    from jaxslam.plot.tracking import plot_metrics, plot_tracks

    xy = np.cumsum(RNG.normal(size=(100, 2)), 0)
    fig = plot_loops(
        xy, np.arange(50, 60), np.arange(0, 10), np.ones(10, bool), correct=np.arange(10) % 3 > 0
    )
    save(fig, tmp_path / "loops.png")
    r = np.linspace(0, 1, 20)
    fig, (a, b) = plt.subplots(1, 2)
    plot_pr({"scancontext": (1 - r, r, 0.5), "adaboost": (1 - r**2, r, 0.6)}, ax=a)
    plot_roc({"scancontext": (r, np.sqrt(r), 0.1), "adaboost": (r, r**0.3, 0.2)}, ax=b)
    save(fig, tmp_path / "pr.png")
    desc = RNG.uniform(size=(20, 60))
    fig = plot_descriptor(desc, title="scan 5")
    (img,) = fig.axes[0].images
    np.testing.assert_array_equal(img.get_array(), desc)  # rings down the rows, sectors across
    assert fig.axes[0].get_xlabel() == "sector" and fig.axes[0].get_ylabel() == "ring"
    save(fig, tmp_path / "desc.png")
    T = 10
    Z = RNG.normal(size=(T, 5, 2))
    truth = RNG.normal(size=(T, 2, 2))
    plot_tracks(tmp_path / "tr.png", Z, np.ones((T, 5), bool), truth, np.ones((T, 2), bool), truth + 0.1,
                np.ones((T, 2), bool), title="tracks")  # fmt: skip
    plot_metrics(tmp_path / "m.png", {"GM-PHD": (RNG.uniform(size=T), RNG.uniform(size=T)),
                                      "ET-GM-PHD": (RNG.uniform(size=T), RNG.uniform(size=T))},
                 n_true=np.full(T, 2), title="OSPA")  # fmt: skip
    a = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    arrays = {"angle_rad": np.tile(a, (3, 1)), "range_m": np.full((3, 360), 2.0),
              "quality": np.full((3, 360), 47), "count": np.array([360, 360, 360])}  # fmt: skip
    plot_scans(
        arrays,
        tmp_path / "s.png",
        title="jaxslam lidar record: 3 revolutions from /dev/pts/7, express mode, 5.5 Hz",
    )
    plot_world(
        np.array([[[0, 0], [4, 0]], [[4, 0], [4, 3]]], float),
        (1.0, 1.0, 0.0),
        arrays,
        tmp_path / "w.png",
    )
    d = np.full((40, 60), FREE, np.int8)
    d[[0, -1], :] = OCCUPIED
    plot_grid_world(OccupancyMap(d, 0.1, (0.0, 0.0, 0.0)), tmp_path / "g.png", route=np.array([[1.0, 1.0], [3.0, 2.0]]),
                    trajectory=np.array([[0.5, 0.5], [2.0, 1.5]]), start=(0.5, 0.5, 0.0))  # fmt: skip
    assert len(figures) == 8
    for f in figures:
        check(f)
    loops = figures[0].axes[0]
    assert {lab.split(" (")[0] for lab, _ in _series(loops)} == {
        "trajectory",
        "true loops",
        "false loops",
    }
    # the long record title is wrapped onto lines short enough for its axes
    title = figures[5].axes[0].get_title()
    assert "\n" in title and max(len(x) for x in title.split("\n")) <= 60
