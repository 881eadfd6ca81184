"""firmware_host/unit/health.py: the memory and descriptor readings the soak and bench report."""
from __future__ import annotations

from firmware_host.unit.health import count_fds, read_rss_bytes, read_rss_split_bytes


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
