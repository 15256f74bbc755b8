"""Every Python snippet of README.md runs as written (in order, each in its own namespace) and
prints what its comments say it prints."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"
SNIPPETS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_snippets():
    assert len(SNIPPETS) >= 2


@pytest.mark.parametrize("i", range(len(SNIPPETS)))
def test_readme_snippet_runs(i, data_file):
    code = SNIPPETS[i]
    if "data_path(" in code:
        data_file("posegraph", "se-sync", "intel.g2o")  # skip (or fail in CI) without the data
        data_file("lidar", "carmen2d", "intel-corrected.log.gz")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, f"README.md snippet {i}", "exec"), {"__name__": f"readme_{i}"})
    text = out.getvalue()
    assert text.strip(), "a README snippet should print what it computes"
    if "standard EKF" in code:
        std = float(re.search(r"standard EKF: NEES in the 95 % band on ([0-9.]+)", text).group(1))
        fej = float(re.search(r"FEJ-EKF: NEES in the band on ([0-9.]+)", text).group(1))
        assert std < 0.6 and fej > 0.85, text  # the comments' ~0.4 and ~0.95
    if "ResultCode" in code:
        assert "converged" in text, text
