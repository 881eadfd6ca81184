"""`towerwatch monitor` and `towerwatch remote-config`: the fleet seen from the utility's side
(docs/fleet.md), over the operator's client in comms/fleet_client.py.

    towerwatch monitor --connect tcp/HOST:7447 [--key 'towerwatch/**'] [--once] [--json] [--duration S]
    towerwatch remote-config get --connect … --unit 'towerwatch/demo-110/*' [KEY …]
    towerwatch remote-config set --connect … --unit 'towerwatch/demo-110/*' alarm.raise_s=1.5 …

Every command closes its session in ``finally``.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, TextIO

import zenoh

from comms.fleet_client import (DEFAULT_CONNECT, DEFAULT_PREFIX, STALE_S, FleetMonitor, UnitReply, UnitRow,
                                get_config, lookup, open_session, session_config, set_config, unit_expr)
from pipeline.schema import ConfigError

FLEET_CONFIG_SCHEMA = "towerwatch.fleet_config/1"


def _fmt_time(t: Any) -> str:
    if not isinstance(t, (int, float)):
        return "-"
    return time.strftime("%H:%M:%S", time.gmtime(t))


def _event_text(ev: dict[str, Any] | None) -> str:
    if not ev:
        return "-"
    if ev.get("kind") == "config":
        return f"#{ev.get('seq')} config {','.join(ev.get('keys') or [])} {_fmt_time(ev.get('time'))}"
    bits = [f"#{ev.get('seq')}"]
    if ev.get("level"):
        bits.append(str(ev["level"]))
    if ev.get("hazard_class"):
        bits.append(str(ev["hazard_class"]))
    if isinstance(ev.get("distance_m"), (int, float)):
        bits.append(f"{ev['distance_m']:.1f}m")
    bits.append(_fmt_time(ev.get("time")))
    return " ".join(bits)


def _links_text(r: UnitRow) -> str:
    down = [n for n, v in r.links.items() if isinstance(v, dict) and not v.get("connected")]
    pending = sum(int(v.get("pending") or 0) for v in r.links.values() if isinstance(v, dict))
    bits = [f"down:{','.join(down)}" if down else ("ok" if r.links else "-")]
    if pending:
        bits.append(f"pend {pending}")
    if r.storage_ok is False:
        bits.append("STORAGE!")
    return " ".join(bits)


COLUMNS = ("UNIT", "STATUS", "LEVEL", "NEAREST", "CLASS", "FAULTS", "FPS", "LINKS", "LAST EVENT", "AGE")


def table_rows(rows: list[UnitRow], now: float, stale_s: float = STALE_S) -> list[tuple[str, ...]]:
    out = []
    for r in rows:
        age = r.state_age(now)
        out.append((f"{r.site}/{r.unit}", r.status_word(now, stale_s), r.level or "-",
                    "-" if r.nearest_m is None else f"{r.nearest_m:.1f} m", r.nearest_class or "-",
                    ",".join(r.faults) or "-", "-" if r.fps is None else f"{r.fps:.1f}",
                    _links_text(r), _event_text(r.last_event), "-" if age is None else f"{age:.0f}s"))
    return out


def render_table(mon: FleetMonitor) -> str:
    now = mon.clock()
    body = table_rows(mon.rows(), now, mon.stale_s)
    widths = [max(len(h), *(len(row[i]) for row in body)) if body else len(h) for i, h in enumerate(COLUMNS)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(COLUMNS, widths)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in body]
    snap = mon.snapshot()["counts"]
    lines.append(f"{snap['units']} units: {snap['online']} online, {snap['offline']} offline, "
                 f"{snap['alarming']} above NONE, {snap['with_faults']} with faults "
                 f"({mon.key}, {time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime(now))} UTC)")
    return "\n".join(lines)


def change_line(r: UnitRow, now: float, stale_s: float = STALE_S) -> str:
    (name, status, level, near, cls, faults, fps, links, ev, _age), = table_rows([r], now, stale_s)
    stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(now))
    return (f"{stamp} {r.key} {status} level={level} nearest={near.replace(' ', '')} class={cls} "
            f"faults={faults} fps={fps} links={links.replace(' ', '_')} last={ev.replace(' ', '_')}")


def _flat_keys(changes: dict[str, Any], base: str = "") -> list[str]:
    out = []
    for k, v in changes.items():
        key = f"{base}.{k}" if base else k
        out += _flat_keys(v, key) if isinstance(v, dict) and v else [key]
    return out


def parse_changes(items: Iterable[str], json_text: str | None = None) -> dict[str, Any]:
    """``alarm.raise_s=1.5 alarm.enabled=true`` (values are JSON, else strings) and/or a JSON
    object, into one dict of changes. Raises ValueError."""
    changes: dict[str, Any] = {}
    if json_text:
        try:
            obj = json.loads(json_text)
        except ValueError as exc:
            raise ValueError(f"--changes is not valid JSON: {exc}") from None
        if not isinstance(obj, dict):
            raise ValueError("--changes must be a JSON object")
        changes.update(obj)
    for item in items:
        key, eq, raw = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise ValueError(f"expected KEY=VALUE (e.g. alarm.raise_s=1.5), got {item!r}")
        try:
            value: Any = json.loads(raw)
        except ValueError:
            value = raw
        changes[key] = value
    if not changes:
        raise ValueError("no changes given (e.g. alarm.raise_s=1.5)")
    return changes


# -- command line ---------------------------------------------------------------------------------
def add_connection_options(p: argparse.ArgumentParser) -> None:
    """--connect, --mode, --prefix, TLS and user/password: shared by monitor, status, config."""
    g = p.add_argument_group("zenoh connection")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"router endpoint, e.g. tcp/10.0.0.5:7447 or tls/zenoh1:7447; repeat for "
                        f"fail-over (default {DEFAULT_CONNECT})")
    g.add_argument("--mode", choices=("client", "peer"), default="client", help="session mode (default client)")
    g.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix of the units (default {DEFAULT_PREFIX})")
    g.add_argument("--tls-ca", default="", metavar="PEM", help="CA that signed the router's certificate (TLS)")
    g.add_argument("--tls-cert", default="", metavar="PEM", help="this client's certificate (mutual TLS)")
    g.add_argument("--tls-key", default="", metavar="PEM", help="this client's private key (mutual TLS)")
    g.add_argument("--user", default="", help="zenoh user (router usrpwd dictionary)")
    g.add_argument("--password-file", default="", metavar="FILE",
                   help="file holding the password (or env TOWERWATCH_ZENOH_PASSWORD)")


def connect_from_args(args: argparse.Namespace) -> zenoh.Session:
    """Open the session the options describe. Raises ConfigError / ConnectionError / OSError."""
    password = os.environ.get("TOWERWATCH_ZENOH_PASSWORD", "")
    if getattr(args, "password_file", ""):
        password = Path(args.password_file).read_text(encoding="utf-8").strip()
    cfg = session_config(args.connect or [DEFAULT_CONNECT], mode=args.mode, tls_ca=args.tls_ca,
                         tls_cert=args.tls_cert, tls_key=args.tls_key, user=args.user, password=password)
    return open_session(cfg)


def add_remote_config_options(p: argparse.ArgumentParser, *, json_flag: bool = True) -> None:
    """What ``remote-config get|set`` takes after its action; ``commands.config`` can call this to
    offer ``towerwatch config get|set`` (pass json_flag=False there: it has --json already)."""
    p.add_argument("--unit", default=None, metavar="KEYEXPR",
                   help="unit(s): towerwatch/demo-110/cam01, 'towerwatch/demo-110/*', 'demo-110/*', '**'")
    p.add_argument("--set", dest="set_kv", action="append", default=[], metavar="KEY=VALUE",
                   help="set: one change (repeatable; works anywhere among the options)")
    p.add_argument("--changes-json", default=None, metavar="JSON", help='set: changes as one JSON object, '
                   'e.g. \'{"alarm": {"raise_s": 1.5}}\' (with or instead of KEY=VALUE)')
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the replies (default 5)")
    p.add_argument("--expect", type=int, default=None, metavar="N",
                   help="fail unless at least N units answered (guards against a missing unit)")
    p.add_argument("--full", action="store_true", help="print/emit the whole config of every unit")
    if json_flag:
        p.add_argument("--json", action="store_true", help="machine-readable output")
    add_connection_options(p)


def register(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser("monitor", help="live table of the units behind a Zenoh router",
                       description="Follow many units through a Zenoh router: online/offline, level, "
                                   "nearest hazard, faults, fps, links, last event.")
    m.add_argument("--key", default=None, metavar="KEYEXPR",
                   help="units to follow (their liveliness tokens), default '<prefix>/**'")
    m.add_argument("--once", action="store_true",
                   help="collect for at most --duration seconds, print one snapshot, exit")
    m.add_argument("--json", action="store_true",
                   help="JSON: one document with --once, else one line per change")
    m.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (with --once: the most to wait, default 3)")
    m.add_argument("--stale-s", type=float, default=STALE_S,
                   help=f"an online unit without state for this long is STALE (default {STALE_S:g})")
    m.add_argument("--refresh-s", type=float, default=1.0,
                   help="table refresh period on a terminal (default 1)")
    add_connection_options(m)
    m.set_defaults(func=run)

    c = sub.add_parser("remote-config", help="read or change the config of units over Zenoh",
                       description="Read or change the alarm configuration of one unit or of every unit "
                                   "a key expression matches (each unit validates, applies live, persists).")
    actions = c.add_subparsers(dest="action", metavar="get|set", required=True)
    for name, text, kv_help in (
            ("get", "read the effective config", "keys to show (default: the alarm settings)"),
            ("set", "change settings (validated, applied live, persisted by each unit)",
             "dotted key = JSON value, e.g. alarm.raise_s=1.5")):
        a = actions.add_parser(name, help=text, description=text)
        a.add_argument("changes_kv", nargs="*", metavar="KEY=VALUE" if name == "set" else "KEY", help=kv_help)
        add_remote_config_options(a)
        a.set_defaults(func=run_remote)


def run(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """``towerwatch monitor``. 0: ran (with --once: at least one unit seen); 1: --once saw no
    unit; 2: bad options or no router."""
    out = out or sys.stdout
    try:
        key = unit_expr(args.key or "**", args.prefix)
        session = connect_from_args(args)
    except (ConfigError, ConnectionError, OSError, ValueError) as exc:
        print(f"monitor: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    restore = _on_sigterm(stop)
    try:
        with FleetMonitor(session, key, stale_s=args.stale_s) as mon:
            if args.once:
                return _once(mon, args, out)
            return _live(mon, args, out, stop)
    finally:
        restore()
        session.close()


def _on_sigterm(stop: threading.Event) -> Callable[[], None]:
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    old = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    return lambda: signal.signal(signal.SIGTERM, old)


def _once(mon: FleetMonitor, args: argparse.Namespace, out: TextIO) -> int:
    duration = 3.0 if args.duration is None else max(0.0, args.duration)
    end = time.monotonic() + duration
    mon.seed(timeout=min(2.0, max(0.2, duration)))
    settle = time.monotonic() + min(0.3, duration)
    while time.monotonic() < end:
        mon.poll()
        if time.monotonic() >= settle and mon.units and mon.complete():
            break
        time.sleep(0.05)
    mon.poll()
    if args.json:
        print(json.dumps(mon.snapshot(), indent=2), file=out)
    else:
        print(render_table(mon), file=out)
    return 0 if mon.units else 1


def _live(mon: FleetMonitor, args: argparse.Namespace, out: TextIO, stop: threading.Event) -> int:
    tty = hasattr(out, "isatty") and out.isatty() and not args.json
    end = None if args.duration is None else time.monotonic() + args.duration
    seen: dict[str, tuple[Any, ...]] = {}
    next_draw = 0.0
    try:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            changed = mon.poll()
            now = time.monotonic()
            if tty:
                if changed or now >= next_draw:
                    out.write("\x1b[H\x1b[2J" + render_table(mon) + "\n")
                    out.flush()
                    next_draw = now + args.refresh_s
            else:
                for r in mon.rows():
                    if r.waiting(mon.clock(), mon.stale_s):
                        continue
                    sig = r.signature() + (r.stale(mon.clock(), mon.stale_s),)
                    if seen.get(r.key) != sig:
                        seen[r.key] = sig
                        if args.json:
                            print(json.dumps(r.as_dict(mon.clock(), mon.stale_s)), file=out, flush=True)
                        else:
                            print(change_line(r, mon.clock(), mon.stale_s), file=out, flush=True)
            stop.wait(0.1)
    except KeyboardInterrupt:
        pass
    return 0


def run_remote(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """``towerwatch remote-config get|set`` (and ``config get|set`` when commands.config delegates).
    0: every unit answered and (set) applied it; 1: a unit refused or did not answer, none
    matched, or fewer than --expect answered; 2: bad options or no router."""
    out = out or sys.stdout
    action = args.action
    items = list(getattr(args, "changes_kv", None) or []) + list(getattr(args, "set_kv", None) or [])
    try:
        if not args.unit:
            raise ValueError("--unit KEYEXPR is required (e.g. 'towerwatch/demo-110/*')")
        expr = unit_expr(args.unit, args.prefix)
        changes = parse_changes(items, args.changes_json) if action == "set" else {}
        show_keys = _flat_keys(changes) if action == "set" else items
        session = connect_from_args(args)
    except (ConfigError, ConnectionError, OSError, ValueError) as exc:
        print(f"{getattr(args, 'command', None) or 'remote-config'} {action}: {exc}", file=sys.stderr)
        return 2
    try:
        if action == "set":
            replies = set_config(session, expr, changes, timeout=args.timeout)
        else:
            replies = get_config(session, expr, timeout=args.timeout)
    finally:
        session.close()
    answered = [r for r in replies if r.status != "no_reply"]
    good = [r for r in replies if r.ok]
    failed = not replies or len(good) != len(replies) or (args.expect is not None and len(answered) < args.expect)
    if getattr(args, "json", False):
        doc = {"schema": FLEET_CONFIG_SCHEMA, "action": action, "unit": expr, "changes": changes or None,
               "units": [r.as_dict(show_keys, args.full) for r in replies],
               "summary": {"matched": len(replies), "answered": len(answered), "ok": len(good),
                           "refused": sum(1 for r in replies if r.status == "refused"),
                           "no_reply": sum(1 for r in replies if r.status == "no_reply"),
                           "expect": args.expect}, "ok": not failed}
        print(json.dumps(doc, indent=2), file=out)
    else:
        _print_replies(replies, show_keys, args.full, out)
        verb = "applied" if action == "set" else "answered"
        print(f"{len(good)}/{len(replies)} unit(s) {verb}" +
              (f", {len(answered)} answered of --expect {args.expect}" if args.expect is not None else "") +
              ("" if replies else f" (no unit matches {expr}: is it online? see `towerwatch monitor`)"),
              file=out)
    return 1 if failed else 0


def _print_replies(replies: list[UnitReply], keys: list[str], full: bool, out: TextIO) -> None:
    for r in replies:
        if r.config is not None:
            if full:
                print(f"{r.unit}: {r.status.upper()}\n{json.dumps(r.config, indent=2)}", file=out)
            elif keys:
                vals = " ".join(f"{k}={json.dumps(lookup(r.config, k))}" for k in keys)
                print(f"{r.unit}: {r.status.upper()} {vals}", file=out)
            else:
                alarm = r.config.get("alarm") if isinstance(r.config.get("alarm"), dict) else {}
                vals = " ".join(f"alarm.{k}={json.dumps(v)}" for k, v in alarm.items() if not isinstance(v, dict))
                print(f"{r.unit}: {r.status.upper()} {vals}", file=out)
        else:
            print(f"{r.unit}: {r.status.upper().replace('_', ' ')}: {r.error}", file=out)
