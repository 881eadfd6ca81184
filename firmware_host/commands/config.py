"""`towerwatch config check|show`: validate the unit config and its site, print what is in force.
`towerwatch config clear-quarantine`: an operator has seen the override files the unit set aside
(CONFIG_QUARANTINED); move them into <state_dir>/rejected/, which ends the fault, live."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from comms.config_store import ConfigStore, load_clearance_file
from pipeline.clearance import thresholds_for
from pipeline.schema import ConfigError

import config as config_pkg

DEFAULT_CONFIG = Path(config_pkg.__file__).resolve().parent / "default.toml"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="check or show the unit configuration; get or set it on "
                                      "running units over Zenoh")
    p.add_argument("action", choices=("check", "show", "get", "set", "clear-quarantine"))
    p.add_argument("changes_kv", nargs="*", metavar="KEY=VALUE", help="for set: the changes")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="unit config TOML (default: bundled)")
    p.add_argument("--state-dir", help="override unit.state_dir (where overrides.json lives)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    from firmware_host.commands.monitor import add_remote_config_options

    add_remote_config_options(p, json_flag=False)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.action in ("get", "set"):
        from firmware_host.commands.monitor import run_remote

        return run_remote(args)
    if args.action == "clear-quarantine":
        return clear_quarantine(args)
    try:
        store = ConfigStore(args.config, state_dir=args.state_dir, read_only=True)
        site = store.site()
        table = load_clearance_file()
        alarm = store.config.alarm
        thresholds = {cls or "*": thresholds_for(alarm, table, site.voltage_kv, cls)
                      for cls in [None, *alarm.by_class]}
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    warnings = store.warnings + list(site.warnings)
    warnings += [f"CONFIG_QUARANTINED: {q.reason} (clear: towerwatch config clear-quarantine)"
                 for q in store.quarantined() if not any(str(q.path.name) in w for w in store.warnings)]
    models_found: list[str] = []
    if args.action == "check":   # open every model the config names, as the daemon will
        from firmware_host.unit.models_loader import check_configured_models
        src = store.config.source
        problems, models_found, model_warnings = check_configured_models(
            store.config.models, store.resolve, (src.width, src.height))
        if problems:
            print(f"config error: {store.config_path}:\n  " + "\n  ".join(problems),
                  file=sys.stderr)
            return 2
        warnings += model_warnings
    if args.json:
        print(json.dumps({"config": store.config.as_dict(), "origin": store.origin,
                          "site": {"site_id": site.site_id, "unit_id": site.unit_id,
                                   "voltage_kv": site.voltage_kv, "source": site.source,
                                   "keepouts": {k.name: {"on_enter": site.on_enter(k.name)}
                                                for k in site.keepouts}},
                          "thresholds": {c: {"alarm_m": t.alarm_m, "warning_m": t.warning_m,
                                             "notice_m": t.notice_m, "rule": t.rule_id,
                                             "verified": t.verified, "text": t.text}
                                         for c, t in thresholds.items()},
                          "quarantined": [q.as_dict() for q in store.quarantined()],
                          "warnings": warnings}, indent=2))
        return 0
    if args.action == "show":
        width = max(len(k) for k, _, _ in store.describe())
        for key, value, origin in store.describe():
            print(f"{key:<{width}} = {json.dumps(value):<28} # {origin}")
        print()
    print(f"config OK: {store.config_path}")
    print(f"site OK:   {site.source} ({site.site_id}/{site.unit_id}, {site.voltage_kv:g} kV, "
          f"{len(site.towers)} towers, {len(site.conductors)} conductors)")
    for k in site.keepouts:  # keep-outs alarm through the same policy (docs/site.md, docs/alarms.md)
        print(f"keep-out [{k.name}]: a hazard inside raises {site.on_enter(k.name).upper()}")
    for line in models_found:
        print(f"model OK:  {line}")
    for cls, t in thresholds.items():
        print(f"thresholds [{'all classes' if cls == '*' else cls}]: {t.text}")
        if not t.verified:
            print(f"warning: thresholds [{cls}] rest on a rule that is not verified ({t.status})")
    for w in warnings:
        print(f"warning: {w}")
    return 0


def clear_quarantine(args: argparse.Namespace) -> int:
    try:
        store = ConfigStore(args.config, state_dir=args.state_dir, read_only=True)
        found = store.quarantined()
        moved = store.clear_quarantine()
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"cannot clear the quarantine in {args.state_dir or 'the state folder'}: {exc}",
              file=sys.stderr)
        return 1
    if not found:
        print(f"nothing quarantined in {store.state_dir}")
        return 0
    for q in found:
        print(f"cleared: {q.path.name}: {q.reason}")
    print(f"moved {len(moved)} file(s) into {store.state_dir / 'rejected'}; CONFIG_QUARANTINED ends")
    return 0
