"""firmware_host/unit/health.py: the memory and descriptor readings the soak and bench report."""
from __future__ import annotations

import numpy as np
import pytest

from firmware_host.unit.health import (PeakRss, count_fds, read_peak_rss_bytes, read_rss_bytes,
                                       read_rss_split_bytes, reset_peak_rss)


def test_rss_readings_from_a_status_file(tmp_path):
    status = tmp_path / "status"
    status.write_text("Name:\tpython\nVmRSS:\t  300000 kB\nRssAnon:\t  120000 kB\nRssFile:\t  179000 kB\n"
                      "RssShmem:\t    1000 kB\n")
    assert read_rss_bytes(status) == 300000 * 1024
    assert read_rss_split_bytes(status) == {"anon": 120000 * 1024, "file": 179000 * 1024}
    status.write_text("Name:\tpython\nVmRSS:\t 1 kB\n")          # an old kernel: no split
    assert read_rss_split_bytes(status) is None
    assert read_rss_split_bytes(tmp_path / "missing") is None and read_rss_bytes(tmp_path / "missing") is None


def test_this_process_has_memory_and_descriptors():
    split = read_rss_split_bytes()
    assert split is not None and split["anon"] > 0 and split["file"] > 0
    assert count_fds() >= 3


def test_peak_readings_from_a_status_file(tmp_path):
    status = tmp_path / "status"
    status.write_text("Name:\tpython\nVmHWM:\t  410000 kB\nVmRSS:\t  300000 kB\n")
    assert read_peak_rss_bytes(status) == 410000 * 1024
    assert read_peak_rss_bytes(tmp_path / "missing") is None
    assert reset_peak_rss(tmp_path / "no" / "clear_refs") is False


def test_a_part_of_the_run_has_its_own_peak_and_the_process_keeps_the_larger():
    """Peaks of two parts: one that held 200 MB for a moment, one that held nothing. The second
    part's peak is its own, not the first's; the process's peak keeps the first."""
    peak = PeakRss()
    peak.start()
    if not peak.resets:
        pytest.skip("this kernel does not let a process reset its RSS high-water mark")
    big = np.ones(200 * 2 ** 20 // 8)
    first = peak.read()
    del big
    peak.start()
    second = peak.read()
    rss = read_rss_bytes()
    assert first - second > 150 * 2 ** 20
    assert second < rss + 20 * 2 ** 20
    assert peak.process_bytes() >= first
