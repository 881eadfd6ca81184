"""The bus: store first, per-link delivery in order, resend after a link returns, duplicates only
for deliveries in doubt, and no link failure ever reaching the daemon."""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest

from comms.bus import Bus
from comms.link import Link
from comms.outbox import Outbox


def ev(seq: int) -> dict[str, Any]:
    return {"schema": "towerwatch.alarm/1", "seq": seq, "level": "ALARM"}


class FakeLink(Link):
    def __init__(self, name: str = "fake"):
        self.name = name
        self.up = True
        self.raises = False
        self.epoch = 0
        self.sent: list[tuple[str, Any, Any]] = []
        self.stopped = 0
        self.started_with: Any = "never"

    def connected(self) -> bool:
        return self.up

    def publish(self, topic, payload, attachment=None) -> bool:
        if self.raises:
            raise RuntimeError("boom")
        if not self.up:
            return False
        self.sent.append((topic, payload, attachment))
        return True

    def start(self, services) -> None:
        self.started_with = services

    def stop(self) -> None:
        self.stopped += 1

    def seqs(self, topic: str = "alarm") -> list[int]:
        return [p["seq"] for t, p, _ in self.sent if t == topic]


@pytest.fixture
def outbox(tmp_path: Path):
    o = Outbox(tmp_path / "outbox.db")
    yield o
    o.close()


def make_bus(outbox: Outbox, *links: Link, **kw: Any) -> Bus:
    kw.setdefault("tick_s", None)
    return Bus(list(links), outbox, **kw)


def test_reliable_is_stored_then_sent_and_marked(outbox: Outbox):
    a, b = FakeLink("a"), FakeLink("b")
    bus = make_bus(outbox, a, b)
    assert bus.publish("alarm", ev(1))
    assert a.seqs() == b.seqs() == [1]
    assert outbox.since(0) == [ev(1)]
    assert outbox.pending("a", 10) == outbox.pending("b", 10) == []
    att = a.sent[0][2]
    assert att["seq"] == 1 and att["resent"] is False and att["stream"] == outbox.stream_id


def test_link_down_gets_what_it_missed_in_order_once(outbox: Outbox):
    a, b = FakeLink("a"), FakeLink("b")
    bus = make_bus(outbox, a, b)
    bus.publish("alarm", ev(1))
    b.up = False
    for s in range(2, 8):
        assert bus.publish("alarm", ev(s)) is False
    assert a.seqs() == list(range(1, 8)) and b.seqs() == [1]
    assert bus.status()["links"]["b"] == {"connected": False, "pending": 6}
    b.up = True
    assert bus.flush_pending() == 6
    assert bus.flush_pending() == 0
    assert b.seqs() == list(range(1, 8)), "in order, once each"
    assert a.seqs() == list(range(1, 8)), "the other link got nothing twice"


def test_backlog_goes_before_a_new_event(outbox: Outbox):
    a = FakeLink("a")
    bus = make_bus(outbox, a, batch=3)
    a.up = False
    for s in range(1, 11):
        bus.publish("alarm", ev(s))
    a.up = True
    bus.publish("alarm", ev(11))              # no flush in between: order still holds
    assert a.seqs() == list(range(1, 12))


def test_link_that_refuses_midway_keeps_the_rest(outbox: Outbox):
    a = FakeLink("a")
    bus = make_bus(outbox, a)
    a.up = False
    for s in range(1, 6):
        bus.publish("alarm", ev(s))
    a.up = True
    real = a.publish
    calls = {"n": 0}

    def flaky(topic, payload, attachment=None):
        calls["n"] += 1
        return calls["n"] <= 2 and real(topic, payload, attachment)
    a.publish = flaky                          # type: ignore[method-assign]
    bus.flush_pending()
    assert a.seqs() == [1, 2]
    a.publish = real                           # type: ignore[method-assign]
    bus.flush_pending()
    assert a.seqs() == [1, 2, 3, 4, 5]


def test_a_raising_link_never_reaches_the_caller(outbox: Outbox):
    bad, good = FakeLink("bad"), FakeLink("good")
    bad.raises = True
    bus = make_bus(outbox, bad, good)
    assert bus.publish("alarm", ev(1)) is False
    assert bus.publish("state", {"x": 1}) is False
    assert good.seqs() == [1]
    bad.raises = False
    bus.flush_pending()
    assert bad.seqs() == [1]


def test_best_effort_topics_are_not_stored(outbox: Outbox):
    a = FakeLink("a")
    bus = make_bus(outbox, a)
    bus.publish("state", {"fps": 15})
    bus.publish("snapshot/3", b"\xff\xd8jpeg", {"seq": 3})
    a.up = False
    bus.publish("objects", {"tracks": []})
    a.up = True
    bus.flush_pending()
    assert [t for t, _, _ in a.sent] == ["state", "snapshot/3"]
    assert outbox.count() == 0


def test_storage_failure_still_sends_live_and_keeps_in_memory(outbox: Outbox):
    a = FakeLink("a")
    bus = make_bus(outbox, a)
    outbox._conn.close()                       # every storage call now fails
    assert bus.publish("alarm", ev(1))
    assert a.seqs() == [1] and outbox.storage_ok is False
    a.up = False
    bus.publish("alarm", ev(2))
    a.up = True
    bus.flush_pending()
    assert a.seqs() == [1, 2], "unstored events still reach a link that comes back"
    assert a.sent[1][2]["seq"] == 2 and a.sent[1][2]["stream"] == outbox.stream_id


def test_transport_drop_resends_recent_deliveries(outbox: Outbox):
    a = FakeLink("a")
    bus = make_bus(outbox, a, resend_window_s=30)
    for s in range(1, 4):
        bus.publish("alarm", ev(s))
    a.epoch += 1                               # the transport dropped: those 3 are in doubt
    bus.publish("alarm", ev(4))
    assert a.seqs() == [1, 2, 3, 1, 2, 3, 4]
    assert [att["resent"] for _, _, att in a.sent] == [False] * 3 + [True] * 3 + [False]
    bus.flush_pending()
    assert len(a.sent) == 7


def test_old_deliveries_are_not_in_doubt(outbox: Outbox):
    a = FakeLink("a")
    bus = make_bus(outbox, a, resend_window_s=0.05)
    bus.publish("alarm", ev(1))
    time.sleep(0.1)
    a.epoch += 1
    bus.flush_pending()
    assert a.seqs() == [1]


def test_crash_restart_resends_last_window_clean_stop_does_not(tmp_path: Path):
    path = tmp_path / "o.db"
    o = Outbox(path)
    a = FakeLink("a")
    bus = make_bus(o, a)
    for s in range(1, 4):
        bus.publish("alarm", ev(s))
    a.up = False
    bus.publish("alarm", ev(4))
    o.close()                                  # killed: no stop()

    o = Outbox(path)
    a2 = FakeLink("a")
    bus = make_bus(o, a2)
    bus.flush_pending()
    assert a2.seqs() == [1, 2, 3, 4], "in doubt after a crash: resent, then the pending one"
    assert [att["resent"] for _, _, att in a2.sent] == [True, True, True, False]
    bus.stop()
    o.close()

    o = Outbox(path)
    a3 = FakeLink("a")
    bus = make_bus(o, a3)
    bus.flush_pending()
    assert a3.sent == [], "after a clean stop nothing is in doubt"
    o.close()


def test_start_stop_and_bounded_stop(outbox: Outbox):
    class Hanging(FakeLink):
        def stop(self) -> None:
            time.sleep(30)

    a, h = FakeLink("a"), Hanging("h")
    bus = make_bus(outbox, a, h, stop_timeout_s=0.3)
    bus.start("services")                      # type: ignore[arg-type]
    assert a.started_with == "services"
    t0 = time.monotonic()
    bus.stop()
    bus.stop()
    assert time.monotonic() - t0 < 2.0
    assert a.stopped == 1


def test_ticker_flushes_and_publishes_state(outbox: Outbox):
    a = FakeLink("a")
    bus = make_bus(outbox, a, tick_s=0.1, state_source=lambda: {"fps": 15.0})
    a.up = False
    bus.publish("alarm", ev(1))
    bus.start(None)
    try:
        a.up = True
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and not (
                a.seqs() and len([t for t, _, _ in a.sent if t == "state"]) >= 3):
            time.sleep(0.02)
    finally:
        bus.stop()
    states = [p for t, p, _ in a.sent if t == "state"]
    assert a.seqs() == [1] and len(states) >= 3
    assert states[-1]["schema"] == "towerwatch.state/1" and states[-1]["fps"] == 15.0
    assert states[-1]["comms"]["storage_ok"] is True and "a" in states[-1]["comms"]["links"]


def test_concurrent_publish_and_flush_keep_order_once(outbox: Outbox):
    a = FakeLink("a")
    bus = make_bus(outbox, a)
    stop = threading.Event()

    def flusher() -> None:
        while not stop.is_set():
            bus.flush_pending()
            time.sleep(0.001)

    t = threading.Thread(target=flusher)
    t.start()
    try:
        for s in range(1, 301):
            if s % 50 == 0:
                a.up = not a.up
            bus.publish("alarm", ev(s))
        a.up = True
        bus.flush_pending()
    finally:
        stop.set()
        t.join(10)
    assert a.seqs() == list(range(1, 301))


def test_duplicate_link_names_refused(outbox: Outbox):
    with pytest.raises(ValueError):
        Bus([FakeLink("a"), FakeLink("a")], outbox)
