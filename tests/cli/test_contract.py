"""The contract every ``jaxslam`` subcommand keeps, for every subcommand that ``build_parser()``
registers (a new one fails ``test_every_command_is_listed`` until it is added to ``COMMANDS``).

Each command runs once, in process, on its smallest input, into a folder that already holds
another command's summary.json: refused without ``--force`` (exit 2, ``ConfigError``, nothing
changed), then run with ``--force``. Its summary.json must carry ``command``, ``version``,
``inputs``, ``outputs`` (every file it wrote, each existing and non-empty, nothing else new in the
folder), ``time_s``, ``peak_rss_mb``; it must print one closing line naming what it wrote. A
failing invocation (a missing input file, or a bad option where a command reads no file) exits 2
with the named error and leaves no folder.

Commands whose smallest run compiles for long are run by the test that covers them anyway
(``COVERED_BY``), which checks the same contract with ``contract_problems`` on its output; here
they get the failing invocation and the refusal, which cost no compilation.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from jaxslam import __version__
from jaxslam.cli._common import closing_problems, contract_problems
from jaxslam.cli.main import build_parser, iter_commands, main

# name -> (argv before --out, a failing argv before --out, the named error it must print).
# "{x}" in an argument is replaced by the path of input x (see the `inputs` fixture).
COMMANDS = {
    "demo": (["demo", "--scans", "20", "--people", "0"], ["demo", "--people", "9"], "ConfigError"),
    "ekf": (["ekf", "--dataset", "sim", "--runs", "2", "--steps", "20"], ["ekf", "--steps", "0"], "ConfigError"),
    "icp": (["icp", "{cloud_a}", "{cloud_b}", "--voxel", "0.5"], ["icp", "{missing}", "{cloud_b}"],
            "DataFileNotFoundError"),
    "lidar calibrate": (["lidar", "calibrate", "{calibration}"], ["lidar", "calibrate", "{missing}"],
                        "DataFileNotFoundError"),
    "lidar emulate": (["lidar", "emulate", "--no-delay", "--seed", "3"],
                      ["lidar", "emulate", "--world", "{missing}"], "DataFileNotFoundError"),
    "lidar record": (["lidar", "record", "--port", "{port}", "--scans", "2"],
                     ["lidar", "record", "--port", "{missing}"], "RPLidarError"),
    "lidar replay": (["lidar", "replay", "{recording}"], ["lidar", "replay", "{missing}"],
                     "DataFileNotFoundError"),
    "loops": (["loops", "{carmen}", "--max-scans", "80", "--exclude-recent", "20"],
              ["loops", "{missing}"], "DataFileNotFoundError"),
    "odometry": (["odometry", "{carmen}", "--max-scans", "8", "--chunk", "8"], ["odometry", "{missing}"], "DataFileNotFoundError"),
    "pcrnet eval": (["pcrnet", "eval", "--checkpoint", "{checkpoint}", "--pairs", "4", "--points", "32"],
                    ["pcrnet", "eval", "--checkpoint", "{missing}"], "DataFileNotFoundError"),
    "pcrnet train": (["pcrnet", "train", "--width", "tiny", "--steps", "2", "--points", "32"],
                     ["pcrnet", "train", "--steps", "0"], "ConfigError"),
    "pgo": (["pgo", "{graph}"], ["pgo", "{missing}"], "DataFileNotFoundError"),
    "plan": (["plan", "{world}", "--start", "{start}", "--goal", "{goal}"],
             ["plan", "{missing}", "--start", "0", "0", "--goal", "1", "1"], "DataFileNotFoundError"),
    "sim world": (["sim", "world", "--seed", "2", "--width", "6", "--height", "5"],
                  ["sim", "world", "--seed", "2", "--resolution", "0"], "ConfigError"),
    "sim street": (["sim", "street", "--scans", "3", "--rings", "4", "--azimuths", "64"],
                   ["sim", "street", "--scans", "1"], "ConfigError"),
    "slam": (["slam", "{carmen}", "--max-scans", "60"], ["slam", "{missing}"], "DataFileNotFoundError"),
    "track": (["track", "--runs", "1"], ["track", "--runs", "0"], "ConfigError"),
}  # fmt: skip

# command -> the test that runs it fully and checks contract_problems on its folder
COVERED_BY = {
    "demo": "tests/pipelines/test_robot.py::test_demo_maps_drives_plans_and_tracks",
    "ekf": "tests/cli/test_ekf_cli.py::test_ekf_sim_writes_pictures_and_summary",
    "icp": "tests/registration/test_real_data.py::test_small_gicp_pair_cli_defaults",
    "pcrnet eval": "tests/registration/test_pcrnet.py::test_eval_cli_quick",
    "track": "tests/tracking/test_cli.py::test_track_vo_ma_runs_and_scores",
    "odometry": "tests/registration/test_odometry_cli.py::test_kitti_folder_odometry_and_times",
    "slam": "tests/pipelines/test_slam.py::test_slam_cli_ctrl_c_writes_every_output",
}


def test_every_command_is_listed():
    assert sorted(name for name, _ in iter_commands(build_parser())) == sorted(COMMANDS)
    root = Path(__file__).resolve().parents[2]
    for name, where in COVERED_BY.items():
        file, test = where.split("::")
        text = (root / file).read_text()
        assert f"def {test}(" in text and "contract_problems(" in text and f'"{name}"' in text, (
            where
        )


def _world(folder: Path):
    from jaxslam.io.mapserver import write_map
    from jaxslam.sim.gridworld import clearance_map, generate_world

    w = generate_world(2, width=6.0, height=5.0)
    write_map(folder / "world", w.data, w.resolution, w.origin)
    free = np.argwhere(clearance_map(w) > 0.5)  # (row, col) far from walls; one free component
    a, b = free[0], free[-1]
    xy = lambda rc: [f"{w.origin[0] + (rc[1] + 0.5) * w.resolution:.3f}",  # noqa: E731
                     f"{w.origin[1] + (rc[0] + 0.5) * w.resolution:.3f}"]  # fmt: skip
    return xy(a), xy(b)


def _cloud(rng, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A room corner (floor and two walls, 1500 points) as KITTI float32 records."""
    u = rng.uniform(0, 6, (3, 500, 2))
    pts = np.concatenate([np.c_[u[0], np.zeros(500)], np.c_[u[1][:, :1], np.zeros(500), u[1][:, 1:]],
                          np.c_[np.zeros(500), u[2]]])  # fmt: skip
    return np.c_[pts + np.asarray(shift), np.ones(len(pts))].astype(np.float32)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, data_file):
    d = tmp_path_factory.mktemp("inputs")
    rng = np.random.default_rng(0)
    start, goal = _world(d)
    _cloud(rng).tofile(d / "a.bin")
    _cloud(rng, (0.2, -0.1, 0.05)).tofile(d / "b.bin")
    (d / "graph.g2o").write_text(
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1.1 0.1 1.6\nVERTEX_SE2 2 0.9 1.2 3.0\nVERTEX_SE2 3 -0.1 0.9 -1.5\n"
        + "".join(f"EDGE_SE2 {i} {j} 1 0 1.5708 100 0 0 100 0 400\n" for i, j in ((0, 1), (1, 2), (2, 3), (3, 0)))
    )  # fmt: skip
    rows = [f"{a + 0.1:.4f},{700 + a:.1f},{a},{700 + a - 1:.1f}" for a in range(0, 40, 2)]
    (d / "calibration.csv").write_text(
        "sensor_angle_deg,sensor_distance_mm,reference_angle_deg,reference_distance_mm\n" + "\n".join(rows) + "\n"
    )  # fmt: skip
    ang = np.tile(np.linspace(0, 2 * np.pi, 360, endpoint=False), (2, 1))
    np.savez(d / "rec.npz", angle_rad=ang, range_m=np.full_like(ang, 2.0), quality=np.full(ang.shape, 40),
             count=np.array([360, 360]), dropped_packets=0, dropped_bytes=0)  # fmt: skip
    return {
        "cloud_a": d / "a.bin", "cloud_b": d / "b.bin", "graph": d / "graph.g2o",
        "calibration": d / "calibration.csv", "recording": d / "rec.npz", "world": d / "world.yaml",
        "start": start, "goal": goal, "missing": d / "no-such-file",
        "carmen": data_file("lidar", "carmen2d", "aces-corrected.log.gz"),
    }  # fmt: skip


@pytest.fixture(scope="module")
def port():
    from jaxslam.io.rplidar_emulator import RPLidarEmulator

    with RPLidarEmulator(seed=7, realtime=False) as emu:
        yield emu.port


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained tiny network's checkpoint (the eval's contract needs no trained weights)."""
    import jax

    from jaxslam.registration.learned import init_params, pcrnet_config, save_checkpoint

    model = pcrnet_config("tiny")
    path = tmp_path_factory.mktemp("ck") / "checkpoint.npz"
    return save_checkpoint(
        path, init_params(jax.random.PRNGKey(0), model), model, {"num_points": 32}
    )


def _argv(template, values) -> list[str]:
    argv = []
    for a in template:
        if a.startswith("{"):
            v = values[a[1:-1]]
            argv += v if isinstance(v, list) else [str(v)]
        else:
            argv.append(a)
    return argv


def _run_emulate(argv, monkeypatch) -> int:
    """``lidar emulate`` serves until SIGTERM: its handler is called once the port is open."""
    handlers = {}
    monkeypatch.setattr(signal, "signal", lambda sig, h: handlers.__setitem__(sig, h))

    def stop():
        deadline = time.monotonic() + 30
        while signal.SIGTERM not in handlers and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3)
        handlers[signal.SIGTERM](signal.SIGTERM, None)

    th = threading.Thread(target=stop, daemon=True)
    th.start()
    rc = main(argv)
    th.join(5)
    return rc


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_contract(name, inputs, tmp_path, capsys, monkeypatch, request):
    good, bad, error = COMMANDS[name]
    values = dict(inputs)
    if name == "lidar record":
        values["port"] = request.getfixturevalue("port")
    if name == "pcrnet eval":
        values["checkpoint"] = request.getfixturevalue("checkpoint")
        empty = tmp_path / "no-data"
        empty.mkdir()
        monkeypatch.setenv("JAXSLAM_DATA", str(empty))  # synthetic pairs only: no real clouds

    # a failing invocation: exit 2, the named error, no folder
    gone = tmp_path / "failed"
    assert main([*_argv(bad, values), "--out", str(gone)]) == 2
    assert error in capsys.readouterr().err
    assert not gone.exists()

    # another command's folder: refused without --force, untouched
    out = tmp_path / "out"
    out.mkdir()
    other = {"command": "some other command", "outputs": [{"path": "other.txt", "kind": "table"}]}
    (out / "summary.json").write_text(json.dumps(other))
    (out / "other.txt").write_text("x\n")
    argv = [*_argv(good, values), "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "ConfigError" in err and str(out) in err and "some other command" in err
    assert json.loads((out / "summary.json").read_text()) == other
    if name in COVERED_BY:
        return

    # with --force it runs and keeps the contract
    argv.append("--force")
    rc = _run_emulate(argv, monkeypatch) if name == "lidar emulate" else main(argv)
    assert rc == 0
    assert contract_problems(out, name, others=["other.txt"]) == []
    s = json.loads((out / "summary.json").read_text())
    assert s["version"] == __version__ and s["time_s"] > 0 and s["peak_rss_mb"] > 10
    assert "out" not in s["inputs"] and "force" not in s["inputs"]
    listed = [o["path"] for o in s["outputs"]]
    # and the independent view: exactly the listed files (and the two that were there) are present
    assert sorted(p.name for p in out.iterdir()) == sorted({*listed, "summary.json", "other.txt"})
    assert closing_problems(capsys.readouterr().out, out, name) == []

    # the same command may write into its own folder again (checked on the cheapest command)
    if name == "sim world":
        assert main(argv[:-1]) == 0


def test_help_shows_every_default_and_the_version(capsys):

    parser = build_parser()
    for name, p in iter_commands(parser):
        assert f"example:\n  jaxslam {name} " in p.format_help(), name
        fmt = p._get_formatter()
        for a in p._actions:
            if isinstance(a, type(parser._actions[0])):  # -h/--help
                continue
            assert a.help and a.help.strip(), f"{name} {a.option_strings or a.dest}: no help"
            shown = fmt._get_help_string(a) % {**vars(a), "prog": p.prog}
            if a.default is not None and a.nargs != 0 and not a.required:
                assert f"(default: {a.default})" in shown, (name, a.dest, shown)
        p.format_help()  # a stray '%' in a help string raises here
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"jaxslam {__version__}"


def test_a_missing_file_answers_before_jax_is_imported(tmp_path):
    """Every command's missing-input invocation, in one fresh interpreter: each exits 2 with
    DataFileNotFoundError and JAX is never imported (the answer takes well under a second)."""
    import subprocess
    import sys

    missing = str(tmp_path / "no-such-file")
    values = {"missing": missing, "cloud_b": missing, "port": missing}
    argvs = [_argv(bad, values) + ["--out", str(tmp_path / "o")]
             for _, bad, error in COMMANDS.values() if error == "DataFileNotFoundError"]  # fmt: skip
    code = (
        "import sys, json\nfrom jaxslam.cli.main import main\n"
        f"rcs = [main(a) for a in {argvs!r}]\n"
        "print(json.dumps({'rcs': rcs, 'jax': 'jax' in sys.modules}))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got == {"rcs": [2] * len(argvs), "jax": False}, r.stderr[-2000:]
    assert r.stderr.count("DataFileNotFoundError") == len(argvs) and not (tmp_path / "o").exists()
