"""CLI helpers: the Ctrl-C handler and the peak-memory figure every summary.json carries."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from jaxslam.cli._common import StopOnInterrupt, peak_rss_mb


def test_first_ctrl_c_requests_a_stop_the_second_aborts():
    before = signal.getsignal(signal.SIGINT)
    with StopOnInterrupt() as stop:
        assert not stop()
        signal.raise_signal(signal.SIGINT)
        assert stop()  # the run goes on to its step boundary
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def test_peak_rss_matches_the_kernel_high_water_mark():
    block = bytearray(64 * 1024 * 1024)  # touch 64 MiB so that the peak moves
    block[::4096] = b"x" * len(block[::4096])
    hwm = (
        next(
            int(line.split()[1])
            for line in Path("/proc/self/status").read_text().splitlines()
            if line.startswith("VmHWM:")
        )
        / 1024
    )
    assert peak_rss_mb() == pytest.approx(hwm, rel=0.05)
    assert peak_rss_mb() >= 64
    del block
