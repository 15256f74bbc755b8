"""Each notebook in notebooks/ executes from top to bottom without error (nbclient).

Each notebook has a test class of its own, so that a parallel run (`pytest -n 2 --dist loadscope`,
as `.ci/run`) hands them to the workers one by one as they free up (with two fixed halves, the
four longest notebooks ended up in one half, on one worker).

The kernel inherits ``JAXSLAM_QUICK=1``: each notebook's first code cell reads it and picks smaller
sizes (fewer Monte Carlo runs, shorter runs); every cell still runs. It also inherits an XLA flag
that compiles with LLVM optimisation level 1 instead of the default: these notebooks spend most of
their time compiling, and level 1 compiles markedly faster with about the same run time. Results
can differ at rounding level (a borderline pose-graph solve stopped on another code in a unit
test), so the unit tests run at the default level; the notebooks' checks hold at both.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))


QUICK_XLA_FLAG = "--xla_backend_optimization_level=1"


def _execute(path: Path, tmp_path: Path, data_file, monkeypatch) -> None:
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("JAXSLAM_QUICK", "1")  # the kernel started below inherits the environment
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        monkeypatch.setenv("XLA_FLAGS", f"{flags} {QUICK_XLA_FLAG}".strip())
    data_file()  # the notebooks that read shared data find it through $JAXSLAM_DATA or ../shared/data
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    errors = [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.get("output_type") == "error"
    ]
    assert not errors
    assert any(c.get("outputs") for c in nb.cells if c.cell_type == "code")


def _notebook_class(path: Path) -> type:
    def test_notebook_executes(self, tmp_path, data_file, monkeypatch):
        _execute(path, tmp_path, data_file, monkeypatch)

    return type(f"TestNotebook_{path.stem}", (), {"test_notebook_executes": test_notebook_executes})


for _path in NOTEBOOKS:
    globals()[f"TestNotebook_{_path.stem}"] = _notebook_class(_path)


def test_every_notebook_is_collected():
    assert len(NOTEBOOKS) >= 6
