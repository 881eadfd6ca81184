"""The fleet tools against real units: N real ZenohLinks (each with a real ConfigStore and Outbox
in its own state folder, publishing state through a Bus) on one Python router standing in for
zenohd, 127.0.0.1 only, multicast scouting and gossip off, every wait bounded, every session
closed. ``monitor --once --json`` sees them all, a key-expression config change reaches all of
them and each persists it, an invalid one is refused by all with the reason, ``status`` reads
one unit back.

The default run uses 20 units (the issue's must-show); TOWERWATCH_FLEET_UNITS=N changes it.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Iterator

import pytest

from comms import fleet_client
from comms.bus import Bus
from comms.config_store import ConfigStore
from comms.outbox import Outbox
from comms.zenoh_link import ZenohLink
from firmware_host import cli
from firmware_host.commands import monitor as fleet
from firmware_host.commands import status as status_cmd
from pipeline.unit_config import ZenohSection

from zenoh_helpers import FAST_RETRY, Router, StoreServices, client, wait_until, write_unit_config

SITE = "demo-110"
N_UNITS = int(os.environ.get("TOWERWATCH_FLEET_UNITS", "20"))
FAULTY, WARNING = 3, 5            # unit indexes with a fault / a WARNING level


def unit_state(i: int) -> dict[str, Any]:
    """A state shaped like the daemon's (firmware_host.unit.daemon.Daemon.state)."""
    warn = i == WARNING
    return {"site_id": SITE, "unit_id": f"cam{i:02d}", "time": time.time(),
            "faults": ["CAMERA_LOST"] if i == FAULTY else [],
            "unit_level": 2 if warn else 0, "unit_level_name": "WARNING" if warn else "NONE",
            "nearest": {"distance_m": 7.25, "sigma_m": 0.4, "d_low_m": 6.5, "hazard_class": "crane",
                        "track_id": 4, "element": "conductor:L2"} if warn else None,
            "track_count": 1 if warn else 0, "last_event_seq": 17 if warn else None,
            "last_event_time": time.time() - 30 if warn else None, "fps": 14.5 + i / 10,
            "latency_ms": {"n": 300, "p50": 61.0, "p90": 82.5, "p99": 110.0, "max": 140.0},
            "temperatures": {"cpu_c": 51.0, "camera_c": 44.5},
            "thresholds_m": {"alarm": 4.57, "warning": 6.86, "notice": 9.14},
            "rule": {"id": "osha-1926.1408-a", "verified": True, "status": "verified"},
            "source": {"connected": i != FAULTY, "frames": 1000 + i, "drops": 2, "reconnects": 0},
            "health": {"uptime_s": 3600.0, "frames": 1000 + i, "fps": 14.5 + i / 10,
                       "stages": {"detect": {"n": 300, "median_ms": 31.0, "p90_ms": 40.0, "max_ms": 55.0},
                                  "depth": {"n": 300, "median_ms": 18.0, "p90_ms": 22.0, "max_ms": 30.0}},
                       "rss_mb": 212.4, "open_fds": 41, "cpu_temp_c": 51.0}}


def start_unit(root: Path, endpoint: str, i: int) -> SimpleNamespace:
    folder = root / f"cam{i:02d}"
    folder.mkdir()
    state = folder / "state"
    store = ConfigStore(write_unit_config(folder, state))
    outbox = Outbox(state / "outbox.db")
    link = ZenohLink(ZenohSection(enabled=True, mode="client", connect=(endpoint,), key_prefix="towerwatch"),
                     SITE, f"cam{i:02d}", extra_config=FAST_RETRY, retry_s=(0.1, 0.5))
    bus = Bus([link], outbox, tick_s=0.5, state_source=lambda: unit_state(i))
    bus.start(StoreServices(store, outbox))
    return SimpleNamespace(i=i, key=f"towerwatch/{SITE}/cam{i:02d}", store=store, outbox=outbox,
                           link=link, bus=bus, state=state)


@pytest.fixture(scope="module")
def router() -> Iterator[Router]:
    r = Router().start()
    try:
        yield r
    finally:
        r.stop()


@pytest.fixture(scope="module")
def units(router: Router, tmp_path_factory: pytest.TempPathFactory) -> Iterator[list[SimpleNamespace]]:
    root = tmp_path_factory.mktemp("fleet")
    t0 = time.monotonic()
    started: list[SimpleNamespace] = []
    try:
        for i in range(N_UNITS):
            started.append(start_unit(root, router.endpoint, i))
        assert wait_until(lambda: all(u.link.connected() for u in started), 20), "units did not connect"
        print(f"\n{N_UNITS} units up in {time.monotonic() - t0:.2f} s")
        yield started
    finally:
        t1 = time.monotonic()
        for u in started:
            u.bus.stop()
            u.outbox.close()
        print(f"{N_UNITS} units stopped in {time.monotonic() - t1:.2f} s")


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def invoke(argv: list[str], out: io.StringIO | None = None) -> tuple[int, str]:
    """One of our subcommands, parsed the way `towerwatch` parses it; (exit code, stdout)."""
    parser = argparse.ArgumentParser(prog="towerwatch")
    sub = parser.add_subparsers(dest="command")
    fleet.register(sub)
    status_cmd.register(sub)
    args = parser.parse_args(argv)
    out = out if out is not None else io.StringIO()
    return args.func(args, out=out), out.getvalue()


# -- monitor --------------------------------------------------------------------------------------
def test_monitor_once_json_shows_every_unit(router: Router, units: list[SimpleNamespace]):
    t = time.monotonic()
    rc, out = invoke(["monitor", "--connect", router.endpoint, "--once", "--json", "--duration", "8"])
    took = time.monotonic() - t
    assert rc == 0
    doc = json.loads(out)
    assert doc["schema"] == "towerwatch.fleet/1" and doc["key"] == "towerwatch/**"
    rows = {r["unit"]: r for r in doc["units"]}
    assert sorted(rows) == sorted(u.key for u in units)
    assert doc["counts"] == {"units": N_UNITS, "online": N_UNITS, "offline": 0, "with_faults": 1,
                             "alarming": 1}
    for u in units:
        r = rows[u.key]
        assert r["online"] is True and r["status"] == "ONLINE" and r["states"] >= 1
        assert r["site_id"] == SITE and r["unit_id"] == f"cam{u.i:02d}"
        assert r["fps"] == pytest.approx(14.5 + u.i / 10)
        assert r["links"]["zenoh"]["connected"] is True
    assert rows[units[FAULTY].key]["faults"] == ["CAMERA_LOST"]
    warn = rows[units[WARNING].key]
    assert warn["level"] == "WARNING" and warn["nearest"] == {"distance_m": 7.25, "hazard_class": "crane"}
    assert warn["last_event"]["seq"] == 17
    assert rows[units[0].key]["level"] == "NONE" and rows[units[0].key]["nearest"] is None
    assert took < 5, f"--once took {took:.1f} s although every unit had reported"


def test_monitor_table_and_key_filter(router: Router, units: list[SimpleNamespace]):
    rc, out = invoke(["monitor", "--connect", router.endpoint, "--once", "--duration", "8",
                      "--key", f"{SITE}/cam01"])
    assert rc == 0
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["UNIT", "STATUS", "LEVEL"]
    assert len(lines) == 3 and lines[1].startswith(f"{SITE}/cam01 ") and "ONLINE" in lines[1]
    assert lines[2].startswith("1 units: 1 online")
    rc, out = invoke(["monitor", "--connect", router.endpoint, "--once", "--duration", "8"])
    row = next(line for line in out.splitlines() if line.startswith(f"{SITE}/cam{WARNING:02d} "))
    assert "WARNING" in row and "7.2 m" in row and "crane" in row and "#17 WARNING" not in row


def test_monitor_sees_a_unit_go_offline_and_come_back(router: Router, tmp_path: Path,
                                                      units: list[SimpleNamespace]):
    session = client(router.endpoint)
    extra = start_unit(tmp_path, router.endpoint, 90)
    try:
        with fleet_client.FleetMonitor(session, f"towerwatch/{SITE}/cam90") as mon:
            assert wait_until(lambda: (mon.poll(), mon.units.get(extra.key) is not None
                                       and mon.units[extra.key].online and mon.units[extra.key].states)[1], 8)
            extra.bus.stop()
            assert wait_until(lambda: (mon.poll(), mon.units[extra.key].online is False)[1], 5)
            assert mon.snapshot()["units"][0]["status"] == "OFFLINE"
            (tmp_path / "again").mkdir()
            again = start_unit(tmp_path / "again", router.endpoint, 90)
            try:
                assert wait_until(lambda: (mon.poll(), mon.units[extra.key].online is True)[1], 8)
            finally:
                again.bus.stop()
                again.outbox.close()
    finally:
        extra.bus.stop()
        extra.outbox.close()
        session.close()


def test_monitor_live_plain_lines_for_a_duration(router: Router, units: list[SimpleNamespace]):
    t = time.monotonic()
    rc, out = invoke(["monitor", "--connect", router.endpoint, "--duration", "2.5",
                      "--key", f"{SITE}/cam0{WARNING}"])
    assert rc == 0 and time.monotonic() - t < 6
    lines = [line for line in out.splitlines() if line]
    assert lines and all(f"towerwatch/{SITE}/cam0{WARNING} " in line for line in lines)
    assert "level=WARNING" in lines[-1] and "class=crane" in lines[-1]


def test_monitor_refreshes_a_table_on_a_terminal(router: Router, units: list[SimpleNamespace]):
    rc, out = invoke(["monitor", "--connect", router.endpoint, "--duration", "1.6", "--refresh-s", "0.5"],
                     Terminal())
    frames = out.split("\x1b[H\x1b[2J")[1:]
    assert rc == 0 and len(frames) >= 3
    last = frames[-1].splitlines()
    assert last[0].startswith("UNIT") and last[-1].startswith(f"{N_UNITS} units: {N_UNITS} online")


def test_monitor_shows_the_last_alarm(router: Router, units: list[SimpleNamespace]):
    from zenoh_helpers import alarm

    u = units[1]
    session = client(router.endpoint)
    try:
        with fleet_client.FleetMonitor(session, u.key) as mon:
            assert wait_until(lambda: u.link.has_subscribers("alarm"), 5)
            ev = {**alarm(u.outbox.max_seq() + 100, "ALARM"), "unit_id": "cam01", "distance_m": 3.9}
            assert u.bus.publish("alarm", ev)
            assert wait_until(lambda: (mon.poll(), (mon.units.get(u.key) and mon.units[u.key].last_event
                                                    or {}).get("level") == "ALARM")[1], 5)
            row = mon.units[u.key]
            assert row.last_event["seq"] == ev["seq"] and row.last_event["hazard_class"] == "crane"
            # a resend of it (at-least-once) does not go backwards
            assert fleet_client.FleetMonitor._take_event(row, "alarm", alarm(ev["seq"] - 1), resent=True) is False
            assert "#%d ALARM crane 3.9m" % ev["seq"] in fleet.render_table(mon)
    finally:
        session.close()


def test_monitor_without_router_exits_2(capsys: pytest.CaptureFixture[str]):
    from zenoh_helpers import free_port

    rc, _ = invoke(["monitor", "--connect", f"tcp/127.0.0.1:{free_port()}", "--once"])
    assert rc == 2 and "cannot open a zenoh session" in capsys.readouterr().err


# -- remote configuration -------------------------------------------------------------------------
def test_key_expression_change_reaches_and_persists_on_every_unit(router: Router,
                                                                  units: list[SimpleNamespace]):
    t = time.monotonic()
    rc, out = invoke(["remote-config", "set", "--connect", router.endpoint, "--unit", f"towerwatch/{SITE}/*",
                      "--expect", str(N_UNITS), "--json", "alarm.raise_s=1.5"])
    took = time.monotonic() - t
    doc = json.loads(out)
    assert rc == 0, out
    assert doc["summary"] == {"matched": N_UNITS, "answered": N_UNITS, "ok": N_UNITS, "refused": 0,
                              "no_reply": 0, "expect": N_UNITS}
    assert sorted(r["unit"] for r in doc["units"]) == sorted(u.key for u in units)
    assert all(r["status"] == "applied" and r["values"] == {"alarm.raise_s": 1.5} for r in doc["units"])
    for u in units:
        assert u.store.config.alarm.raise_s == 1.5                       # live
        assert json.loads((u.state / "overrides.json").read_text())["alarm"]["raise_s"] == 1.5
        assert ConfigStore(u.store.config_path, state_dir=u.state).config.alarm.raise_s == 1.5
        audit = (u.state / "config_audit.jsonl").read_text().splitlines()
        assert json.loads(audit[-1])["source"] == "zenoh"
    assert took < 8, f"a fleet-wide change took {took:.1f} s"

    # reading back, the short form of the key expression, and the text report
    rc, out = invoke(["remote-config", "get", "--connect", router.endpoint, "--unit", f"{SITE}/*",
                      "alarm.raise_s"])
    assert rc == 0
    lines = out.splitlines()
    assert sum(1 for line in lines if line.endswith(": OK alarm.raise_s=1.5")) == N_UNITS
    assert lines[-1] == f"{N_UNITS}/{N_UNITS} unit(s) answered"


def test_invalid_change_is_refused_by_every_unit_with_the_reason(router: Router,
                                                                 units: list[SimpleNamespace]):
    before = {u.key: (u.state / "overrides.json").read_bytes() if (u.state / "overrides.json").exists() else None
              for u in units}
    rc, out = invoke(["remote-config", "set", "--connect", router.endpoint, "--unit", f"{SITE}/*",
                      "alarm.raise_s=-1"])
    assert rc == 1
    lines = out.splitlines()
    reason = "alarm.raise_s: expected a number in [0, 60] seconds, got -1"
    refused = [line for line in lines if line.startswith(f"towerwatch/{SITE}/cam") and ": REFUSED: " in line]
    assert len(refused) == N_UNITS and all(reason in line for line in refused)
    assert lines[-1] == f"0/{N_UNITS} unit(s) applied"
    for u in units:
        after = (u.state / "overrides.json").read_bytes() if (u.state / "overrides.json").exists() else None
        assert after == before[u.key]
        assert u.store.config.alarm.raise_s != -1

    rc, out = invoke(["remote-config", "set", "--connect", router.endpoint, "--unit", f"{SITE}/cam01",
                      "--json", "unit.state_dir=/tmp"])
    doc = json.loads(out)
    assert rc == 1 and doc["units"][0]["status"] == "refused"
    assert "cannot be changed remotely" in doc["units"][0]["error"]


def test_one_unit_and_nobody_there(router: Router, units: list[SimpleNamespace]):
    rc, out = invoke(["remote-config", "set", "--connect", router.endpoint, "--unit", f"{SITE}/cam02",
                      "--changes-json", '{"alarm": {"clear_s": 4.0}}'])
    assert rc == 0 and out.splitlines()[0] == f"towerwatch/{SITE}/cam02: APPLIED alarm.clear_s=4.0"
    assert units[2].store.config.alarm.clear_s == 4.0 and units[1].store.config.alarm.clear_s != 4.0
    # nothing matches: non-zero, and it says so
    rc, out = invoke(["remote-config", "set", "--connect", router.endpoint, "--unit", "nowhere/*",
                      "alarm.raise_s=1.0"])
    assert rc == 1 and "no unit matches towerwatch/nowhere/*" in out
    # an exact key nobody answers: reported as no reply, within the timeout
    t = time.monotonic()
    rc, out = invoke(["remote-config", "set", "--connect", router.endpoint, "--unit", "nowhere/cam99",
                      "--timeout", "1", "alarm.raise_s=1.0"])
    assert rc == 1 and "towerwatch/nowhere/cam99: NO REPLY" in out and time.monotonic() - t < 5
    # --expect more than there are
    rc, out = invoke(["remote-config", "get", "--connect", router.endpoint, "--unit", f"{SITE}/cam02",
                      "--expect", "2"])
    assert rc == 1


def test_bad_arguments_exit_2(capsys: pytest.CaptureFixture[str]):
    assert invoke(["remote-config", "set", "--unit", f"{SITE}/*", "alarm.raise_s"])[0] == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err
    assert invoke(["remote-config", "set", "alarm.raise_s=1"])[0] == 2
    assert "--unit KEYEXPR is required" in capsys.readouterr().err
    assert invoke(["remote-config", "get", "--unit", "a//b"])[0] == 2
    assert "not a valid key expression" in capsys.readouterr().err
    assert invoke(["status", "--connect", "tcp/127.0.0.1:1", "--tls-ca", "/x/ca.pem"])[0] == 2
    assert "not a tls/ endpoint" in capsys.readouterr().err


def test_changes_parsing_and_unit_expressions():
    assert fleet.parse_changes(["alarm.raise_s=1.5", "alarm.enabled=false", "alarm.clearance_rule=osha"]) == \
        {"alarm.raise_s": 1.5, "alarm.enabled": False, "alarm.clearance_rule": "osha"}
    assert fleet.parse_changes([], '{"alarm": {"raise_s": 2}}') == {"alarm": {"raise_s": 2}}
    with pytest.raises(ValueError):
        fleet.parse_changes([])
    assert fleet_client.unit_expr("demo-110/cam01") == "towerwatch/demo-110/cam01"
    assert fleet_client.unit_expr("towerwatch/demo-110/*") == "towerwatch/demo-110/*"
    assert fleet_client.unit_expr("**") == "towerwatch/**"
    assert fleet_client.unit_expr("towerwatch/demo-110/cam01/config") == "towerwatch/demo-110/cam01"
    assert fleet_client.unit_expr("demo/u1", "utility/north") == "utility/north/demo/u1"


# -- status ---------------------------------------------------------------------------------------
def test_status_reads_one_units_health(router: Router, units: list[SimpleNamespace]):
    rc, out = invoke(["status", "--connect", router.endpoint, "--unit", f"{SITE}/cam{WARNING:02d}"])
    assert rc == 0, out
    text = dict(line.strip().split(None, 1) for line in out.splitlines()[1:] if line.strip())
    assert out.splitlines()[0] == f"towerwatch/{SITE}/cam{WARNING:02d}  ONLINE  level WARNING  OK"
    assert text["fps"].startswith("15.0") and "p90 82 ms" in text["fps"]
    assert text["stages"].startswith("detect 31 ms/40 ms  depth 18 ms/22 ms")
    assert text["memory"] == "rss 212 MB, 41 open fds"
    assert text["temps"] == "cpu 51 C, camera 44 C" or text["temps"] == "cpu 51 C, camera 45 C"
    assert text["links"] == "zenoh connected (0 pending); storage ok"
    assert text["nearest"].startswith("7.25 m crane (track 4, conductor:L2)")
    assert "alarm.raise_s=" in text["config"] and text["faults"] == "none"

    rc, out = invoke(["status", "--connect", router.endpoint, "--unit", f"{SITE}/cam{FAULTY:02d}", "--json"])
    doc = json.loads(out)
    assert rc == 1 and doc["schema"] == "towerwatch.status/1"
    (rep,) = doc["units"]
    assert rep["online"] and rep["state"]["faults"] == ["CAMERA_LOST"] and not rep["healthy"]
    assert rep["problems"] == ["faults: CAMERA_LOST"] and rep["config"]["alarm"]["raise_s"] == 1.5
    # a unit that is not there: bounded, non-zero
    t = time.monotonic()
    rc, out = invoke(["status", "--connect", router.endpoint, "--unit", f"{SITE}/cam99", "--timeout", "1"])
    assert rc == 1 and "OFFLINE" in out and "none received" in out and time.monotonic() - t < 5


# -- wiring into the real `towerwatch` parser -----------------------------------------------------
def test_registers_beside_the_existing_subcommands(monkeypatch: pytest.MonkeyPatch):
    mods = tuple(m for m in ("firmware_host.commands.monitor", "firmware_host.commands.status") if m not in cli.SUBCOMMAND_MODULES)
    monkeypatch.setattr(cli, "SUBCOMMAND_MODULES", cli.SUBCOMMAND_MODULES + mods)
    parser = cli.build_parser()
    a = parser.parse_args(["monitor", "--connect", "tcp/h:7447", "--once", "--json"])
    assert a.func is fleet.run and a.once and a.connect == ["tcp/h:7447"]
    a = parser.parse_args(["remote-config", "set", "--unit", "demo-110/*", "alarm.raise_s=1"])
    assert a.func is fleet.run_remote and a.changes_kv == ["alarm.raise_s=1"]
    assert parser.parse_args(["status", "--unit", "demo-110/cam01"]).func is status_cmd.run
    assert parser.parse_args(["config", "check"]).action == "check"       # untouched


def test_config_cmd_can_delegate_get_and_set(router: Router, units: list[SimpleNamespace]):
    """The shape proposed for `towerwatch config get|set` (config_cmd.py adds these arguments and
    calls fleet.run_remote for get/set): works with config_cmd's own --json and --config."""
    parser = argparse.ArgumentParser(prog="towerwatch")
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("config")
    p.add_argument("action", choices=("check", "show", "get", "set"))
    p.add_argument("changes_kv", nargs="*", metavar="KEY=VALUE")   # right after the action
    p.add_argument("--config")
    p.add_argument("--state-dir")
    p.add_argument("--json", action="store_true")
    fleet.add_remote_config_options(p, json_flag=False)
    for argv, value in ((["config", "set", "alarm.hysteresis_m=0.75", "--connect", router.endpoint,
                          "--unit", f"{SITE}/cam04"], 0.75),
                         (["config", "set", "--connect", router.endpoint, "--unit", f"{SITE}/cam04",
                           "--set", "alarm.hysteresis_m=0.8"], 0.8)):
        args = parser.parse_args(argv)
        out = io.StringIO()
        assert fleet.run_remote(args, out=out) == 0
        assert out.getvalue().startswith(f"towerwatch/{SITE}/cam04: APPLIED alarm.hysteresis_m={value}")
        assert units[4].store.config.alarm.hysteresis_m == value


# -- behind an ACL, as docs/fleet.md deploys it ---------------------------------------------------
UNIT_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]
OPS_MESSAGES = ["put", "declare_subscriber", "query", "reply", "liveliness_token", "liveliness_query",
                "declare_liveliness_subscriber"]


def fleet_acl(units: dict[str, bool]) -> dict[str, Any]:
    """docs/zenoh.md's per-unit ACL, plus the operators' rule; ``units[name]`` says whether that
    unit also gets the "fleet_interest" rule docs/fleet.md adds (egress declare_subscriber on
    towerwatch/**: the unit learns of wildcard subscribers, so it sends them its data)."""
    rules: list[dict[str, Any]] = [
        {"id": "ops", "permission": "allow", "flows": ["ingress", "egress"], "messages": OPS_MESSAGES,
         "key_exprs": ["towerwatch/**"]},
        {"id": "fleet_interest", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber"], "key_exprs": ["towerwatch/**"]}]
    subjects = [{"id": "ops", "usernames": ["ops"]}]
    policies = [{"rules": ["ops"], "subjects": ["ops"]}]
    for name, interest in units.items():
        rules.append({"id": name, "permission": "allow", "flows": ["ingress", "egress"],
                      "messages": UNIT_MESSAGES,
                      "key_exprs": [f"towerwatch/{SITE}/{name}", f"towerwatch/{SITE}/{name}/**"]})
        subjects.append({"id": name, "usernames": [name]})
        policies.append({"rules": [name] + (["fleet_interest"] if interest else []), "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def test_behind_a_per_unit_acl(tmp_path: Path):
    from zenoh_helpers import zconfig

    users = tmp_path / "users.txt"
    users.write_text("acl01:pw01\nacl02:pw02\nops:opspw\nnosy:nosypw\n")
    for name in ("ops", "nosy"):
        (tmp_path / f"{name}.pw").write_text(f"{name}pw\n")
    router = Router()
    router.session = fleet.zenoh.open(zconfig(
        "router", listen=[router.endpoint], access_control=fleet_acl({"acl01": True, "acl02": False}),
        transport={"auth": {"usrpwd": {"dictionary_file": str(users)}}}))
    started = []
    try:
        for i, name in ((1, "acl01"), (2, "acl02")):
            (tmp_path / name).mkdir()
            state = tmp_path / name / "state"
            store = ConfigStore(write_unit_config(tmp_path / name, state))
            outbox = Outbox(state / "outbox.db")
            link = ZenohLink(ZenohSection(enabled=True, mode="client", connect=(router.endpoint,),
                                          user=name, password=f"pw0{i}"),
                             SITE, name, extra_config=FAST_RETRY, retry_s=(0.1, 0.5))
            bus = Bus([link], outbox, tick_s=0.5, state_source=lambda i=i: unit_state(i))
            bus.start(StoreServices(store, outbox))
            started.append(SimpleNamespace(bus=bus, outbox=outbox, store=store, link=link))
        assert wait_until(lambda: all(u.link.connected() for u in started), 10)

        def as_user(user: str, argv: list[str]) -> tuple[int, str]:
            return invoke(argv + ["--connect", router.endpoint, "--user", user,
                                  "--password-file", str(tmp_path / f"{user}.pw")])

        rc, out = as_user("ops", ["monitor", "--once", "--json", "--duration", "3"])
        rows = {r["unit_id"]: r for r in json.loads(out)["units"]}
        assert rc == 0 and sorted(rows) == ["acl01", "acl02"] and all(r["online"] for r in rows.values())
        assert rows["acl01"]["states"] >= 1 and rows["acl01"]["level"] == "NONE"
        # without the fleet_interest rule the unit never hears of the wildcard subscriber and
        # (zenoh's writer-side filtering) drops its state: online, but no data
        assert rows["acl02"]["states"] == 0
        # exact keys (remote-config, status) need no extra rule
        rc, out = as_user("ops", ["remote-config", "set", "--unit", f"{SITE}/*", "alarm.raise_s=1.25"])
        assert rc == 0 and out.splitlines()[-1] == "2/2 unit(s) applied"
        assert all(u.store.config.alarm.raise_s == 1.25 for u in started)
        rc, out = as_user("ops", ["remote-config", "get", "--unit", f"{SITE}/*", "alarm.raise_s"])
        assert rc == 0 and out.count("OK alarm.raise_s=1.25") == 2
        rc, out = as_user("ops", ["status", "--unit", f"{SITE}/*", "--timeout", "3"])
        assert rc == 0 and out.count("ONLINE  level NONE  OK") == 2
        # a user without a rule sees nothing and changes nothing
        rc, out = as_user("nosy", ["remote-config", "set", "--unit", f"{SITE}/*", "alarm.raise_s=2"])
        assert rc == 1 and "no unit matches" in out
        assert all(u.store.config.alarm.raise_s == 1.25 for u in started)
    finally:
        for u in started:
            u.bus.stop()
            u.outbox.close()
        router.stop()
