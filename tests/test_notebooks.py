"""Each notebook in notebooks/ executes from top to bottom without error (nbclient).

The notebooks are split over two test classes so that a parallel run (`pytest -n 2 --dist
loadscope`, as `.ci/run`) executes the two halves on different workers.
"""

from __future__ import annotations

from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))


def _execute(path: Path, tmp_path: Path, data_file) -> None:
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    data_file()  # the notebooks that read shared data find it through $JAXSLAM_DATA or ../shared/data
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    assert any(c.get("outputs") for c in nb.cells if c.cell_type == "code")


def test_every_notebook_is_collected():
    assert len(NOTEBOOKS[0::2]) + len(NOTEBOOKS[1::2]) == len(NOTEBOOKS) >= 6


class TestNotebooksEven:
    @pytest.mark.parametrize("path", NOTEBOOKS[0::2], ids=[p.stem for p in NOTEBOOKS[0::2]])
    def test_notebook_executes(self, path, tmp_path, data_file):
        _execute(path, tmp_path, data_file)


class TestNotebooksOdd:
    @pytest.mark.parametrize("path", NOTEBOOKS[1::2], ids=[p.stem for p in NOTEBOOKS[1::2]])
    def test_notebook_executes(self, path, tmp_path, data_file):
        _execute(path, tmp_path, data_file)
