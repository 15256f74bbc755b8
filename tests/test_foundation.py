"""The package skeleton: data helper, errors, CLI discovery."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import jaxslam
from jaxslam import data as jdata
from jaxslam.errors import DataFormatError, DataNotFoundError


def test_data_root_env(tmp_path, monkeypatch):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "f.txt").write_text("x")
    monkeypatch.setenv("JAXSLAM_DATA", str(tmp_path))
    assert jdata.data_root() == tmp_path.resolve()
    assert jdata.data_path("a", "f.txt").read_text() == "x"
    assert jdata.data_available("a", "f.txt")
    assert not jdata.data_available("a", "missing.txt")
    with pytest.raises(DataNotFoundError, match="missing.txt"):
        jdata.data_path("a", "missing.txt")


def test_data_root_missing(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXSLAM_DATA", str(tmp_path / "nope"))
    with pytest.raises(DataNotFoundError, match="JAXSLAM_DATA"):
        jdata.data_root()


def test_require_data_flag(monkeypatch):
    monkeypatch.setenv("JAXSLAM_REQUIRE_DATA", "1")
    assert jdata.require_data()
    monkeypatch.setenv("JAXSLAM_REQUIRE_DATA", "0")
    assert not jdata.require_data()


def test_data_format_error_names_file_and_line():
    e = DataFormatError("/x/y.dat", 12, "expected 4 columns, found 3")
    assert str(e) == "/x/y.dat:12: expected 4 columns, found 3"
    assert e.path == "/x/y.dat" and e.line == 12
    assert isinstance(e, ValueError)


def test_lazy_subpackages():
    # a fresh interpreter: `import jaxslam` loads no subpackage (nor jax); attribute access loads one
    code = (
        "import sys, jaxslam\n"
        "before = sorted(m for m in sys.modules if m.startswith('jaxslam.'))\n"
        "jax_before = 'jax' in sys.modules\n"
        "g = jaxslam.geometry\n"
        "print(before, jax_before, g is sys.modules['jaxslam.geometry'], 'jaxslam.ekf' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["[]", "False", "True", "False"], out.stdout
    # the attribute is the real function: wrap to [-pi, pi) equals the NumPy reference
    import numpy as np

    a = np.linspace(-20.0, 20.0, 2001)
    ref = (a + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(np.asarray(jaxslam.geometry.wrap_angle(a)), ref, atol=1e-12)
    with pytest.raises(AttributeError):
        jaxslam.does_not_exist  # noqa: B018


def test_import_does_not_enable_x64():
    code = "import jaxslam, jaxslam.ekf, jax; print(jax.config.jax_enable_x64)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_cli_help_lists_subcommands():
    out = subprocess.run(
        [sys.executable, "-m", "jaxslam.cli.main", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    for cmd in ("demo", "ekf"):
        assert cmd in out.stdout


def test_summary_jsonable(tmp_path, monkeypatch):
    import numpy as np

    from jaxslam.cli import _common
    from jaxslam.cli._common import write_summary

    monkeypatch.setattr(_common, "_started", None)  # outside a command (main() sets the clock)

    p = write_summary(tmp_path, {"a": np.float32(1.5), "b": np.arange(3), "c": float("nan")},
                      outputs=["x.png", ("y.npz", "checkpoint")])  # fmt: skip
    got = json.loads(p.read_text())
    peak = got.pop("peak_rss_mb")  # every summary says how much memory the run took
    assert isinstance(peak, float) and peak > 10
    # the keys every command's summary has (outside a command: no name, no options, no clock)
    common = {k: got.pop(k) for k in ("command", "version", "inputs", "outputs", "time_s")}
    assert common == {
        "command": None,
        "version": jaxslam.__version__,
        "inputs": {},
        "time_s": None,
        "outputs": [{"path": "x.png", "kind": "picture"}, {"path": "y.npz", "kind": "checkpoint"}],
    }
    assert got == {"a": 1.5, "b": [0, 1, 2], "c": None}
