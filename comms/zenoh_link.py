"""The Zenoh link: the unit's key space on the utility's Zenoh network (docs/zenoh.md).

    {prefix}/{site}/{unit}                 liveliness token (present while the unit runs)
    {prefix}/{site}/{unit}/alarm           AlarmEvent JSON, reliable (outbox + resend)
    {prefix}/{site}/{unit}/config/change   config-change event JSON, reliable
    {prefix}/{site}/{unit}/state           unit status JSON, ~1 Hz
    {prefix}/{site}/{unit}/objects         per-frame tracks JSON, best effort
    {prefix}/{site}/{unit}/snapshot/{seq}  JPEG bytes; metadata JSON as attachment
    {prefix}/{site}/{unit}/config          queryable: get = effective config; get with a JSON
                                           payload of changes = validate, apply, persist, reply
    {prefix}/{site}/{unit}/events          queryable: ?since=N;limit=M -> stored events (JSON array)

Design notes (zenoh 1.10.2, see reference/libraries.md §1):

* No Python callbacks are handed to zenoh: queryables and the transport-events listener use FIFO
  channels read by our own daemon threads. A session left open with Python callbacks hangs the
  interpreter at exit; with channels it cannot, and ``stop()`` still closes everything.
* A link still running when the interpreter exits is stopped by an ``atexit`` hook. Without it,
  a worker woken in a channel's ``recv`` while the interpreter finalises is ended by
  ``pthread_exit`` inside zenoh's Rust frames, and the process aborts ("FATAL: exception not
  rethrown", exit status -6: 22 of 30 runs of the test that exits without ``stop``, with both
  cores busy; 0 of 30 with the hook).
* A client whose router is not up cannot open a session at all (``zenoh.open`` raises even with
  ``exit_on_failure: false``), so the session is opened again in the background until it works.
  Once open, zenoh reconnects by itself.
* A put while disconnected is dropped silently by zenoh, so ``publish`` returns False unless the
  session has a router (client) or a router or peer (peer mode) right now; and every transport
  drop bumps ``epoch`` so the bus resends what was accepted just before it (at-least-once).
* zenoh also drops a put locally when the session knows no matching subscriber, including in the
  moment right after a (re)connect before the router has told it about the subscribers (seen in
  the tests: a put accepted without error, never delivered). So for reliable topics ``publish``
  also returns False until a subscriber matches; the event stays pending, and the matching
  listener wakes the bus the moment one appears.
"""
from __future__ import annotations

import atexit
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any, Callable

import zenoh

from pipeline.schema import ConfigError
from pipeline.unit_config import ZenohSection, deep_merge

from .link import RELIABLE_TOPICS, Link, UnitServices
from .messages import SCHEMAS, TOPIC_SCHEMAS
from .outbox import to_json

log = logging.getLogger(__name__)

CONFIG_SCHEMA = SCHEMAS["config"]
EVENTS_SCHEMA = SCHEMAS["events"]
ERROR_SCHEMA = SCHEMAS["error"]
MAX_REQUEST_BYTES = 64 * 1024
EVENTS_DEFAULT_LIMIT = 1000
EVENTS_MAX_LIMIT = 10_000
_BAD_CHUNK_CHARS = set("*$?#/ ")

_JSON = zenoh.Encoding.APPLICATION_JSON
_JPEG = zenoh.Encoding.IMAGE_JPEG


def _check_chunk(value: str, what: str) -> str:
    if not value or _BAD_CHUNK_CHARS & set(value):
        raise ConfigError([f"{what}: {value!r} cannot be a Zenoh key chunk (empty, or contains one "
                           "of * $ ? # / space)"])
    return value


def _parse_parameters(selector: str) -> dict[str, str]:
    """Selector parameters; zenoh 1.x separates them with ';', '&' is accepted too."""
    _, _, raw = selector.partition("?")
    params: dict[str, str] = {}
    for part in raw.replace("&", ";").split(";"):
        if part:
            k, _, v = part.partition("=")
            params[k] = v
    return params


def zenoh_config(section: ZenohSection, resolve_path: Callable[[str], Path] = Path,
                 extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The zenoh session config (JSON) for ``section``. Raises ConfigError on inconsistencies
    that would silently weaken security (TLS enabled but a plain tcp endpoint)."""
    mode = section.mode
    cfg: dict[str, Any] = {
        "mode": mode,
        "connect": {"endpoints": list(section.connect)},
        # explicit, so a peer never falls back to listening on every interface
        "listen": {"endpoints": list(section.listen) if mode == "peer" else []},
        "scouting": {"multicast": {"enabled": bool(section.scouting)},
                     "gossip": {"enabled": bool(section.scouting)}},
    }
    transport: dict[str, Any] = {}
    tls_cfg = section.tls
    if tls_cfg.enabled:
        plain = [e for e in cfg["connect"]["endpoints"] + cfg["listen"]["endpoints"]
                 if not e.startswith(("tls/", "quic/"))]
        if plain:
            raise ConfigError([f"links.zenoh.connect: tls.enabled is true but {plain[0]!r} is not a "
                               "tls/ endpoint (its traffic would not be encrypted)"])
        tls: dict[str, Any] = {"root_ca_certificate": str(resolve_path(tls_cfg.root_ca))}
        if tls_cfg.cert and tls_cfg.key:
            cert, key = str(resolve_path(tls_cfg.cert)), str(resolve_path(tls_cfg.key))
            tls.update({"enable_mtls": True, "connect_certificate": cert, "connect_private_key": key})
            if cfg["listen"]["endpoints"]:
                tls.update({"listen_certificate": cert, "listen_private_key": key})
        transport["link"] = {"tls": tls}
    if section.user:
        transport["auth"] = {"usrpwd": {"user": section.user, "password": section.password}}
    if transport:
        cfg["transport"] = transport
    return deep_merge(cfg, extra or {})


class ZenohLink(Link):
    """The unit on Zenoh: publishes its topics, answers `config` and `events`, holds a
    liveliness token. Never raises out of ``publish``; ``stop`` always closes the session."""

    name = "zenoh"

    def __init__(self, section: ZenohSection, site_id: str, unit_id: str,
                 resolve_path: Callable[[str], Path] = Path, *, extra_config: dict[str, Any] | None = None,
                 retry_s: tuple[float, float] = (1.0, 10.0), poll_s: float = 0.05,
                 name: str = "zenoh"):
        self.section = section
        self.name = name
        prefix = section.key_prefix.strip("/")
        for chunk in prefix.split("/"):
            _check_chunk(chunk, "links.zenoh.key_prefix")
        self.base = f"{prefix}/{_check_chunk(site_id, 'site id')}/{_check_chunk(unit_id, 'unit id')}"
        self.config_dict = zenoh_config(section, resolve_path, extra_config)
        self._cert_files = [self.config_dict.get("transport", {}).get("link", {}).get("tls", {}).get(k)
                            for k in ("root_ca_certificate", "connect_certificate", "connect_private_key")]
        self.retry_s = retry_s
        self.poll_s = poll_s
        self._services: UnitServices | None = None
        self._lock = threading.RLock()
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, Any] = {}
        self._declared: list[Any] = []
        self._workers: list[threading.Thread] = []
        self._transport_events: Any = None
        self._matching: list[Any] = []
        self._monitor: threading.Thread | None = None
        self._stop_evt = threading.Event()
        self._stopped = False
        self._epoch = 0
        self._was_connected = False
        self._open_failures = 0
        self._last_publish_error = 0.0

    # -- keys ------------------------------------------------------------------------------------
    def key(self, topic: str) -> str:
        """The key a bus topic is published on."""
        if topic == "config":
            return f"{self.base}/config/change"
        parts = topic.split("/")
        for p in parts:
            _check_chunk(p, "topic")
        return f"{self.base}/{topic}"

    @property
    def epoch(self) -> int:
        """Increases every time a transport of the session closed (a put accepted before may
        not have arrived)."""
        return self._epoch

    # -- life cycle ------------------------------------------------------------------------------
    def start(self, services: UnitServices | None = None) -> None:
        """Open the session (or keep trying in the background) and start answering."""
        if self._stopped or self._monitor is not None:
            return
        self._services = services
        for f in self._cert_files:
            if f and not Path(f).is_file():
                log.error("zenoh: TLS file %s not found; the link will not connect until it exists", f)
        atexit.register(self.stop)
        self._open_session()
        self._monitor = threading.Thread(target=self._monitor_loop, name="zenoh-monitor", daemon=True)
        self._monitor.start()

    def _open_session(self) -> bool:
        try:
            session = zenoh.open(zenoh.Config.from_json5(json.dumps(self.config_dict)))
        except Exception as exc:
            self._open_failures += 1
            if self._open_failures == 1 or self._open_failures % 60 == 0:
                log.warning("zenoh: cannot open session (%s); retrying in the background",
                            str(exc).split(" at ")[0])
            return False
        try:
            self._declare(session)
        except Exception:
            log.exception("zenoh: declaring the unit's keys failed")
            self._close(session)
            return False
        with self._lock:
            if self._stop_evt.is_set():
                self._close(session)
                return False
            self._session = session
        if self._open_failures:
            log.info("zenoh: session open after %d failed attempt(s)", self._open_failures)
        self._open_failures = 0
        self._epoch += 1
        return True

    def _declare(self, s: zenoh.Session) -> None:
        self._transport_events = s.info.declare_transport_events_listener(
            zenoh.handlers.FifoChannel(256))
        block, drop = zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP
        self._publishers = {
            "alarm": s.declare_publisher(self.key("alarm"), encoding=_JSON, congestion_control=block,
                                         priority=zenoh.Priority.INTERACTIVE_HIGH),
            "config": s.declare_publisher(self.key("config"), encoding=_JSON, congestion_control=block,
                                          priority=zenoh.Priority.INTERACTIVE_HIGH),
            "state": s.declare_publisher(self.key("state"), encoding=_JSON, congestion_control=drop,
                                         priority=zenoh.Priority.DATA),
            "objects": s.declare_publisher(self.key("objects"), encoding=_JSON, congestion_control=drop,
                                           priority=zenoh.Priority.DATA_LOW),
        }
        self._matching = [self._publishers[t].declare_matching_listener(zenoh.handlers.FifoChannel(64))
                          for t in RELIABLE_TOPICS]
        token = s.liveliness().declare_token(self.base)
        self._declared = [token]
        if self._services is not None:
            for suffix, answer in (("config", self._answer_config), ("events", self._answer_events)):
                q = s.declare_queryable(f"{self.base}/{suffix}", zenoh.handlers.FifoChannel(256))
                self._declared.append(q)
                t = threading.Thread(target=self._serve, args=(q.handler, answer),
                                     name=f"zenoh-{suffix}", daemon=True)
                t.start()
                self._workers.append(t)

    def _monitor_loop(self) -> None:
        backoff = self.retry_s[0]
        next_open = time.monotonic() + backoff
        while not self._stop_evt.wait(self.poll_s):
            if self._session is None:
                if time.monotonic() >= next_open:
                    if not self._open_session():
                        backoff = min(backoff * 2, self.retry_s[1])
                        next_open = time.monotonic() + backoff
                    else:
                        backoff = self.retry_s[0]
                continue
            try:
                self._poll()
            except Exception:
                log.exception("zenoh: monitor")

    def _poll(self) -> None:
        listener = self._transport_events
        while listener is not None:
            ev = listener.try_recv()
            if ev is None:
                break
            if ev.kind == zenoh.SampleKind.DELETE:
                self._epoch += 1
        matched = False
        for ml in self._matching:
            while True:
                status = ml.try_recv()
                if status is None:
                    break
                matched = matched or status.matching
        if matched and self._was_connected:
            self._notify()                       # a subscriber appeared: pending can go out
        now = self.connected()
        if now != self._was_connected:
            self._was_connected = now
            if now:
                log.info("zenoh: connected (%s)", self._peers_text())
                self._notify()
            else:
                self._epoch += 1
                log.warning("zenoh: disconnected; reliable events wait in the outbox")

    def _notify(self) -> None:
        cb = self.on_reconnect
        if cb is not None:
            try:
                cb()
            except Exception:
                log.exception("zenoh: on_reconnect")

    def has_subscribers(self, topic: str) -> bool:
        """Whether the session knows a subscriber (collector, storage) for a reliable topic."""
        pub = self._publishers.get(topic)
        try:
            return pub is not None and bool(pub.matching_status.matching)
        except Exception:
            return False

    def _peers_text(self) -> str:
        s = self._session
        if s is None:
            return "no session"
        try:
            return (f"routers {[str(z) for z in s.info.routers_zid()]}, "
                    f"peers {[str(z) for z in s.info.peers_zid()]}")
        except Exception:
            return "?"

    def connected(self) -> bool:
        s = self._session
        if s is None:
            return False
        try:
            if s.info.routers_zid():
                return True
            return self.section.mode == "peer" and bool(s.info.peers_zid())
        except Exception:
            return False

    def stop(self) -> None:
        """Undeclare everything and close the session; idempotent and bounded."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            self._stop_evt.set()
        atexit.unregister(self.stop)
        if self._monitor is not None:
            self._monitor.join(5.0)
        with self._lock:
            session, self._session = self._session, None
        if session is not None:
            self._close(session)
        for t in self._workers:
            t.join(1.0)

    def _close(self, session: zenoh.Session) -> None:
        for d in self._declared + self._matching:
            try:
                d.undeclare()
            except Exception:
                pass
        self._declared = []
        self._matching = []
        for p in self._publishers.values():
            try:
                p.undeclare()
            except Exception:
                pass
        self._publishers = {}
        if self._transport_events is not None:
            try:
                self._transport_events.undeclare()
            except Exception:
                pass
            self._transport_events = None
        try:
            session.close()
        except Exception:
            log.exception("zenoh: closing the session")

    # -- publishing ------------------------------------------------------------------------------
    def publish(self, topic: str, payload: dict[str, Any] | bytes,
                attachment: dict[str, Any] | None = None) -> bool:
        session = self._session
        if session is None or not self.connected():
            return False
        try:
            if isinstance(payload, (bytes, bytearray, memoryview)):
                data = bytes(payload)
                enc = _JPEG if topic.startswith("snapshot/") else zenoh.Encoding.ZENOH_BYTES
            else:
                if "schema" not in payload:
                    payload = {"schema": TOPIC_SCHEMAS.get(topic, f"towerwatch.{topic.split('/')[0]}/1"),
                               **payload}
                data, enc = to_json(payload).encode(), _JSON
            att = to_json(attachment).encode() if attachment is not None else None
            pub = self._publishers.get(topic)
            if topic in RELIABLE_TOPICS and not (pub is not None and pub.matching_status.matching):
                return False                     # zenoh would drop it locally: keep it pending
            if pub is not None:
                pub.put(data, attachment=att)
            else:
                session.put(self.key(topic), data, encoding=enc, attachment=att,
                            congestion_control=zenoh.CongestionControl.DROP,
                            priority=zenoh.Priority.DATA_LOW)
            return True
        except Exception as exc:
            now = time.monotonic()
            if now - self._last_publish_error > 60.0:
                self._last_publish_error = now
                log.warning("zenoh: publish %s failed: %s", topic, exc)
            return False

    # -- answering -------------------------------------------------------------------------------
    def _serve(self, handler: Any, answer: Callable[[Any], None]) -> None:
        while True:
            try:
                query = handler.recv()
            except Exception:                    # channel closed: queryable undeclared
                return
            try:
                with query:
                    answer(query)
            except Exception:
                log.exception("zenoh: answering %s", query.selector)

    @staticmethod
    def _err(query: Any, message: str, problems: list[str] | None = None) -> None:
        body = {"schema": ERROR_SCHEMA, "error": message, "problems": problems or [message]}
        query.reply_err(to_json(body).encode(), encoding=_JSON)

    def _answer_config(self, query: Any) -> None:
        services = self._services
        assert services is not None
        key = f"{self.base}/config"
        raw = query.payload.to_bytes() if query.payload is not None else b""
        if not raw.strip():
            body = {"schema": CONFIG_SCHEMA, "config": services.get_config()}
            query.reply(key, to_json(body).encode(), encoding=_JSON)
            return
        if str(query.key_expr) != key:
            self._err(query, f"a config change must name one unit exactly ({key}), not "
                             f"{query.key_expr}")
            return
        if len(raw) > MAX_REQUEST_BYTES:
            self._err(query, f"request of {len(raw)} bytes is over the {MAX_REQUEST_BYTES} byte limit")
            return
        try:
            changes = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            self._err(query, f"not valid JSON: {exc}")
            return
        if not isinstance(changes, dict) or not changes:
            self._err(query, 'expected a JSON object of changes, e.g. {"alarm.raise_s": 1.0}')
            return
        try:
            new = services.set_config(changes, source="zenoh")
        except ConfigError as exc:
            self._err(query, str(exc), exc.problems)
            return
        except Exception as exc:                 # never leave the caller waiting for a timeout
            log.exception("zenoh: config set failed")
            self._err(query, f"internal error: {exc}")
            return
        query.reply(key, to_json({"schema": CONFIG_SCHEMA, "config": new}).encode(), encoding=_JSON)

    def _answer_events(self, query: Any) -> None:
        services = self._services
        assert services is not None
        params = _parse_parameters(str(query.selector))
        try:
            since = int(params.get("since", "0") or 0)
            limit = int(params.get("limit", str(EVENTS_DEFAULT_LIMIT)) or EVENTS_DEFAULT_LIMIT)
            if since < 0 or not 1 <= limit <= EVENTS_MAX_LIMIT:
                raise ValueError
        except ValueError:
            self._err(query, f"events: expected ?since=N (N >= 0);limit=M (1..{EVENTS_MAX_LIMIT}), "
                             f"got {str(query.selector).partition('?')[2]!r}")
            return
        events = services.events_since(since, limit + 1)
        more = len(events) > limit
        events = events[:limit]
        next_since = int(events[-1].get("seq", since)) if events else since
        meta = {"schema": EVENTS_SCHEMA, "count": len(events), "since": since,
                "next_since": next_since, "more": more}
        query.reply(f"{self.base}/events", to_json(events).encode(), encoding=_JSON,
                    attachment=to_json(meta).encode())
