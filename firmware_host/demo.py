"""`make demo`: the unit on a rendered crane breach, seen the way an operator sees it.

1. checks the bundled config and site; 2. renders `crane_breach` with the twin; 3. starts a
local Zenoh router (a Python session in router mode stands in for zenohd) and an independent
subscriber; 4. runs the real daemon (`towerwatch run`) on the recording with its Zenoh link and
Modbus TCP on 127.0.0.1, polling the Modbus registers as SCADA would; 5. writes the annotated
video and the distance chart; 6. prints what arrived and where the files are.

By default this is the product path: the bundled models, the bundled config. The models are
still preliminary, and the demo says so in its verdict, with the figures that fall short.
`python -m firmware_host.demo --oracle` feeds the twin's truth boxes and truth depth instead
(`--oracle-boxes --oracle-depth`): a diagnostic of the geometry, tracking, alarm policy and
links, not of the networks.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh
from pymodbus.client import ModbusTcpClient

import comms.register_map as rm
from firmware_host import cli

import config as config_pkg

OUT = Path("demo_out")
MODELS = Path(__file__).resolve().parents[1] / "models"
AIMS = {"near_median_m": 0.5, "coverage": 0.95}
NO_SCOUTING = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_session(mode: str, listen: list[str], connect: list[str]) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": mode, "listen": {"endpoints": listen}, "connect": {"endpoints": connect},
        "scouting": NO_SCOUTING})))


def unit_config(path: Path, recording: Path, zport: int, mport: int, oracle: bool) -> Path:
    site = Path(config_pkg.__file__).resolve().parent / "sites" / "span_110kv.toml"
    path.write_text(f"""# written by `make demo`
[unit]
site = "{site}"
state_dir = "{(OUT / 'state').resolve()}"

[source]
kind = "replay"
uri = "{recording.resolve()}"
realtime = false

[models]
detector = "{'' if oracle else (MODELS / 'twdet-s.int8.json').resolve()}"
depth = "{'' if oracle else (MODELS / 'twdepth-s.fp32.json').resolve()}"

[links.zenoh]
enabled = true
mode = "client"
connect = ["tcp/127.0.0.1:{zport}"]

[links.modbus_tcp]
enabled = true
host = "127.0.0.1"
port = {mport}
""")
    return path


class ModbusWatcher(threading.Thread):
    """Polls the unit's input registers twice a second, as a SCADA master would."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port = port
        self.stop = threading.Event()
        self.changes: list[tuple[float, str, float | None]] = []
        self.max_heartbeat = 0

    def run(self) -> None:
        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # "refused" until the unit listens
        client = ModbusTcpClient("127.0.0.1", port=self.port, timeout=1)
        last = None
        level_p, dist_p, hb_p = (rm.point(rm.INPUT, n) for n in ("unit_level", "nearest_distance_m", "heartbeat"))
        while not self.stop.is_set():
            try:
                if not client.connected:
                    client.connect()
                rr = client.read_input_registers(0, count=rm.TABLE_SIZE[rm.INPUT], device_id=1)
                if not rr.isError():
                    regs = list(rr.registers)
                    level = int(rm.get(regs, level_p) or 0)
                    dist = rm.get(regs, dist_p)
                    self.max_heartbeat = max(self.max_heartbeat, int(rm.get(regs, hb_p) or 0))
                    name = ("NONE", "NOTICE", "WARNING", "ALARM")[min(level, 3)]
                    if name != last:
                        self.changes.append((time.time(), name, dist))
                        last = name
            except Exception:  # the unit is starting or stopping
                pass
            self.stop.wait(0.5)
        client.close()


def verdict(score: dict, oracle: bool) -> list[str]:
    """What the demo's run shows, in plain words, with the figures that fall short."""
    a, d = score["alarms"], score["distance"] or {}
    near = (d.get("near_threshold") or {}).get("abs_error_m") or {}
    short = []
    if a["alarmed_within_1s"] < a["breaches"]:
        short.append(f"{a['breaches'] - a['alarmed_within_1s']} of {a['breaches']} breaches not alarmed within 1 s")
    if a["missed_breach_s"] > 1.0:
        short.append(f"{a['missed_breach_s']:.1f} s under the clearance without ALARM")
    if a["over_alarm_s"] > 0:
        short.append(f"{a['over_alarm_s']:.1f} s of ALARM while the crane was farther than clearance + 2 m")
    if near.get("median") is not None and near["median"] > AIMS["near_median_m"]:
        short.append(f"near-wire distance error {near['median']:.2f} m median (aim <= {AIMS['near_median_m']} m)")
    if d.get("coverage") is not None and d["coverage"] < AIMS["coverage"]:
        short.append(f"the crane was ranged in {d['coverage']:.0%} of the frames it was in view (aim >= 95 %)")
    what = ("ORACLE inputs (truth boxes and depth): this shows the geometry, not the product"
            if oracle else "PRODUCT PATH (bundled models, default config)")
    if not short:
        return [f"verdict: {what}: every figure on this run meets its aim (held-out figures: "
                "towerwatch eval --suite config/eval/heldout.toml)"]
    head = "NOT GOOD YET" if not oracle else "short of the aims even with truth inputs"
    return [f"verdict: {what}: {head}:"] + [f"  - {x}" for x in short] + [
        "  the held-out figures are in the README (towerwatch eval --suite config/eval/heldout.toml)"]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    oracle = "--oracle" in argv
    config_dir = Path(config_pkg.__file__).resolve().parent
    OUT.mkdir(exist_ok=True)
    inputs = ("ORACLE: the twin's truth boxes and truth depth (a diagnostic, not the product)" if oracle
              else "PRODUCT PATH: the bundled models (preliminary, models/*.md) and the default config")
    print(f"== towerwatch demo ==\ninputs: {inputs}\n\n-- 1. the bundled unit config and site (towerwatch config check)")
    rc = cli.main(["config", "check", "--config", str(config_dir / "default.toml"), "--state-dir", str(OUT / "state")])
    if rc:
        return rc

    rec = OUT / "crane_breach"
    print(f"\n-- 2. the twin renders crane_breach (640x360, 52 s at 10 fps, with truth) into {rec}")
    if not (rec / "meta.json").exists():
        rc = cli.main(["sim", "crane_breach", "--out", str(rec), "--size", "640x360", "--with-depth",
                       "--preview", str(OUT / "crane_breach_preview.png")])
        if rc:
            return rc
    else:
        print("   (already rendered)")

    zport, mport = free_port(), free_port()
    print(f"\n-- 3. a local Zenoh router on tcp/127.0.0.1:{zport} and an independent subscriber")
    router = zenoh_session("router", [f"tcp/127.0.0.1:{zport}"], [])
    watcher_session = zenoh_session("client", [], [f"tcp/127.0.0.1:{zport}"])
    alarms = watcher_session.declare_subscriber("towerwatch/**/alarm", zenoh.handlers.FifoChannel(10000))
    states = watcher_session.declare_subscriber("towerwatch/**/state", zenoh.handlers.FifoChannel(10000))
    cfg = unit_config(OUT / "unit.toml", rec, zport, mport, oracle)
    oracle_args = ["--oracle-boxes", "--oracle-depth"] if oracle else []

    print(f"\n-- 4. the daemon (towerwatch run) on the recording; Modbus TCP on 127.0.0.1:{mport}")
    shutil.rmtree(OUT / "state", ignore_errors=True)
    modbus = ModbusWatcher(mport)
    modbus.start()
    t0 = time.time()
    daemon = subprocess.run([sys.executable, "-m", "firmware_host.cli", "run", "--config", str(cfg),
                             *oracle_args, "--exit-at-end"],
                            stdout=subprocess.DEVNULL, stderr=open(OUT / "daemon.log", "w"), timeout=600)
    modbus.stop.set()
    modbus.join(timeout=3)
    received = []
    while (s := alarms.try_recv()) is not None:
        received.append(json.loads(s.payload.to_bytes()))
    n_states = 0
    while states.try_recv() is not None:
        n_states += 1
    for s in (alarms, states):
        s.undeclare()
    watcher_session.close()
    router.close()
    print(f"   daemon exit code {daemon.returncode} after {time.time() - t0:.0f} s (log: {OUT / 'daemon.log'})")

    unit_events = [e for e in received if e.get("scope") == "unit"]
    print(f"\n   Zenoh subscriber received {len(received)} alarm events ({len(unit_events)} unit level changes) "
          f"and {n_states} state messages:")
    for e in unit_events:
        print(f"     #{e['seq']:<4} t+{e['time'] - 1.7e9:5.1f} s  {e['previous_level']:>7} -> {e['level']:<7} "
              f"{e['hazard_class']} {e['distance_m']:.2f} m (d_low {e['d_low_m']:.2f}) to {e['element']}")
    print(f"\n   Modbus master saw the unit level change {len(modbus.changes)} times "
          f"(heartbeat reached {modbus.max_heartbeat}):")
    for t, name, dist in modbus.changes:
        print(f"     {name:<7} nearest {'n/a' if dist is None else f'{dist:.2f} m'}")

    print("\n-- 5. annotated video and distance chart (towerwatch replay, same inputs)")
    replay_out = OUT / ("replay-oracle" if oracle else "replay")
    rc = cli.main(["replay", str(rec), "--out", str(replay_out), *oracle_args])
    if rc:
        return rc
    print("\n-- 6. scored frame by frame against the twin's truth (towerwatch eval, docs/evaluation.md)")
    from firmware_host.commands.eval import print_table, score_run
    score = score_run(rec, replay_out, cfg)
    print_table([score], inputs=inputs)
    print("\n" + "\n".join(verdict(score, oracle)))
    print(f"""
files:
  recording           {rec.resolve()}
  preview             {(OUT / 'crane_breach_preview.png').resolve()}
  annotated video     {(replay_out / 'annotated.mp4').resolve()}
  distance chart      {(replay_out / 'distance.png').resolve()}
  inputs              {inputs}
  results / events    {(replay_out / 'results.jsonl').resolve()}, events.jsonl
  unit state (outbox, snapshots of each level change)  {(OUT / 'state').resolve()}
""")
    # the product's shortfalls are in the verdict; the demo fails only when the unit or a link did
    return 0 if daemon.returncode == 0 and n_states > 0 else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
