"""`towerwatch status`: the health of a running unit, read back over Zenoh (docs/fleet.md).

    towerwatch status --connect tcp/HOST:7447 [--unit demo-110/cam01] [--json] [--timeout S]

It waits (bounded) for the unit's next ``state`` sample (published about once a second), reads
its effective ``config`` and its liveliness token, and prints: level, faults, fps, per-stage
times, capture-to-publish latency, memory and file descriptors, temperatures, the camera
source, the links and their backlog, the nearest hazard, the last event, thresholds and the
alarm settings in force. ``--unit`` may be a key expression (``demo-110/*``): one report per
unit. Without it, every unit that is online under the prefix.

Exit status: 0 every unit answered with a state and reports no fault; 1 a unit is offline, sent
no state in time, or reports faults (or its outbox storage failing); 2 bad options or no router.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, TextIO

import zenoh

from comms.fleet_client import DEFAULT_PREFIX, decode_json, is_wild, list_units, unit_expr
from pipeline.schema import ConfigError

from .monitor import add_connection_options, connect_from_args

STATUS_SCHEMA = "towerwatch.status/1"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="health of a running unit, read over Zenoh",
                       description="Read a running unit's state and config back over Zenoh and print "
                                   "its health: fps, stage times, latency, memory, temperatures, faults, links.")
    p.add_argument("--unit", default=None, metavar="SITE/UNIT",
                   help=f"the unit (demo-110/cam01, or a key expression such as 'demo-110/*'); "
                        f"default: every unit online under --prefix ({DEFAULT_PREFIX})")
    p.add_argument("--timeout", type=float, default=3.0,
                   help="seconds to wait for the state and config (default 3; state comes at ~1 Hz)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    add_connection_options(p)
    p.set_defaults(func=run)


def read_status(session: zenoh.Session, expr: str, timeout: float = 3.0) -> list[dict[str, Any]]:
    """For each unit ``expr`` matches: {"unit", "online", "state", "state_age_s", "config",
    "config_error"}. Lists the units first (liveliness), then subscribes to each one's exact
    ``state`` key and reads each one's ``config`` (exact keys work behind a per-unit ACL), and
    waits until every unit sent a state, or ``timeout``."""
    end = time.monotonic() + max(0.0, timeout)
    online = set(list_units(session, expr, min(2.0, max(0.2, timeout))))
    units = sorted(online | ({expr} if not is_wild(expr) else set()))
    subs: dict[str, Any] = {}
    states: dict[str, tuple[dict[str, Any], float]] = {}
    configs: dict[str, Any] = {}
    errors: dict[str, str] = {}
    try:
        for u in units:
            subs[u] = session.declare_subscriber(f"{u}/state", zenoh.handlers.RingChannel(16))
        pending = {u: session.get(f"{u}/config", timeout=max(0.1, end - time.monotonic()))
                   for u in units}
        while True:
            for u, sub in subs.items():
                while True:
                    s = sub.try_recv()
                    if s is None:
                        break
                    body = decode_json(s.payload)
                    if isinstance(body, dict):
                        states[u] = (body, time.monotonic())
            if all(u in states for u in units) or time.monotonic() >= end:
                break
            time.sleep(0.05)
        for u, replies in pending.items():
            for r in replies:
                if r.ok is not None:
                    body = decode_json(r.ok.payload)
                    configs[u] = body.get("config") if isinstance(body, dict) else body
                elif r.err is not None:
                    errors[u] = str(decode_json(r.err.payload))
    finally:
        for sub in subs.values():
            try:
                sub.undeclare()
            except Exception:
                pass
    now = time.monotonic()
    out = []
    for u in units:
        st = states.get(u)
        out.append({"unit": u, "online": u in online, "state": st[0] if st else None,
                    "state_age_s": round(now - st[1], 3) if st else None,
                    "config": configs.get(u),
                    "config_error": None if u in configs else errors.get(u, "no config reply")})
    return out


def problems_of(report: dict[str, Any]) -> list[str]:
    out = []
    if not report["online"]:
        out.append("offline (no liveliness token)")
    st = report["state"]
    if st is None:
        out.append("no state received in time")
        return out
    faults = st.get("faults") or []
    if faults:
        out.append("faults: " + ",".join(map(str, faults)))
    comms = st.get("comms") if isinstance(st.get("comms"), dict) else {}
    if comms.get("storage_ok") is False:
        out.append("outbox storage failing")
    return out


def _ms(v: Any) -> str:
    return "-" if not isinstance(v, (int, float)) else f"{v:.0f} ms" if v >= 10 else f"{v:.1f} ms"


def _val(v: Any, unit: str = "", fmt: str = "{:.1f}") -> str:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return "-" if v is None else str(v)
    return fmt.format(v) + unit


def _utc(t: Any) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t)) if isinstance(t, (int, float)) else "-"


def format_report(report: dict[str, Any]) -> str:
    st = report["state"] or {}
    health = st.get("health") if isinstance(st.get("health"), dict) else {}
    probs = problems_of(report)
    level = st.get("unit_level_name") or st.get("level") or "-"
    head = f"{report['unit']}  {'ONLINE' if report['online'] else 'OFFLINE'}  level {level}  " \
           f"{'OK' if not probs else 'PROBLEM: ' + '; '.join(probs)}"
    lines = [head]

    def row(name: str, text: str) -> None:
        lines.append(f"  {name:<11}{text}")

    if report["state"] is None:
        row("state", "none received (is the unit running and publishing? state comes at ~1 Hz)")
    else:
        row("state", f"{report['state_age_s']:.1f} s old (unit clock {_utc(st.get('time'))}), "
                     f"uptime {_val(health.get('uptime_s'), ' s', '{:.0f}')}, "
                     f"frames {_val(health.get('frames'), '', '{:.0f}')}")
        row("faults", ", ".join(map(str, st.get("faults") or [])) or "none")
        fps = st.get("fps", health.get("fps"))
        lat = st.get("latency_ms") or health.get("latency_ms") or {}
        row("fps", f"{_val(fps)}   latency p50 {_ms(lat.get('p50'))}  p90 {_ms(lat.get('p90'))}  "
                   f"p99 {_ms(lat.get('p99'))}  max {_ms(lat.get('max'))}")
        stages = health.get("stages") or {}
        if stages:
            row("stages", "  ".join(f"{n} {_ms(s.get('median_ms'))}/{_ms(s.get('p90_ms'))}"
                                    for n, s in stages.items() if isinstance(s, dict)) + "  (median/p90)")
        row("memory", f"rss {_val(health.get('rss_mb'), ' MB', '{:.0f}')}, "
                      f"{_val(health.get('open_fds'), '', '{:.0f}')} open fds")
        temps = st.get("temperatures") or {}
        row("temps", f"cpu {_val(temps.get('cpu_c', health.get('cpu_temp_c')), ' C', '{:.0f}')}, "
                     f"camera {_val(temps.get('camera_c'), ' C', '{:.0f}')}")
        src = st.get("source") if isinstance(st.get("source"), dict) else None
        if src:
            row("source", f"{'connected' if src.get('connected') else 'NOT connected'}, "
                          f"{src.get('frames')} frames, {src.get('drops')} drops, {src.get('reconnects')} reconnects")
        comms = st.get("comms") if isinstance(st.get("comms"), dict) else {}
        links = comms.get("links") or {}
        if links or comms:
            text = ", ".join(f"{n} {'connected' if v.get('connected') else 'DOWN'} ({v.get('pending', 0)} pending)"
                             for n, v in links.items() if isinstance(v, dict)) or "none"
            storage = comms.get("storage_ok")
            row("links", text + ("; storage ok" if storage else "; STORAGE FAILING" if storage is False else ""))
        near = st.get("nearest")
        if isinstance(near, dict):
            row("nearest", f"{_val(near.get('distance_m'), ' m', '{:.2f}')} {near.get('hazard_class') or ''} "
                           f"(track {near.get('track_id')}, {near.get('element')})".replace("  ", " "))
        else:
            row("nearest", "no hazard tracked")
        if st.get("last_event_seq") is not None:
            row("last event", f"#{st.get('last_event_seq')} at {_utc(st.get('last_event_time'))}")
        th = st.get("thresholds_m")
        if isinstance(th, dict):
            rule = st.get("rule") if isinstance(st.get("rule"), dict) else {}
            text = "  ".join(f"{name} {_val(th.get(name.lower()), ' m', '{:.2f}')}"
                             for name in ("ALARM", "WARNING", "NOTICE"))
            if rule:
                text += f"  rule {rule.get('id')}{'' if rule.get('verified', True) else ' (NOT verified)'}"
            row("thresholds", text)
    cfg = report["config"]
    if isinstance(cfg, dict):
        alarm = cfg.get("alarm") if isinstance(cfg.get("alarm"), dict) else {}
        row("config", " ".join(f"alarm.{k}={json.dumps(v)}" for k, v in alarm.items() if not isinstance(v, dict))
            or "(no alarm section)")
    else:
        row("config", f"not read: {report['config_error']}")
    return "\n".join(lines)


def run(args: argparse.Namespace, out: TextIO | None = None) -> int:
    out = out or sys.stdout
    try:
        expr = unit_expr(args.unit or "**", args.prefix)
        session = connect_from_args(args)
    except (ConfigError, ConnectionError, OSError, ValueError) as exc:
        print(f"status: {exc}", file=sys.stderr)
        return 2
    try:
        reports = read_status(session, expr, args.timeout)
    finally:
        session.close()
    for r in reports:
        r["problems"] = problems_of(r)
        r["healthy"] = not r["problems"]
    if args.json:
        print(json.dumps({"schema": STATUS_SCHEMA, "time": time.time(), "unit": expr, "units": reports},
                         indent=2), file=out)
    else:
        if not reports:
            print(f"no unit matches {expr} (none online; check --connect and --unit)", file=out)
        print("\n\n".join(format_report(r) for r in reports), file=out)
    return 0 if reports and all(r["healthy"] for r in reports) else 1
