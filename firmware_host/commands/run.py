"""`towerwatch run --config FILE`: run the unit (the systemd service's command) until SIGTERM."""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from comms.config_store import ConfigStore
from firmware_host.commands.config import DEFAULT_CONFIG
from firmware_host.unit.daemon import Daemon
from pipeline.schema import ConfigError

log = logging.getLogger("towerwatch.daemon")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the unit (the systemd service's command)")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="unit config TOML")
    p.add_argument("--state-dir", help="override unit.state_dir")
    p.add_argument("--source", help="override [source] uri (a recording folder for replay)")
    p.add_argument("--fast", action="store_true", help="replay as fast as possible (not real time)")
    p.add_argument("--exit-at-end", action="store_true", help="stop when a replay ends (demo, tests)")
    p.add_argument("--oracle-boxes", action="store_true", help="evaluation: truth boxes (replay only)")
    p.add_argument("--oracle-depth", action="store_true", help="evaluation: truth depth (replay only)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # the handlers go in before anything is built: start-up (models, the site's distance grids,
    # a cold compile cache) takes seconds, and a SIGTERM then must stop the unit as cleanly as one
    # while it runs, not kill it half-built
    stop_event = threading.Event()

    def stop(signum, _frame):
        log.info("signal %d: stopping", signum)
        stop_event.set()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        store = ConfigStore(args.config, state_dir=args.state_dir)
        daemon = Daemon(store, source_uri=args.source, fast=args.fast, oracle_boxes=args.oracle_boxes,
                        oracle_depth=args.oracle_depth, stop_event=stop_event)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"towerwatch run: {exc}", file=sys.stderr)
        return 2
    daemon.exit_at_end = args.exit_at_end
    return daemon.run()
