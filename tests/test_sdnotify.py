"""sd_notify against a fake NOTIFY_SOCKET: READY/STATUS/STOPPING datagrams, abstract namespace,
and the watchdog — kicks arrive while the processing loop runs, none once it hangs."""
from __future__ import annotations

import os
import socket
import tempfile
import threading
import time
from pathlib import Path

import pytest

from firmware_host.unit import sdnotify
from firmware_host.unit.sdnotify import Watchdog, notify, watchdog_interval


@pytest.fixture
def notify_socket(tmp_path):
    """A bound datagram socket playing systemd; yields (sock, env)."""
    path = tmp_path / "notify.sock"
    if len(str(path)) > 100:                       # AF_UNIX path limit is 108 bytes
        path = Path(tempfile.mkdtemp(prefix="sdn")) / "n.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(1.0)
    env = {"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "200000", "WATCHDOG_PID": str(os.getpid())}
    yield sock, env
    sock.close()


def received(sock: socket.socket, duration: float) -> list[bytes]:
    out = []
    deadline = time.monotonic() + duration
    while (left := deadline - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            out.append(sock.recv(4096))
        except socket.timeout:
            break
    return out


def test_ready_status_stopping_arrive_as_single_datagrams(notify_socket):
    sock, env = notify_socket
    assert sdnotify.ready("fps 15.0\nstate OK", environ=env)
    assert sdnotify.status("CAMERA_LOST", environ=env)
    assert sdnotify.stopping(environ=env)
    assert sdnotify.extend_timeout(30, environ=env)
    assert received(sock, 0.3) == [b"READY=1\nSTATUS=fps 15.0 state OK", b"STATUS=CAMERA_LOST",
                                   b"STOPPING=1", b"EXTEND_TIMEOUT_USEC=30000000"]


def test_abstract_namespace_socket():
    name = f"towerwatch-test-{os.getpid()}-{time.monotonic_ns()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        assert notify("WATCHDOG=1", environ={"NOTIFY_SOCKET": "@" + name})
        sock.settimeout(1.0)
        assert sock.recv(100) == b"WATCHDOG=1"


def test_no_socket_is_a_noop_and_a_dead_socket_never_raises(tmp_path):
    assert notify("READY=1", environ={}) is False
    assert notify("READY=1", environ={"NOTIFY_SOCKET": "vsock:2:1234"}) is False
    assert notify("READY=1", environ={"NOTIFY_SOCKET": str(tmp_path / "gone.sock")}) is False
    with pytest.raises(ValueError):
        notify("STATUS=two\nlines=bad", environ={"NOTIFY_SOCKET": "/x"})


def test_watchdog_interval_from_environment():
    me = str(os.getpid())
    assert watchdog_interval({"WATCHDOG_USEC": "30000000", "WATCHDOG_PID": me}) == 15.0
    assert watchdog_interval({"WATCHDOG_USEC": "30000000"}) == 15.0
    assert watchdog_interval({"WATCHDOG_USEC": "30000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "junk"}) is None
    assert Watchdog(environ={}).enabled is False and Watchdog(environ={}).kick() is False


def test_kick_is_rate_limited_to_half_the_timeout():
    now = [100.0]
    sent: list[str] = []
    wd = Watchdog(environ={"WATCHDOG_USEC": "10000000"}, clock=lambda: now[0],
                  send=lambda *s: sent.extend(s) or True)
    assert wd.interval == 5.0
    results = []
    for _ in range(30):                     # 30 frames at 2 fps = 15 s
        results.append(wd.kick())
        now[0] += 0.5
    assert sent == ["WATCHDOG=1"] * 3 and results.count(True) == 3 and wd.sent == 3


def test_watchdog_pings_only_while_the_processing_loop_runs(notify_socket):
    """Must-show: kicks arrive while the loop runs; none once it hangs (a stuck model call),
    so systemd's WatchdogSec would fire; they resume if the loop gets going again."""
    sock, env = notify_socket
    threads_before = threading.active_count()
    wd = Watchdog(environ=env)                                  # interval 0.1 s
    assert wd.interval == pytest.approx(0.1)
    assert threading.active_count() == threads_before          # no timer thread of its own
    stuck = threading.Event()
    release = threading.Event()
    stop = threading.Event()

    def processing_loop():
        while not stop.is_set():
            time.sleep(1 / 30)                                  # "perception" on one frame
            if stuck.is_set():
                release.wait()                                  # the hang
            wd.kick()

    loop = threading.Thread(target=processing_loop, daemon=True)
    loop.start()
    try:
        running = received(sock, 0.6)
        assert 4 <= len(running) <= 8 and set(running) == {b"WATCHDOG=1"}
        stuck.set()
        received(sock, 0.1)                                     # one in flight may still land
        hung = received(sock, 0.6)                               # 3x WatchdogSec
        assert hung == []
        stuck.clear()
        release.set()
        resumed = received(sock, 0.4)
        assert len(resumed) >= 2
    finally:
        stop.set()
        release.set()
        loop.join(2)


# -- health figures (what STATUS=, Zenoh `state` and Modbus show) ----------------------------

def test_health_snapshot_stages_fps_latency_and_process_figures(tmp_path):
    import json

    from firmware_host.unit.health import Health, percentile, status_line

    assert percentile([], 50) is None
    assert percentile([1.0, 2.0, 3.0, 4.0], 50) == 2.5
    assert percentile([float(i) for i in range(11)], 90) == pytest.approx(9.0)

    thermal = tmp_path / "thermal"
    for i, (kind, milli) in enumerate([("acpitz", "71000"), ("x86_pkg_temp", "54500")]):
        (thermal / f"thermal_zone{i}").mkdir(parents=True)
        (thermal / f"thermal_zone{i}" / "type").write_text(kind + "\n")
        (thermal / f"thermal_zone{i}" / "temp").write_text(milli + "\n")
    now = [0.0]
    h = Health(window=50, fps_window_s=2.0, clock=lambda: now[0], thermal_root=thermal)
    for i in range(100):                         # 10 s at 10 fps
        h.stage("detect", 0.010 + 0.001 * (i % 10))
        h.latency(0.080 if i % 10 else 0.300)
        h.frame()
        now[0] += 0.1
    with h.timed("publish"):
        pass
    h.gauge("camera_temp_c", 47.5)
    h.gauge("bad", float("nan"))
    h.counter("drops", 3)
    snap = h.snapshot()
    json.dumps(snap, allow_nan=False)
    assert snap["frames"] == 100 and snap["fps"] == pytest.approx(10.0, rel=0.02)
    assert snap["stages"]["detect"]["n"] == 50
    assert snap["stages"]["detect"]["median_ms"] == pytest.approx(14.5)
    assert snap["stages"]["detect"]["p90_ms"] == pytest.approx(18.1)
    assert snap["stages"]["publish"]["n"] == 1
    assert snap["latency_ms"]["p50"] == 80.0 and snap["latency_ms"]["max"] == 300.0
    assert snap["rss_mb"] > 5 and snap["open_fds"] > 2
    assert snap["cpu_temp_c"] == 54.5             # the package zone, not the hottest one
    assert snap["camera_temp_c"] == 47.5 and snap["bad"] is None and snap["drops"] == 3
    now[0] += 5.0
    assert h.fps() == 0.0                         # no frame in the window: the loop stalled
    line = status_line(snap, ["CAMERA_LOST"])
    assert line.startswith("CAMERA_LOST fps 10.0 lat_p90 ") and "\n" not in line
    assert status_line({"fps": 0.0}).startswith("OK fps 0.0")
    assert Health(thermal_root=tmp_path / "none").snapshot()["cpu_temp_c"] is None
