"""The operator's end of the fleet's key space (docs/fleet.md): many units behind Zenoh routers.

``FleetMonitor`` follows every unit under a key expression: liveliness tokens (online/offline,
with history, so units already up are seen at once), ``state`` (level, nearest hazard, faults,
fps, links) and ``alarm`` / ``config/change`` (the last event). ``get_config`` and
``set_config`` read and change the configuration of one unit or of every unit a key expression
matches. The unit's end of the same key space is ``comms/zenoh_link.py``; the command lines over
this module (``towerwatch monitor``, ``remote-config``, ``status``) are in firmware_host.

A unit refuses a change sent on a wildcard selector (so nobody changes a fleet by accident on
the wire), so ``set_config`` first lists the units the expression matches (their liveliness
tokens), then sends one exact ``{unit}/config`` get with the JSON changes to each, all at once,
and collects the replies within one bounded timeout: per unit the new config, or the reason it
refused, or "no reply".

Like the unit's link, nothing here hands a Python callback to zenoh (FIFO channels only, drained
by the caller), so a session that is not closed cannot hang the interpreter at exit; every
command still closes its session in ``finally``.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import zenoh

from pipeline.finite import finite_or_none
from pipeline.schema import ConfigError
from pipeline.unit_config import ZenohSection, ZenohTls, lookup

from .zenoh_link import zenoh_config

FLEET_SCHEMA = "towerwatch.fleet/1"
DEFAULT_PREFIX = "towerwatch"
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
STALE_S = 5.0                 # a unit online whose last state is older than this is "stale"


# -- sessions -------------------------------------------------------------------------------------
def session_config(connect: Iterable[str], *, mode: str = "client", tls_ca: str = "",
                   tls_cert: str = "", tls_key: str = "", user: str = "", password: str = "",
                   extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The zenoh config (JSON) of an operator's session: client (or peer) mode, multicast
    scouting and gossip off, explicit endpoints; TLS / mutual TLS / user-password as on a unit
    (the same mapping, ``comms.zenoh_link.zenoh_config``, so the same refusals: TLS with a
    plain ``tcp/`` endpoint is an error). Raises ConfigError."""
    endpoints = tuple(connect) or (DEFAULT_CONNECT,)
    if mode not in ("client", "peer"):
        raise ConfigError([f"--mode: expected client or peer, got {mode!r}"])
    if bool(tls_cert) != bool(tls_key):
        raise ConfigError(["--tls-cert and --tls-key go together (mutual TLS), give both or neither"])
    section = ZenohSection(enabled=True, mode=mode, connect=endpoints, scouting=False,
                           user=user, password=password,
                           tls=ZenohTls(enabled=bool(tls_ca), root_ca=tls_ca, cert=tls_cert, key=tls_key))
    return zenoh_config(section, Path, extra)


def open_session(config: dict[str, Any]) -> zenoh.Session:
    """Open it; a router that does not answer is a ConnectionError naming the endpoints."""
    try:
        return zenoh.open(zenoh.Config.from_json5(json.dumps(config)))
    except zenoh.ZError as exc:
        where = ", ".join(config.get("connect", {}).get("endpoints", []))
        raise ConnectionError(f"cannot open a zenoh session to {where}: {str(exc).split(' at ')[0]}") from None


def unit_expr(text: str, prefix: str = DEFAULT_PREFIX) -> str:
    """A key expression of units (their liveliness tokens ``{prefix}/{site}/{unit}``).
    ``demo-110/cam01``, ``demo-110/*`` and ``**`` get the prefix; ``towerwatch/demo-110/*``
    is taken as it is; a trailing ``/config`` or ``/state`` is dropped. Raises ValueError."""
    key = text.strip().strip("/")
    for suffix in ("/config", "/state"):
        if key.endswith(suffix):
            key = key[: -len(suffix)]
    prefix = prefix.strip("/")
    if not key:
        raise ValueError("empty unit key expression")
    if not (key == prefix or key.startswith(prefix + "/")):
        key = f"{prefix}/{key}"
    try:
        return str(zenoh.KeyExpr.autocanonize(key))
    except Exception as exc:
        raise ValueError(f"{text!r} is not a valid key expression: {str(exc).split(' at ')[0]}") from None


def is_wild(key: str) -> bool:
    return "*" in key


def list_units(session: zenoh.Session, expr: str, timeout: float = 2.0) -> list[str]:
    """The units whose liveliness token matches ``expr`` right now (sorted)."""
    keys = set()
    for reply in session.liveliness().get(expr, timeout=timeout):
        if reply.ok is not None:
            keys.add(str(reply.ok.key_expr))
    return sorted(keys)


def decode_json(payload: Any) -> Any:
    raw = payload.to_bytes() if payload is not None else b""
    try:
        return json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        return raw.decode("utf-8", "replace")


def _error_text(body: Any) -> str:
    if isinstance(body, dict):
        return str(body.get("error") or body)
    text = str(body)
    return "timeout (the unit did not answer in time)" if text == "Timeout" else text


# -- the monitor ----------------------------------------------------------------------------------
@dataclass
class UnitRow:
    """What the monitor knows of one unit."""

    key: str
    online: bool | None = None            # liveliness: True/False; None = never saw a token
    online_change: float | None = None    # local time of the last online/offline change
    level: str | None = None
    nearest_m: float | None = None
    nearest_class: str | None = None
    faults: list[str] = field(default_factory=list)
    fps: float | None = None
    links: dict[str, Any] = field(default_factory=dict)
    storage_ok: bool | None = None
    state_time: float | None = None       # the unit's own time stamp of its last state
    state_rx: float | None = None         # local time the last state arrived
    states: int = 0
    last_event: dict[str, Any] | None = None

    @property
    def site(self) -> str:
        parts = self.key.split("/")
        return parts[-2] if len(parts) >= 2 else ""

    @property
    def unit(self) -> str:
        return self.key.split("/")[-1]

    def state_age(self, now: float) -> float | None:
        return None if self.state_rx is None else max(0.0, now - self.state_rx)

    def stale(self, now: float, stale_s: float = STALE_S) -> bool:
        """Online, but no state for ``stale_s`` (since the last one, or since it came online)."""
        ref = self.state_rx if self.state_rx is not None else self.online_change
        return bool(self.online) and (ref is None or now - ref > stale_s)

    def waiting(self, now: float, stale_s: float = STALE_S) -> bool:
        """Just came online and has not sent its first state yet (not worth a line)."""
        return bool(self.online) and self.states == 0 and not self.stale(now, stale_s)

    def status_word(self, now: float, stale_s: float = STALE_S) -> str:
        if self.online is False:
            return "OFFLINE"
        if self.online is None:
            return "NO TOKEN"
        return "STALE" if self.stale(now, stale_s) else "ONLINE"

    def as_dict(self, now: float, stale_s: float = STALE_S) -> dict[str, Any]:
        age = self.state_age(now)
        return {"unit": self.key, "site_id": self.site, "unit_id": self.unit,
                "online": self.online, "status": self.status_word(now, stale_s),
                "stale": self.stale(now, stale_s), "level": self.level,
                "nearest": None if self.nearest_m is None and self.nearest_class is None else
                {"distance_m": self.nearest_m, "hazard_class": self.nearest_class},
                "faults": list(self.faults), "fps": self.fps, "links": self.links,
                "storage_ok": self.storage_ok, "state_time": self.state_time,
                "state_age_s": None if age is None else round(age, 3), "states": self.states,
                "last_event": self.last_event}

    def signature(self) -> tuple[Any, ...]:
        """What a change line is printed for (not the distance: it moves every frame)."""
        seq = (self.last_event or {}).get("seq")
        return (self.online, self.level, tuple(self.faults), self.nearest_class, seq,
                self.states > 0)


def _level_of(state: dict[str, Any]) -> str | None:
    for k in ("unit_level_name", "level"):
        v = state.get(k)
        if isinstance(v, str) and v:
            return v
    v = state.get("unit_level")
    return None if v is None else str(v)


class FleetMonitor:
    """Follows the units under ``key`` (a key expression of their liveliness tokens, e.g.
    ``towerwatch/**`` or ``towerwatch/demo-110/*``). Call ``poll()`` often (it drains the
    channels and returns the units that changed); ``close()`` undeclares everything (the
    session stays the caller's)."""

    def __init__(self, session: zenoh.Session, key: str = f"{DEFAULT_PREFIX}/**", *,
                 clock: Callable[[], float] = time.time, stale_s: float = STALE_S):
        self.session = session
        self.key = key
        self.clock = clock
        self.stale_s = stale_s
        self.units: dict[str, UnitRow] = {}
        # Ring channels: a monitor that stalls (a paused terminal) drops its own oldest samples
        # instead of blocking zenoh's receive thread, which could hold up the router's
        # congestion-controlled (BLOCK) alarm traffic for everyone.
        ring = zenoh.handlers.RingChannel
        self._subs: list[tuple[str, Any]] = []
        try:
            self._live = session.liveliness().declare_subscriber(key, ring(16384), history=True)
            for suffix in ("state", "alarm", "config/change"):
                self._subs.append((suffix, session.declare_subscriber(f"{key}/{suffix}", ring(16384))))
        except Exception:
            self.close()
            raise

    def close(self) -> None:
        for d in [getattr(self, "_live", None), *(s for _, s in self._subs)]:
            if d is not None:
                try:
                    d.undeclare()
                except Exception:
                    pass
        self._subs = []
        self._live = None

    def __enter__(self) -> "FleetMonitor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def row(self, key: str) -> UnitRow:
        r = self.units.get(key)
        if r is None:
            r = self.units[key] = UnitRow(key)
        return r

    def seed(self, timeout: float = 2.0) -> set[str]:
        """Ask the routers which tokens exist now (bounded); the units it found."""
        found = set(list_units(self.session, self.key, timeout))
        now = self.clock()
        for k in found:
            r = self.row(k)
            if r.online is not True:
                r.online, r.online_change = True, now
        return found

    def poll(self) -> set[str]:
        changed: set[str] = set()
        now = self.clock()
        live = self._live
        while live is not None:
            s = live.try_recv()
            if s is None:
                break
            r = self.row(str(s.key_expr))
            up = s.kind == zenoh.SampleKind.PUT
            if r.online is not up:
                r.online, r.online_change = up, now
                changed.add(r.key)
        for suffix, sub in self._subs:
            while True:
                s = sub.try_recv()
                if s is None:
                    break
                k = str(s.key_expr)
                if not k.endswith("/" + suffix):
                    continue
                unit = k[: -len(suffix) - 1]
                body = decode_json(s.payload)
                if not isinstance(body, dict):
                    continue
                r = self.row(unit)
                if suffix == "state":
                    self._take_state(r, body, now)
                else:
                    att = decode_json(s.attachment) if s.attachment is not None else None
                    resent = isinstance(att, dict) and att.get("resent") is True
                    if not self._take_event(r, suffix, body, resent):
                        continue
                changed.add(unit)
        return changed

    @staticmethod
    def _take_state(r: UnitRow, st: dict[str, Any], now: float) -> None:
        r.states += 1
        r.state_rx = now
        r.state_time = finite_or_none(st.get("time"))
        r.level = _level_of(st)
        near = st.get("nearest")
        if isinstance(near, dict):
            r.nearest_m = finite_or_none(near.get("distance_m"))
            r.nearest_class = near.get("hazard_class")
        else:
            r.nearest_m = r.nearest_class = None
        faults = st.get("faults")
        r.faults = sorted(str(f) for f in faults) if isinstance(faults, list) else []
        fps = st.get("fps")
        if fps is None and isinstance(st.get("health"), dict):
            fps = st["health"].get("fps")
        r.fps = finite_or_none(fps)
        comms = st.get("comms") if isinstance(st.get("comms"), dict) else {}
        r.links = comms.get("links") if isinstance(comms.get("links"), dict) else {}
        r.storage_ok = comms.get("storage_ok")
        seq, last = st.get("last_event_seq"), (r.last_event or {}).get("seq")
        if isinstance(seq, int) and (not isinstance(last, int) or seq > last):
            r.last_event = {"kind": "alarm", "seq": seq, "time": st.get("last_event_time")}

    @staticmethod
    def _take_event(r: UnitRow, suffix: str, ev: dict[str, Any], resent: bool = False) -> bool:
        seq = ev.get("seq")
        last = (r.last_event or {}).get("seq")
        if resent and isinstance(seq, int) and isinstance(last, int) and seq <= last:
            return False                      # a resend of one already shown (at-least-once)
        if suffix == "alarm":
            r.last_event = {"kind": "alarm", "seq": seq, "time": ev.get("time"), "level": ev.get("level"),
                            "hazard_class": ev.get("hazard_class"), "distance_m": ev.get("distance_m"),
                            "track_id": ev.get("track_id"), "scope": ev.get("scope")}
        else:
            r.last_event = {"kind": "config", "seq": seq, "time": ev.get("time"), "source": ev.get("source"),
                            "keys": sorted((ev.get("changes") or {}).keys())}
        return True

    def rows(self) -> list[UnitRow]:
        return [self.units[k] for k in sorted(self.units)]

    def complete(self) -> bool:
        """Every unit seen online has sent a state."""
        return all(r.states > 0 for r in self.units.values() if r.online)

    def snapshot(self) -> dict[str, Any]:
        now = self.clock()
        rows = self.rows()
        return {"schema": FLEET_SCHEMA, "time": now, "key": self.key,
                "counts": {"units": len(rows), "online": sum(1 for r in rows if r.online),
                           "offline": sum(1 for r in rows if r.online is False),
                           "with_faults": sum(1 for r in rows if r.faults),
                           "alarming": sum(1 for r in rows if r.level not in (None, "NONE"))},
                "units": [r.as_dict(now, self.stale_s) for r in rows]}


# -- rendering ------------------------------------------------------------------------------------


# -- remote configuration -------------------------------------------------------------------------
@dataclass
class UnitReply:
    unit: str
    status: str                          # "applied" | "refused" | "no_reply" | "ok" (a read)
    config: dict[str, Any] | None = None
    error: str | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.status in ("applied", "ok")

    def as_dict(self, keys: Iterable[str] = (), full: bool = False) -> dict[str, Any]:
        d: dict[str, Any] = {"unit": self.unit, "ok": self.ok, "status": self.status}
        if self.error is not None:
            d["error"] = self.error
            d["problems"] = self.problems
        if self.config is not None:
            keys = list(keys)
            if keys:
                d["values"] = {k: lookup(self.config, k) for k in keys}
            if full or not keys:
                d["config"] = self.config
        return d




def _collect(pending: dict[str, Any]) -> dict[str, list[Any]]:
    """The replies of gets issued together (each bounded by its own timeout)."""
    return {unit: list(replies) for unit, replies in pending.items()}


def _reply_of(unit: str, replies: list[Any], ok_status: str) -> UnitReply:
    for r in replies:
        if r.ok is not None:
            body = decode_json(r.ok.payload)
            cfg = body.get("config") if isinstance(body, dict) else None
            return UnitReply(unit, ok_status, config=cfg if isinstance(cfg, dict) else None)
    for r in replies:
        if r.err is not None:
            body = decode_json(r.err.payload)
            text = _error_text(body)
            if text.startswith("timeout"):
                return UnitReply(unit, "no_reply", error=text)
            problems = body.get("problems") if isinstance(body, dict) else None
            return UnitReply(unit, "refused", error=text,
                             problems=[str(p) for p in problems] if isinstance(problems, list) else [text])
    return UnitReply(unit, "no_reply", error="no reply (the unit has no config queryable, or did not answer)")


def set_config(session: zenoh.Session, expr: str, changes: dict[str, Any], *, timeout: float = 5.0,
               discover_timeout: float = 2.0) -> list[UnitReply]:
    """Send ``changes`` to every unit ``expr`` matches (one exact get each, all at once); one
    UnitReply per unit, sorted. An exact unit key is tried even without a liveliness token."""
    units = list_units(session, expr, discover_timeout)
    if not is_wild(expr) and expr not in units:
        units.append(expr)
    payload = json.dumps(changes)
    pending = {u: session.get(f"{u}/config", payload=payload, encoding=zenoh.Encoding.APPLICATION_JSON,
                              timeout=timeout) for u in units}
    return [_reply_of(u, rs, "applied") for u, rs in sorted(_collect(pending).items())]


def get_config(session: zenoh.Session, expr: str, *, timeout: float = 5.0,
               discover_timeout: float = 2.0) -> list[UnitReply]:
    """The effective config of every unit ``expr`` matches: like ``set_config``, one exact
    ``{unit}/config`` get per unit (all at once), not one wildcard get, so it also works
    behind a router whose ACL lets the operator query each unit's own keys only."""
    units = list_units(session, expr, discover_timeout)
    if not is_wild(expr) and expr not in units:
        units.append(expr)
    pending = {u: session.get(f"{u}/config", timeout=timeout) for u in units}
    return [_reply_of(u, rs, "ok") for u, rs in sorted(_collect(pending).items())]
