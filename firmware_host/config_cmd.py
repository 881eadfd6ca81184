"""`towerwatch config check|show`: validate the unit config and its site, print what is in force."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from comms.config_store import ConfigStore
from pipeline.schema import ConfigError

import config as config_pkg

DEFAULT_CONFIG = Path(config_pkg.__file__).resolve().parent / "default.toml"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="check or show the unit configuration")
    p.add_argument("action", choices=("check", "show"))
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="unit config TOML (default: bundled)")
    p.add_argument("--state-dir", help="override unit.state_dir (where overrides.json lives)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        store = ConfigStore(args.config, state_dir=args.state_dir)
        site = store.site()
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    warnings = store.warnings + list(site.warnings)
    if args.json:
        print(json.dumps({"config": store.config.as_dict(), "origin": store.origin,
                          "site": {"site_id": site.site_id, "unit_id": site.unit_id,
                                   "voltage_kv": site.voltage_kv, "source": site.source},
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
    for w in warnings:
        print(f"warning: {w}")
    return 0
