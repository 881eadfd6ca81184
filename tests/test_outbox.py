"""The outbox: stored before sent, per-link delivery, history, retention, and storage failures
that never reach the caller."""
from __future__ import annotations

import logging
import sqlite3
import threading
import time
from pathlib import Path

import pytest

from comms.outbox import Outbox, kind_of


def ev(seq: int, pad: int = 0, kind: str = "alarm") -> dict:
    return {"schema": f"towerwatch.{kind}/1", "seq": seq, "time": 1.0 * seq, "level": "ALARM",
            "pad": "x" * pad}


@pytest.fixture
def box(tmp_path: Path):
    o = Outbox(tmp_path / "outbox.db")
    o.register_link("zenoh")
    o.register_link("modbus")
    yield o
    o.close()


def test_wal_and_full_sync(box: Outbox):
    assert box._conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert box._conn.execute("PRAGMA synchronous").fetchone()[0] == 2      # FULL
    box.add(ev(1))
    box.mark_delivered(1, "zenoh")                   # marks skip their own fsync ...
    assert box._conn.execute("PRAGMA synchronous").fetchone()[0] == 2      # ... and restore FULL


def test_add_pending_mark_since(box: Outbox):
    for s in range(1, 6):
        assert box.add(ev(s))
    assert [e["seq"] for e in box.pending("zenoh", 10)] == [1, 2, 3, 4, 5]
    box.mark_delivered(1, "zenoh")
    box.mark_delivered(2, "zenoh", kind="alarm")
    assert [e["seq"] for e in box.pending("zenoh", 10)] == [3, 4, 5]
    assert [e["seq"] for e in box.pending("modbus", 2)] == [1, 2], "tracked per link, oldest first"
    assert [e["seq"] for e in box.since(3)] == [4, 5]
    assert [e["seq"] for e in box.since(0, limit=2)] == [1, 2]
    assert box.since(2)[0] == ev(3), "the stored event comes back as it was"
    assert box.pending_count("modbus") == 5 and box.pending_count("zenoh") == 3


def test_add_is_idempotent_on_seq_and_kind(box: Outbox):
    box.add(ev(7))
    box.mark_delivered(7, "zenoh")
    box.add(ev(7))                                   # the same event again: no new delivery owed
    assert box.count() == 1 and box.pending("zenoh", 10) == []
    box.add(ev(7, kind="config"), kind="config")     # same seq, other kind: a different event
    assert box.count() == 2
    assert kind_of(ev(1, kind="config")) == "config"


def test_link_registered_later_owes_only_new_events(box: Outbox):
    box.add(ev(1))
    box.register_link("late")
    box.add(ev(2))
    assert [e["seq"] for e in box.pending("late", 10)] == [2]


def test_max_seq_survives_restart_and_retention(tmp_path: Path):
    o = Outbox(tmp_path / "o.db", retention_days=1)
    for s in range(1, 11):
        o.add(ev(s))
    o.close()
    o = Outbox(tmp_path / "o.db", retention_days=1)
    assert o.max_seq() == 10
    assert o.prune(now=time.time() + 2 * 86400) == 10 and o.count() == 0
    assert o.max_seq() == 10, "retention never lets the sequence go back"
    o.close()
    assert Outbox(tmp_path / "o.db").max_seq() == 10


def test_retention_by_age_deletes_old_events_even_undelivered(box: Outbox):
    box.add(ev(1))
    box.retention_s = 10.0
    assert box.prune(now=time.time() + 5) == 0
    assert box.prune(now=time.time() + 20) == 1
    assert box.pending("zenoh", 10) == []


def test_retention_by_size_keeps_undelivered(tmp_path: Path):
    o = Outbox(tmp_path / "o.db", max_mb=0.12)
    o.register_link("zenoh")
    for s in range(1, 301):
        o.add(ev(s, pad=1000))
    delivered = [e.id for e in o.pending_entries("zenoh", 200)]
    o.mark_sent("zenoh", delivered)                   # 1..200 delivered, 201..300 still owed
    assert o.used_bytes() > o.max_bytes
    o.prune()
    assert o.used_bytes() <= o.max_bytes or o.over_size
    left = [e["seq"] for e in o.since(0, 10_000)]
    assert left[-100:] == list(range(201, 301)), "undelivered events are never deleted for size"
    assert left == sorted(left) and left[0] > 1, "the oldest delivered went first"
    # only undelivered left and still over: kept, flagged
    o.max_bytes = 1
    o.prune()
    assert [e["seq"] for e in o.pending("zenoh", 1000)] == list(range(201, 301))
    assert o.over_size
    o.close()


def test_disk_full_is_a_status_flag_and_one_log_line(box: Outbox, caplog: pytest.LogCaptureFixture):
    box.add(ev(1))
    pages = box._conn.execute("PRAGMA page_count").fetchone()[0]
    box._conn.execute(f"PRAGMA max_page_count={pages}")       # the "disk" is now full
    caplog.set_level(logging.WARNING, logger="comms.outbox")
    results = [box.add(ev(s, pad=5000)) for s in range(2, 12)]
    assert results == [False] * 10, "no exception reaches the caller"
    assert box.storage_ok is False and "full" in box.last_error
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1, "one log line, not one per event"
    assert [e["seq"] for e in box.pending("zenoh", 10)] == [1], "reads still work"
    box._conn.execute("PRAGMA max_page_count=1073741823")
    assert box.add(ev(12)) and box.storage_ok
    assert any("works again" in r.getMessage() for r in caplog.records)


def test_unopenable_file_never_raises(tmp_path: Path):
    path = tmp_path / "o.db"
    path.mkdir()                                      # a folder where the file should be
    o = Outbox(path)
    assert o.storage_ok is False and o.last_error
    assert o.add(ev(1)) is False and o.pending("zenoh", 10) == [] and o.max_seq() == 0
    path.rmdir()
    o._last_open_try = -1e9                           # the periodic re-open finds a good folder
    assert o.add(ev(2)) and o.storage_ok and o.max_seq() == 2
    o.close()


def test_sqlite_errors_mid_run_never_raise(box: Outbox):
    box._conn.close()                                 # any sqlite error: same contract
    assert box.add(ev(1)) is False
    assert box.pending("zenoh", 10) == [] and box.since(0) == [] and box.storage_ok is False
    assert box.mark_delivered(1, "zenoh") is False and box.requeue("zenoh", [1]) == 0


def test_damaged_file_is_set_aside(tmp_path: Path):
    path = tmp_path / "o.db"
    path.write_bytes(b"this is not sqlite" * 100)
    o = Outbox(path)
    assert o.storage_ok and o.add(ev(1))
    assert list(tmp_path.glob("o.db.corrupt-*")), "the damaged file is kept for inspection"
    o.close()


def test_requeue_and_requeue_last(box: Outbox):
    for s in range(1, 6):
        box.add(ev(s))
    entries = box.pending_entries("zenoh", 10)
    box.mark_sent("zenoh", [e.id for e in entries])
    assert box.requeue("zenoh", [entries[3].id, entries[4].id]) == 2
    assert [e["seq"] for e in box.pending("zenoh", 10)] == [4, 5]
    box.mark_sent("zenoh", [entries[3].id, entries[4].id])
    assert sorted(box.requeue_last("zenoh", 60.0)) == [e.id for e in entries]
    assert box.requeue_last("modbus", 60.0) == [], "nothing was delivered to modbus"


def test_thread_safe(box: Outbox):
    errors: list[BaseException] = []

    def writer(start: int) -> None:
        try:
            for s in range(start, start + 200):
                box.add(ev(s))
        except BaseException as exc:                 # pragma: no cover
            errors.append(exc)

    def reader() -> None:
        try:
            for _ in range(200):
                es = box.pending_entries("zenoh", 50)
                box.mark_sent("zenoh", [e.id for e in es[:5]])
                box.since(0, 20)
        except BaseException as exc:                 # pragma: no cover
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(1,)), threading.Thread(target=writer, args=(1001,)),
               threading.Thread(target=reader), threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors and box.count() == 400 and box.storage_ok
    assert box.max_seq() == 1200


def test_nan_and_missing_seq(box: Outbox, caplog: pytest.LogCaptureFixture):
    assert box.add({"schema": "towerwatch.alarm/1", "seq": 1, "distance_m": float("nan")})
    assert box.since(0)[0]["distance_m"] is None
    assert box.add({"schema": "towerwatch.alarm/1"}) is False


def test_events_written_are_durable_across_connections(tmp_path: Path):
    o = Outbox(tmp_path / "o.db")
    o.add(ev(1))
    other = sqlite3.connect(tmp_path / "o.db")
    assert other.execute("SELECT COUNT(*) FROM events").fetchone()[0] == 1
    other.close()
    o.close()
