"""The bus: one ``publish`` for the daemon, fanned out to every configured link.

Reliable topics (``RELIABLE_TOPICS``: alarm, config) are stored in the outbox first, then sent
to each link in storage order; a link that refuses (down, or its transport failed) keeps the
event pending, and gets everything it missed, oldest first and once each, as soon as it is back
(on the next ``publish``, ``flush_pending`` or ``tick``). Other topics (state, objects,
snapshots) are best effort: sent live to the links that are up, never stored.

Delivery is at-least-once, never "at most once": a message a link accepted just before its
transport died, or just before this process was killed, may never have left the machine, so

* when a link reports a new connection epoch (its transport dropped, ``link.epoch`` changed),
  what it accepted in the last ``resend_window_s`` seconds is put back to pending and resent;
* after a restart that did not follow a clean ``stop()``, what each link received in the last
  ``resend_window_s`` seconds before the crash is resent.

A resent message is byte-identical to the first one (same seq, same payload) and its
attachment says ``"resent": true``; receivers de-duplicate on (unit, stream, seq).

The bus never raises because a link failed, and ``stop()`` returns in bounded time even if a
link's own ``stop`` hangs.
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from .link import RELIABLE_TOPICS, Link, UnitServices
from .messages import SCHEMAS
from .outbox import Outbox, OutboxEntry

log = logging.getLogger(__name__)

STATE_SCHEMA = SCHEMAS["state"]
CLEAN_STOP_KEY = "bus_clean_stop"
MEMORY_FALLBACK = 10_000        # unstored reliable events kept in memory per link (storage failing)


@dataclass
class _LinkState:
    link: Link
    lock: threading.Lock = field(default_factory=threading.Lock)
    seen_epoch: Any = None
    recent: collections.deque = field(default_factory=collections.deque)   # (monotonic, epoch, id)
    memory: collections.deque = field(default_factory=lambda: collections.deque(maxlen=MEMORY_FALLBACK))
    requeued: set = field(default_factory=set)     # ids put back to pending: marked "resent"
    backlog: bool = True                           # something may still be owed to this link
    last_error_log: float = 0.0


class Bus:
    """Fan-out to links with store-before-send for reliable topics."""

    def __init__(self, links: Iterable[Link], outbox: Outbox, *, resend_window_s: float = 20.0,
                 batch: int = 500, stop_timeout_s: float = 5.0, tick_s: float | None = 1.0,
                 state_source: Callable[[], dict[str, Any]] | None = None):
        self.outbox = outbox
        self.resend_window_s = resend_window_s
        self.batch = batch
        self.stop_timeout_s = stop_timeout_s
        self.tick_s = tick_s
        self.state_source = state_source
        self._links: dict[str, _LinkState] = {}
        for link in links:
            if link.name in self._links:
                raise ValueError(f"two links named {link.name!r}")
            self._links[link.name] = _LinkState(link)
            outbox.register_link(link.name)
            link.on_reconnect = self.wake
        clean = outbox.take_meta(CLEAN_STOP_KEY)
        if not clean:
            for name, st in self._links.items():
                ids = outbox.requeue_last(name, resend_window_s)
                st.requeued.update(ids)
                if ids:
                    log.warning("bus: last run did not stop cleanly; resending the %d event(s) %s "
                                "accepted in its last %.0f s", len(ids), name, resend_window_s)
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._ticker: threading.Thread | None = None
        self._stopped = False

    @property
    def links(self) -> list[Link]:
        return [st.link for st in self._links.values()]

    # -- life cycle ------------------------------------------------------------------------------
    def start(self, services: UnitServices | None = None) -> None:
        """Start every link (a link that fails to start is logged and retried by itself), then
        the ticker thread (flush + state every ``tick_s``) unless ``tick_s`` is None."""
        for st in self._links.values():
            try:
                st.link.start(services)          # type: ignore[arg-type]
            except Exception:
                log.exception("bus: link %s failed to start", st.link.name)
        if self.tick_s is not None and self._ticker is None:
            self._ticker = threading.Thread(target=self._tick_loop, name="bus-ticker", daemon=True)
            self._ticker.start()

    def wake(self) -> None:
        """Ask the ticker to flush now (a link calls this when it reconnects)."""
        self._wake.set()

    def _tick_loop(self) -> None:
        assert self.tick_s is not None
        next_state = time.monotonic()
        while not self._stopping.is_set():
            try:
                self.flush_pending()
                now = time.monotonic()
                if now >= next_state:
                    self.publish_state()
                    next_state += self.tick_s
                    if next_state <= now:            # fell behind (suspend, long flush): resync
                        next_state = now + self.tick_s
            except Exception:                        # the ticker must never die
                log.exception("bus: tick failed")
            self._wake.wait(max(0.0, next_state - time.monotonic()))
            self._wake.clear()

    def tick(self) -> None:
        """One periodic step (for a daemon with its own loop): resend what links missed, then
        publish the state."""
        self.flush_pending()
        self.publish_state()

    def publish_state(self) -> None:
        """Publish the ``state_source`` dict (if any) with the bus's own status under "comms"."""
        if self.state_source is None:
            return
        try:
            state = dict(self.state_source())
        except Exception:
            log.exception("bus: state source failed")
            state = {}
        state.setdefault("schema", STATE_SCHEMA)
        state.setdefault("time", time.time())
        state["comms"] = self.status()
        self.publish("state", state)

    def stop(self) -> None:
        """Stop the ticker and every link, each within ``stop_timeout_s``; idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self._stopping.set()
        self._wake.set()
        if self._ticker is not None:
            self._ticker.join(self.stop_timeout_s)
        all_clean = True
        for st in self._links.values():
            t = threading.Thread(target=self._stop_link, args=(st.link,), name=f"stop-{st.link.name}",
                                 daemon=True)
            t.start()
            t.join(self.stop_timeout_s)
            if t.is_alive():
                all_clean = False
                log.error("bus: link %s did not stop within %.1f s", st.link.name, self.stop_timeout_s)
        if all_clean:
            self.outbox.set_meta(CLEAN_STOP_KEY, 1)

    @staticmethod
    def _stop_link(link: Link) -> None:
        try:
            link.stop()
        except Exception:
            log.exception("bus: link %s failed to stop", link.name)

    # -- publishing ------------------------------------------------------------------------------
    def publish(self, topic: str, payload: dict[str, Any] | bytes,
                attachment: dict[str, Any] | None = None) -> bool:
        """Send to every link. Reliable topics: stored first, then sent in storage order; True
        when every link has it. Others: True when every link accepted it. Never raises."""
        if topic in RELIABLE_TOPICS:
            return self._publish_reliable(topic, payload, attachment)
        ok = True
        for st in self._links.values():
            ok = self._send(st, topic, payload, attachment) and ok
        return ok

    def _publish_reliable(self, topic: str, payload: Any, attachment: dict[str, Any] | None) -> bool:
        if not isinstance(payload, dict) or "seq" not in payload:
            log.error("bus: %s payload without seq cannot be tracked; sending it live only", topic)
            return all([self._send(st, topic, payload, attachment) for st in self._links.values()])
        stored = self.outbox.add(payload, kind=topic, attachment=attachment)
        ok = True
        if not stored:                                 # storage failing: keep it in memory
            attachment = {**(attachment or {}), "seq": payload["seq"], "kind": topic,
                          "stream": self.outbox.stream_id, "resent": False}
        for st in self._links.values():
            if not stored:
                st.memory.append((topic, payload, attachment))
            self._drain(st)
            ok = ok and not st.backlog
        return ok

    def flush_pending(self) -> int:
        """Resend to each connected link what it missed, in order, once each; the number sent."""
        return sum(self._drain(st) for st in self._links.values())

    def _delivery_attachment(self, entry: OutboxEntry, resent: bool) -> dict[str, Any]:
        att = dict(entry.attachment or {})
        att.update({"seq": entry.seq, "kind": entry.kind, "stream": self.outbox.stream_id,
                    "resent": resent})
        return att

    def _drain(self, st: _LinkState) -> int:
        link = st.link
        with st.lock:
            st.backlog = True
            if not self._connected(st):
                return 0
            self._check_epoch(st)
            sent = 0
            limit = min(8, self.batch)                 # a link that refuses costs a small read
            while True:
                entries = self.outbox.pending_entries(link.name, limit)
                if not entries:
                    break
                epoch = st.seen_epoch
                ok_ids: list[int] = []
                for entry in entries:
                    resent = entry.id in st.requeued
                    if not self._send(st, entry.kind, entry.event, self._delivery_attachment(entry, resent)):
                        break
                    ok_ids.append(entry.id)
                    st.requeued.discard(entry.id)
                now = time.monotonic()
                st.recent.extend((now, epoch, i) for i in ok_ids)
                self._trim_recent(st, now)
                sent += len(ok_ids)
                marked = self.outbox.mark_sent(link.name, ok_ids)
                if len(ok_ids) < len(entries) or not marked:
                    return sent
                if len(entries) < limit:
                    break
                limit = self.batch
            while st.memory:
                topic, payload, attachment = st.memory[0]
                if not self._send(st, topic, payload, attachment):
                    return sent
                st.memory.popleft()
                sent += 1
            st.backlog = False
            return sent

    def _check_epoch(self, st: _LinkState) -> None:
        """The link's transport dropped since our last send: what it accepted in the window
        before may be lost; send it again."""
        epoch = st.link.epoch
        if epoch == st.seen_epoch:
            return
        if st.seen_epoch is not None and st.recent:
            now = time.monotonic()
            self._trim_recent(st, now)
            ids = [i for (_, ep, i) in st.recent if ep != epoch]
            n = self.outbox.requeue(st.link.name, ids)
            st.requeued.update(ids)
            if n:
                log.warning("bus: %s reconnected; resending the %d event(s) it accepted in the "
                            "%.0f s before the drop", st.link.name, n, self.resend_window_s)
            st.recent.clear()
        st.seen_epoch = epoch

    def _trim_recent(self, st: _LinkState, now: float) -> None:
        while st.recent and now - st.recent[0][0] > self.resend_window_s:
            st.recent.popleft()

    @staticmethod
    def _connected(st: _LinkState) -> bool:
        try:
            return bool(st.link.connected())
        except Exception:
            return False

    def _send(self, st: _LinkState, topic: str, payload: Any, attachment: dict[str, Any] | None) -> bool:
        try:
            ok = bool(st.link.publish(topic, payload, attachment))
        except Exception as exc:                 # a link must not raise; if it does, it failed
            ok = False
            now = time.monotonic()
            if now - st.last_error_log > 60.0:
                st.last_error_log = now
                log.error("bus: link %s raised on publish %s: %r", st.link.name, topic, exc)
        return ok

    # -- status ----------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        return {
            "storage_ok": self.outbox.storage_ok,
            "links": {name: {"connected": self._connected(st),
                             "pending": self.outbox.pending_count(name) + len(st.memory)}
                      for name, st in self._links.items()},
        }
