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


# Notebooks executed only with `-m slow` (each over a minute of compilation on the 2-core CI
# machine): what they run is checked by faster tests, and their code by the static check below.
# robot: run_robot_demo with the same seed and checks as tests/pipelines/test_robot.py's demo;
# tracking: GM-PHD / ET-GM-PHD runs and the variable-pD laser scenario, as tests/tracking;
# ekf_slam: run, Monte Carlo NEES and tune_noise, as tests/pipelines/test_ekf_monte_carlo.py;
# pose_graph: Intel and other g2o files against GTSAM, as tests/posegraph/test_solver.py;
# loop_closure: Scan Context retrieval and PR curves on Intel, the AdaBoost classifiers (3D
# features, ACES -> Intel) and detection at 0 % false alarm, as tests/place (the figures as
# tests/plot/test_figures.py);
# slam_2d: the raw Intel prefix on the relations with and without loops, the map round trip and
# ACES with simulated odometry, as tests/pipelines/test_slam.py and tests/io/test_mapserver.py;
# pcrnet: the procedural pairs, Chamfer / Sinkhorn losses and a short training run, as
# tests/registration/test_pcrnet.py. The icp notebook still executes in the default run.
SLOW_NOTEBOOKS = {
    "robot",
    "tracking",
    "ekf_slam",
    "pose_graph",
    "loop_closure",
    "slam_2d",
    "pcrnet",
}


def _notebook_class(path: Path) -> type:
    def test_notebook_executes(self, tmp_path, data_file, monkeypatch):
        _execute(path, tmp_path, data_file, monkeypatch)

    if path.stem in SLOW_NOTEBOOKS:
        test_notebook_executes = pytest.mark.slow(test_notebook_executes)
    return type(f"TestNotebook_{path.stem}", (), {"test_notebook_executes": test_notebook_executes})


for _path in NOTEBOOKS:
    globals()[f"TestNotebook_{_path.stem}"] = _notebook_class(_path)


def test_every_notebook_is_collected():
    assert len(NOTEBOOKS) >= 6


def _code_cells(path: Path) -> list[str]:
    import json

    cells = json.loads(path.read_text())["cells"]
    return ["".join(c["source"]) for c in cells if c["cell_type"] == "code"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_code_parses_and_its_jaxslam_names_exist(path):
    """Every code cell is valid Python (IPython magics aside) and every name a cell imports from
    ``jaxslam`` exists: a renamed or removed API fails here in a second, before the notebook runs."""
    import ast
    import importlib
    import importlib.util

    imported = 0
    for src in _code_cells(path):
        lines = [ln for ln in src.splitlines() if not ln.lstrip().startswith(("%", "!"))]
        tree = ast.parse("\n".join(lines))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("jaxslam"):
                mod = importlib.import_module(node.module)
                for a in node.names:
                    assert hasattr(mod, a.name) or importlib.util.find_spec(
                        f"{node.module}.{a.name}"
                    ), f"{path.name}: {node.module}.{a.name}"
                    imported += 1
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("jaxslam"):
                        importlib.import_module(a.name)
                        imported += 1
    assert imported > 0, f"{path.name} imports nothing from jaxslam"
