"""The alarm outbox: every reliable event is stored here before any link sends it.

SQLite in WAL mode with ``synchronous=FULL``, so an event whose ``add`` returned survives a power
cut. Delivery is tracked per link: ``add`` writes one pending row per registered link; the bus
marks rows sent when the link accepted the message and resends what is still pending, oldest
first, when the link comes back. Delivered rows are kept for an hour so deliveries that may have
been lost on the wire (the transport died right after accepting them, or the process was killed
before the bytes left) can be put back to pending (``requeue`` / ``requeue_last``).

Storage problems never reach the caller: a full disk, a read-only folder or a damaged file set
``storage_ok`` to False and log one line; the bus then still sends alarms live. The next write
that succeeds sets it back and logs that too.

Retention: events older than ``retention_days`` are deleted; above ``max_mb`` the oldest events
that every link has already received are deleted. An undelivered event younger than the
retention is never deleted for size.

Delivery marks are committed without an fsync of their own (the next stored event's fsync
covers them): a power cut can only forget that something was sent, which means a resend, never
a loss. Events themselves are committed with a full fsync before ``add`` returns.

Thread-safe: one connection behind a lock (the daemon publishes from one thread, Zenoh
queryables read history from another).
"""
from __future__ import annotations

import json
import logging
import math
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")

DELIVERED_KEEP_S = 3600.0      # delivered rows kept this long (for requeue after a lost link)
PRUNE_INTERVAL_S = 60.0        # add() runs retention at most this often
REOPEN_INTERVAL_S = 30.0       # a database that could not be opened is retried this often
SIZE_BATCH = 500               # events deleted per step when over the size limit

_SCHEMA = """
CREATE TABLE IF NOT EXISTS events (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    seq        INTEGER NOT NULL,
    kind       TEXT    NOT NULL,
    stored_at  REAL    NOT NULL,
    body       TEXT    NOT NULL,
    attachment TEXT,
    UNIQUE (seq, kind)
);
CREATE INDEX IF NOT EXISTS events_stored_at ON events (stored_at);
CREATE INDEX IF NOT EXISTS events_seq ON events (seq);
CREATE TABLE IF NOT EXISTS deliveries (
    link     TEXT    NOT NULL,
    event_id INTEGER NOT NULL,
    sent_at  REAL,                        -- NULL: still owed to this link
    PRIMARY KEY (link, event_id)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS deliveries_pending ON deliveries (link, event_id) WHERE sent_at IS NULL;
CREATE INDEX IF NOT EXISTS deliveries_event ON deliveries (event_id);
CREATE INDEX IF NOT EXISTS deliveries_sent ON deliveries (sent_at) WHERE sent_at IS NOT NULL;
CREATE TABLE IF NOT EXISTS links (name TEXT PRIMARY KEY, registered_at REAL NOT NULL);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value);
"""


@dataclass(frozen=True)
class OutboxEntry:
    """One stored event as the bus resends it."""

    id: int                          # storage order (== seq order for one publishing thread)
    seq: int
    kind: str                        # the bus topic: "alarm" | "config"
    event: dict[str, Any]
    attachment: dict[str, Any] | None


def kind_of(event: dict[str, Any]) -> str:
    """The kind of an event from its schema: "towerwatch.alarm/1" -> "alarm"."""
    schema = str(event.get("schema", ""))
    name = schema.split("/", 1)[0]
    return name.rsplit(".", 1)[-1] if name else "event"


def _finite(value: Any) -> Any:
    """NaN and infinities are not JSON; store them as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def to_json(value: Any) -> str:
    try:
        return json.dumps(value, separators=(",", ":"), allow_nan=False, default=str)
    except ValueError:
        return json.dumps(_finite(value), separators=(",", ":"), allow_nan=False, default=str)


class Outbox:
    """Store-before-send event log with per-link delivery tracking."""

    def __init__(self, path: str | Path, max_mb: float = 200.0, retention_days: float = 90.0):
        self.path = Path(path)
        self.max_bytes = int(max_mb * 1024 * 1024)
        self.retention_s = retention_days * 86400.0
        self.storage_ok = True
        self.last_error: str = ""
        self.over_size = False
        self._lock = threading.RLock()
        self._conn: sqlite3.Connection | None = None
        self._last_open_try = 0.0
        self._last_prune = 0.0
        self._stream_id = ""
        self._max_seq_cache = 0
        with self._lock:
            self._open()

    # -- opening ---------------------------------------------------------------------------------
    def _open(self) -> bool:
        self._last_open_try = time.monotonic()
        try:
            self._conn = self._connect()
        except sqlite3.DatabaseError as exc:
            if self.path.exists() and "not a database" in str(exc).lower():
                aside = self.path.with_name(f"{self.path.name}.corrupt-{int(time.time())}")
                try:
                    self.path.replace(aside)
                    for suffix in ("-wal", "-shm"):
                        side = self.path.with_name(self.path.name + suffix)
                        if side.exists():
                            side.replace(aside.with_name(aside.name + suffix))
                    log.error("outbox: %s is damaged (%s); moved to %s, starting a new one",
                              self.path, exc, aside)
                    self._conn = self._connect()
                except (OSError, sqlite3.Error) as exc2:
                    self._failed("open", exc2)
                    return False
            else:
                self._failed("open", exc)
                return False
        except OSError as exc:
            self._failed("open", exc)
            return False
        self._ok()
        return True

    def _connect(self) -> sqlite3.Connection:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(str(self.path), timeout=5.0, isolation_level=None,
                               check_same_thread=False)
        try:
            conn.execute("PRAGMA auto_vacuum=INCREMENTAL")   # only takes effect on a new file
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                log.warning("outbox: journal_mode is %s, not wal", mode)
            conn.execute("PRAGMA synchronous=FULL")
            conn.executescript(_SCHEMA)
            row = conn.execute("SELECT value FROM meta WHERE key='stream_id'").fetchone()
            if row is None:
                self._stream_id = uuid.uuid4().hex
                conn.execute("INSERT INTO meta(key, value) VALUES ('stream_id', ?)", (self._stream_id,))
            else:
                self._stream_id = str(row[0])
            row = conn.execute("SELECT value FROM meta WHERE key='max_seq'").fetchone()
            stored = conn.execute("SELECT MAX(seq) FROM events").fetchone()[0]
            self._max_seq_cache = max(int(row[0]) if row else 0, int(stored or 0))
        except BaseException:
            conn.close()
            raise
        return conn

    # -- status ----------------------------------------------------------------------------------
    def _failed(self, what: str, exc: BaseException) -> None:
        self.last_error = f"{what}: {exc}"
        if self.storage_ok:
            log.error("outbox: storage failing at %s (%s); alarms still go out live", self.path,
                      self.last_error)
        self.storage_ok = False

    def _ok(self) -> None:
        if not self.storage_ok:
            log.warning("outbox: storage at %s works again", self.path)
        self.storage_ok = True
        self.last_error = ""

    def _run(self, what: str, default: T, fn: Callable[[sqlite3.Connection], T], *,
             write: bool = False, durable: bool = True) -> T:
        """Run ``fn`` on the connection under the lock; any storage error -> ``default``.
        ``durable=False``: commit without fsync (still atomic; a power cut may forget it)."""
        with self._lock:
            if self._conn is None:
                if not write or time.monotonic() - self._last_open_try < REOPEN_INTERVAL_S:
                    return default
                if not self._open():
                    return default
            conn = self._conn
            assert conn is not None
            try:
                if write and not durable:
                    conn.execute("PRAGMA synchronous=NORMAL")
                if write:
                    conn.execute("BEGIN IMMEDIATE")
                result = fn(conn)
                if write:
                    conn.execute("COMMIT")
            except (sqlite3.Error, OSError) as exc:
                try:
                    if conn.in_transaction:
                        conn.execute("ROLLBACK")
                except sqlite3.Error:
                    pass
                self._failed(what, exc)
                return default
            finally:
                if write and not durable:
                    try:
                        conn.execute("PRAGMA synchronous=FULL")
                    except sqlite3.Error:
                        pass
            if write:
                self._ok()
            return result

    @property
    def stream_id(self) -> str:
        """Random id of this outbox file: (stream_id, seq) is unique even if the file is lost
        and the sequence starts again."""
        return self._stream_id

    # -- writing ---------------------------------------------------------------------------------
    def register_link(self, name: str) -> None:
        """A link that gets a pending row for every event added from now on."""
        self._run("register_link", None, lambda c: c.execute(
            "INSERT OR IGNORE INTO links(name, registered_at) VALUES (?, ?)", (name, time.time())),
            write=True)

    def links(self) -> list[str]:
        return self._run("links", [], lambda c: [r[0] for r in c.execute("SELECT name FROM links")])

    def add(self, event: dict[str, Any], kind: str | None = None,
            attachment: dict[str, Any] | None = None) -> bool:
        """Store ``event`` (needs an int "seq") before it is sent. Idempotent on (seq, kind): a
        second add of the same event changes nothing. False when it could not be stored (the
        caller still sends it live)."""
        try:
            seq = int(event["seq"])
        except (KeyError, TypeError, ValueError):
            log.error("outbox: event without an integer seq not stored: %.200r", event)
            return False
        kind = kind or kind_of(event)
        body = to_json(event)
        att = to_json(attachment) if attachment is not None else None
        now = time.time()

        def insert(c: sqlite3.Connection) -> bool:
            cur = c.execute("INSERT OR IGNORE INTO events(seq, kind, stored_at, body, attachment) "
                            "VALUES (?, ?, ?, ?, ?)", (seq, kind, now, body, att))
            if cur.rowcount:
                c.execute("INSERT INTO deliveries(link, event_id) SELECT name, ? FROM links",
                          (cur.lastrowid,))
            c.execute("INSERT INTO meta(key, value) VALUES ('max_seq', ?) ON CONFLICT(key) "
                      "DO UPDATE SET value = MAX(value, excluded.value)", (seq,))
            return True

        ok = self._run("add", False, insert, write=True)
        if ok:
            self._max_seq_cache = max(self._max_seq_cache, seq)
            if time.monotonic() - self._last_prune > PRUNE_INTERVAL_S:
                self.prune()
        return ok

    def mark_delivered(self, seq: int, link_name: str, kind: str | None = None) -> bool:
        """The link accepted event ``seq`` (of ``kind``, or of every kind with that seq)."""
        sql = ("UPDATE deliveries SET sent_at = ? WHERE link = ? AND sent_at IS NULL AND event_id IN "
               "(SELECT id FROM events WHERE seq = ?" + (" AND kind = ?)" if kind else ")"))
        args: tuple[Any, ...] = (time.time(), link_name, int(seq)) + ((kind,) if kind else ())
        return self._run("mark_delivered", False, lambda c: c.execute(sql, args) and True, write=True,
                         durable=False)

    def mark_sent(self, link_name: str, ids: Iterable[int]) -> bool:
        """Batch form for the bus: entries (by ``OutboxEntry.id``) the link accepted."""
        rows = [(time.time(), link_name, int(i)) for i in ids]
        if not rows:
            return True
        return self._run("mark_sent", False, lambda c: c.executemany(
            "UPDATE deliveries SET sent_at = ? WHERE link = ? AND event_id = ? AND sent_at IS NULL",
            rows) and True, write=True, durable=False)

    def requeue(self, link_name: str, ids: Iterable[int]) -> int:
        """Put delivered entries back to pending (their delivery is in doubt)."""
        rows = [(link_name, int(i)) for i in ids]
        if not rows:
            return 0

        def run(c: sqlite3.Connection) -> int:
            before = c.total_changes
            c.executemany("UPDATE deliveries SET sent_at = NULL WHERE link = ? AND event_id = ? "
                          "AND sent_at IS NOT NULL", rows)
            return c.total_changes - before
        return self._run("requeue", 0, run, write=True)

    def requeue_last(self, link_name: str, window_s: float) -> list[int]:
        """Put back to pending what this link received in the last ``window_s`` seconds before
        its latest delivery (after a crash: those bytes may never have left the process); their
        ids. Relative to the latest delivery, so a clock step at boot does not matter."""
        def run(c: sqlite3.Connection) -> list[int]:
            where = ("link = ? AND sent_at IS NOT NULL AND sent_at >= "
                     "(SELECT MAX(sent_at) FROM deliveries WHERE link = ?) - ?")
            args = (link_name, link_name, float(window_s))
            ids = [r[0] for r in c.execute(f"SELECT event_id FROM deliveries WHERE {where}", args)]
            c.execute(f"UPDATE deliveries SET sent_at = NULL WHERE {where}", args)
            return ids
        return self._run("requeue_last", [], run, write=True)

    def set_meta(self, key: str, value: Any) -> bool:
        return self._run("set_meta", False, lambda c: c.execute(
            "INSERT INTO meta(key, value) VALUES (?, ?) ON CONFLICT(key) DO UPDATE SET value = "
            "excluded.value", (key, value)) and True, write=True)

    def take_meta(self, key: str) -> Any:
        """Read and delete a meta value (None when absent)."""
        def run(c: sqlite3.Connection) -> Any:
            row = c.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
            c.execute("DELETE FROM meta WHERE key = ?", (key,))
            return row[0] if row else None
        return self._run("take_meta", None, run, write=True)

    # -- reading ---------------------------------------------------------------------------------
    @staticmethod
    def _entry(row: tuple[Any, ...]) -> OutboxEntry:
        id_, seq, kind, body, att = row
        return OutboxEntry(id=id_, seq=seq, kind=kind, event=json.loads(body),
                           attachment=json.loads(att) if att else None)

    def pending_entries(self, link_name: str, limit: int = 500) -> list[OutboxEntry]:
        """What ``link_name`` is still owed, oldest first."""
        return self._run("pending", [], lambda c: [self._entry(r) for r in c.execute(
            "SELECT e.id, e.seq, e.kind, e.body, e.attachment FROM deliveries d "
            "JOIN events e ON e.id = d.event_id WHERE d.link = ? AND d.sent_at IS NULL "
            "ORDER BY d.event_id LIMIT ?", (link_name, int(limit)))])

    def pending(self, link_name: str, limit: int = 500) -> list[dict[str, Any]]:
        """The events ``link_name`` is still owed, oldest first."""
        return [e.event for e in self.pending_entries(link_name, limit)]

    def pending_count(self, link_name: str) -> int:
        return self._run("pending_count", 0, lambda c: c.execute(
            "SELECT COUNT(*) FROM deliveries WHERE link = ? AND sent_at IS NULL",
            (link_name,)).fetchone()[0])

    def since(self, seq: int, limit: int = 1000, kind: str | None = None) -> list[dict[str, Any]]:
        """Stored events with sequence number > ``seq``, oldest first (history for backfill)."""
        sql = "SELECT body FROM events WHERE seq > ?" + (" AND kind = ?" if kind else "")
        args: tuple[Any, ...] = (int(seq),) + ((kind,) if kind else ())
        return self._run("since", [], lambda c: [json.loads(r[0]) for r in c.execute(
            sql + " ORDER BY seq, id LIMIT ?", args + (int(limit),))])

    def max_seq(self) -> int:
        """Highest sequence number ever stored (kept even when retention deleted the event), so
        the unit's sequence resumes after a restart without reuse."""
        value = self._run("max_seq", None, lambda c: c.execute(
            "SELECT value FROM meta WHERE key='max_seq'").fetchone())
        stored = int(value[0]) if value else 0
        self._max_seq_cache = max(self._max_seq_cache, stored)
        return self._max_seq_cache

    def count(self) -> int:
        return self._run("count", 0, lambda c: c.execute("SELECT COUNT(*) FROM events").fetchone()[0])

    def used_bytes(self) -> int:
        def run(c: sqlite3.Connection) -> int:
            pages = c.execute("PRAGMA page_count").fetchone()[0]
            free = c.execute("PRAGMA freelist_count").fetchone()[0]
            size = c.execute("PRAGMA page_size").fetchone()[0]
            return int((pages - free) * size)
        return self._run("used_bytes", 0, run)

    # -- retention -------------------------------------------------------------------------------
    def prune(self, now: float | None = None) -> int:
        """Apply retention; the number of events deleted."""
        self._last_prune = time.monotonic()
        now = time.time() if now is None else now
        cutoff = now - self.retention_s

        def by_age(c: sqlite3.Connection) -> int:
            c.execute("DELETE FROM deliveries WHERE event_id IN "
                      "(SELECT id FROM events WHERE stored_at < ?)", (cutoff,))
            n = c.execute("DELETE FROM events WHERE stored_at < ?", (cutoff,)).rowcount
            c.execute("DELETE FROM deliveries WHERE sent_at IS NOT NULL AND sent_at < ?",
                      (now - DELIVERED_KEEP_S,))
            return n

        deleted = self._run("prune", 0, by_age, write=True)

        def one_size_step(c: sqlite3.Connection) -> int:
            ids = [r[0] for r in c.execute(
                "SELECT id FROM events e WHERE NOT EXISTS (SELECT 1 FROM deliveries d WHERE "
                "d.event_id = e.id AND d.sent_at IS NULL) ORDER BY id LIMIT ?", (SIZE_BATCH,))]
            if not ids:
                return 0
            marks = ",".join("?" * len(ids))
            c.execute(f"DELETE FROM deliveries WHERE event_id IN ({marks})", ids)
            return c.execute(f"DELETE FROM events WHERE id IN ({marks})", ids).rowcount

        over = False
        while self.max_bytes > 0 and self.used_bytes() > self.max_bytes:
            n = self._run("prune", 0, one_size_step, write=True)
            if n == 0:
                over = True
                break
            deleted += n
        if over and not self.over_size:
            log.warning("outbox: %s over %.1f MB holding only undelivered events; keeping them",
                        self.path, self.max_bytes / 1048576)
        self.over_size = over
        if deleted:
            self._run("vacuum", None, lambda c: (c.execute("PRAGMA incremental_vacuum").fetchall(),
                                                 c.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()))
        return deleted

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                try:
                    self._conn.close()
                except sqlite3.Error:
                    pass
                self._conn = None
