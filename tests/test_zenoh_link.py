"""The Zenoh link with real sessions on 127.0.0.1: a Python router standing in for zenohd, the
unit as a client, an independent subscriber session. Multicast scouting and gossip are off
everywhere, every wait is bounded, every session is closed."""
from __future__ import annotations

import json
import queue
import random
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Iterator

import pytest
import zenoh

from comms.bus import Bus
from comms.config_store import ConfigStore
from comms.outbox import Outbox
from comms.zenoh_link import ZenohLink, zenoh_config
from pipeline.schema import ConfigError
from pipeline.unit_config import ZenohSection, ZenohTls

from zenoh_helpers import (FAST_RETRY, Collector, Proxy, Router, StoreServices, alarm, client, first_seen,
                           get_replies, have_openssl, make_certs, unique_prefix, wait_until,
                           write_unit_config)

SITE, UNIT = "demo-110", "u1"
HELPERS = Path(__file__).resolve().parent / "zenoh_helpers.py"


def section(endpoint: str, prefix: str, **kw: Any) -> ZenohSection:
    return ZenohSection(enabled=True, mode=kw.pop("mode", "client"), connect=(endpoint,),
                        key_prefix=prefix, **kw)


def make_link(endpoint: str, prefix: str, **kw: Any) -> ZenohLink:
    resolve = kw.pop("resolve_path", Path)
    return ZenohLink(section(endpoint, prefix, **kw), SITE, UNIT, resolve, extra_config=FAST_RETRY,
                     retry_s=(0.1, 0.5))


@pytest.fixture
def router() -> Iterator[Router]:
    r = Router().start()
    try:
        yield r
    finally:
        r.stop()


@pytest.fixture
def watcher(router: Router) -> Iterator[zenoh.Session]:
    s = client(router.endpoint)
    try:
        yield s
    finally:
        s.close()


def start_unit(tmp_path: Path, router: Router, **bus_kw: Any) -> SimpleNamespace:
    state = tmp_path / "state"
    cfg_path = write_unit_config(tmp_path, state)
    store = ConfigStore(cfg_path)
    outbox = Outbox(state / "outbox.db")
    prefix = unique_prefix()
    link = make_link(router.endpoint, prefix)
    bus_kw.setdefault("tick_s", None)
    bus = Bus([link], outbox, **bus_kw)
    bus.start(StoreServices(store, outbox))
    return SimpleNamespace(prefix=prefix, base=f"{prefix}/{SITE}/{UNIT}", store=store, outbox=outbox,
                           link=link, bus=bus, cfg_path=cfg_path, state=state)


@pytest.fixture
def unit(tmp_path: Path, router: Router) -> Iterator[SimpleNamespace]:
    u = start_unit(tmp_path, router)
    try:
        assert wait_until(u.link.connected, 5)
        yield u
    finally:
        u.bus.stop()
        u.outbox.close()


def subscribed(watcher: zenoh.Session, router: Router, key: str, probe_key: str,
               link: ZenohLink | None = None) -> Collector:
    """A collector on ``key`` whose subscription the router is known to route to (a probe put
    from the router session arrived) and, with ``link``, that the unit's session knows about."""
    col = Collector(watcher, key)
    ok = wait_until(lambda: (router.session.put(probe_key, b"{}"), any(
        k == probe_key for k, *_ in col.drain()))[1], 5, 0.05)
    assert ok, "subscriber never became reachable"
    if link is not None:
        assert wait_until(lambda: link.has_subscribers("alarm"), 5), "the unit never saw the subscriber"
    col.samples.clear()
    return col


def flush_all(bus: Bus, outbox: Outbox, timeout: float = 10.0) -> int:
    """Flush as the daemon's ticker would, until nothing is pending; the number sent."""
    sent = [0]

    def step() -> bool:
        sent[0] += bus.flush_pending()
        return outbox.pending_count("zenoh") == 0
    assert wait_until(step, timeout, 0.05), f"{outbox.pending_count('zenoh')} still pending"
    return sent[0]


def alarms_of(col: Collector, base: str) -> list[tuple[int, dict, dict]]:
    return [(b["seq"], b, a) for k, b, a, _ in col.drain() if k == f"{base}/alarm"]


# -- key space, state, liveliness ----------------------------------------------------------------
def test_alarms_state_at_1hz_and_liveliness(tmp_path: Path, router: Router, watcher: zenoh.Session):
    live = watcher.liveliness().declare_subscriber("**", zenoh.handlers.FifoChannel(100), history=True)
    u = start_unit(tmp_path, router, tick_s=1.0, state_source=lambda: {"fps": 14.8, "level": "NONE"})
    try:
        col = subscribed(watcher, router, f"{u.prefix}/**", f"{u.prefix}/probe", u.link)
        def tokens() -> list[str]:
            return [str(r.ok.key_expr) for r in watcher.liveliness().get(f"{u.prefix}/**", timeout=1) if r.ok]
        assert wait_until(lambda: tokens() == [u.base], 5)
        for s in range(1, 6):
            assert u.bus.publish("alarm", alarm(s))
        assert wait_until(lambda: len(alarms_of(col, u.base)) == 5, 5)
        got = alarms_of(col, u.base)
        assert [s for s, _, _ in got] == [1, 2, 3, 4, 5]
        assert got[0][1] == alarm(1) and got[0][1]["schema"] == "towerwatch.alarm/1"
        assert got[0][2]["seq"] == 1 and got[0][2]["resent"] is False

        def states() -> list[tuple[dict, float]]:
            return [(b, t) for k, b, _, t in col.samples if k == f"{u.base}/state"]
        assert wait_until(lambda: (col.drain(), len(states()) >= 3)[1], 5)
        st = states()
        gaps = [b[1] - a[1] for a, b in zip(st, st[1:])]
        assert all(0.7 < g < 1.3 for g in gaps), f"state not at ~1 Hz: gaps {gaps}"
        assert st[-1][0]["schema"] == "towerwatch.state/1" and st[-1][0]["fps"] == 14.8
        assert st[-1][0]["comms"]["links"]["zenoh"]["connected"] is True
    finally:
        u.bus.stop()
        u.outbox.close()
    kinds = []
    assert wait_until(lambda: (kinds.extend((str(s.key_expr), s.kind) for s in iter(live.try_recv, None)),
                               (u.base, zenoh.SampleKind.DELETE) in kinds)[1], 5)
    assert (u.base, zenoh.SampleKind.PUT) in kinds, "token appeared while the unit ran"
    assert [r for r in watcher.liveliness().get(f"{u.prefix}/**", timeout=0.5) if r.ok] == []
    live.undeclare()


def test_snapshot_objects_and_config_events(unit: SimpleNamespace, router: Router, watcher: zenoh.Session):
    col = subscribed(watcher, router, f"{unit.prefix}/**", f"{unit.prefix}/probe", unit.link)
    assert wait_until(lambda: unit.link.has_subscribers("config"), 5)
    jpeg = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 40 + b"\xff\xd9"
    assert unit.bus.publish("snapshot/42", jpeg, {"seq": 42, "level": "ALARM", "width": 640})
    assert unit.bus.publish("objects", {"tracks": [{"id": 7, "class": "crane"}]})
    assert unit.bus.publish("config", {"schema": "towerwatch.config_change/1", "seq": 43,
                                       "changes": {"alarm.raise_s": {"old": 0.5, "new": 1.0}}})
    want = {f"{unit.base}/snapshot/42", f"{unit.base}/objects", f"{unit.base}/config/change"}
    assert wait_until(lambda: want <= {k for k, *_ in col.drain()}, 5)
    by_key = {k: (b, a) for k, b, a, _ in col.samples}
    assert by_key[f"{unit.base}/snapshot/42"] == (jpeg, {"seq": 42, "level": "ALARM", "width": 640})
    assert by_key[f"{unit.base}/objects"][0]["schema"] == "towerwatch.objects/1"
    assert by_key[f"{unit.base}/config/change"][0]["seq"] == 43
    assert [e["seq"] for e in unit.outbox.since(0)] == [43], "config events are stored, others not"


def test_publish_is_false_while_no_router_then_connects(tmp_path: Path):
    port_router = Router()
    link = make_link(port_router.endpoint, unique_prefix())
    outbox = Outbox(tmp_path / "o.db")
    bus = Bus([link], outbox, tick_s=None)
    try:
        bus.start(None)
        assert not link.connected()
        assert link.publish("alarm", alarm(1)) is False
        assert bus.publish("alarm", alarm(1)) is False and outbox.pending_count("zenoh") == 1
        with port_router:
            assert wait_until(link.connected, 5), "opened in the background once the router was up"
            watcher = client(port_router.endpoint)
            try:
                sub = watcher.declare_subscriber(f"{link.base}/alarm", zenoh.handlers.FifoChannel(10))
                assert flush_all(bus, outbox) == 1
                assert wait_until(lambda: sub.try_recv() is not None, 5)
            finally:
                watcher.close()
    finally:
        bus.stop()
        outbox.close()


def test_peer_mode(router: Router, watcher: zenoh.Session):
    prefix = unique_prefix()
    link = make_link(router.endpoint, prefix, mode="peer")
    try:
        link.start(None)
        col = subscribed(watcher, router, f"{prefix}/**", f"{prefix}/probe")
        assert wait_until(link.connected, 5)
        assert wait_until(lambda: link.publish("alarm", alarm(1)) and any(
            k.endswith("/alarm") for k, *_ in col.drain()), 5, 0.2)
    finally:
        link.stop()
        link.stop()                          # idempotent


# -- config queryable ----------------------------------------------------------------------------
def test_config_get_returns_effective_config(unit: SimpleNamespace, watcher: zenoh.Session):
    (ok, body, _), = get_replies(watcher, f"{unit.base}/config")
    assert ok and body["schema"] == "towerwatch.config/1"
    assert body["config"] == json.loads(json.dumps(unit.store.config.as_dict()))
    fleet = get_replies(watcher, f"{unit.prefix}/*/*/config")
    assert [b["config"]["alarm"]["raise_s"] for ok, b, _ in fleet if ok] == [0.5], "wildcard get works"


def test_config_set_applies_live_and_survives_restart(unit: SimpleNamespace, watcher: zenoh.Session):
    (ok, body, _), = get_replies(watcher, f"{unit.base}/config",
                                 payload=json.dumps({"alarm.thresholds.alarm_m": 6.5,
                                                     "alarm": {"raise_s": 1.25}}).encode())
    assert ok, body
    assert body["config"]["alarm"]["thresholds"]["alarm_m"] == 6.5
    assert unit.store.config.alarm.thresholds.alarm_m == 6.5, "live, without a restart"
    assert unit.store.config.alarm.raise_s == 1.25
    (ok, again, _), = get_replies(watcher, f"{unit.base}/config")
    assert again["config"]["alarm"]["thresholds"]["alarm_m"] == 6.5
    audit = [json.loads(line) for line in unit.store.audit_path.read_text().splitlines()]
    assert audit[-1]["source"] == "zenoh"
    reopened = ConfigStore(unit.cfg_path)
    assert reopened.config.alarm.thresholds.alarm_m == 6.5 and reopened.config.alarm.raise_s == 1.25


INVALID_SETS = [
    (b'{"alarm.raise_s": ', "not valid JSON"),
    (b"\xff\xfe{}", "not valid JSON"),
    (b'{"alarm.raise_s": "soon"}', "alarm.raise_s"),
    (b'{"alarm.raise_s": true}', "alarm.raise_s"),
    (b'{"alarm.raise_s": -1}', "alarm.raise_s"),
    (b'{"alarm.raise_s": 1e9}', "alarm.raise_s"),
    (b'{"alarm.bogus": 1}', "alarm.bogus"),
    (b'{"unit.state_dir": "/tmp"}', "unit.state_dir"),
    (b'{"links.zenoh.enabled": false}', "links.zenoh.enabled"),
    (b'{"alarm.clearance_rule": "no-such-rule"}', "alarm.clearance_rule"),
    (b'{"alarm.clearance_rule": "osha-1926.1408-A-500"}', "alarm.clearance_rule"),
    (b'[1, 2]', "JSON object"),
    (b'"alarm.raise_s=1"', "JSON object"),
    (b'{}', "JSON object"),
    (b'{"alarm.raise_s": 1, "note": "' + b"x" * 70_000 + b'"}', "byte limit"),
]


def test_invalid_sets_get_reply_err_and_change_nothing(unit: SimpleNamespace, watcher: zenoh.Session):
    assert get_replies(watcher, f"{unit.base}/config", payload=b'{"alarm.raise_s": 0.75}')[0][0]
    overrides = unit.store.overrides_path.read_bytes()
    audit = unit.store.audit_path.read_bytes()
    before = unit.store.config
    for payload, reason in INVALID_SETS:
        replies = get_replies(watcher, f"{unit.base}/config", payload=payload)
        assert len(replies) == 1, payload
        ok, body, _ = replies[0]
        assert not ok, f"{payload!r} was accepted"
        assert body["schema"] == "towerwatch.error/1" and reason in body["error"], (payload, body)
    (ok, body, _), = get_replies(watcher, f"{unit.prefix}/*/{UNIT}/config", payload=b'{"alarm.raise_s": 2}')
    assert not ok and "exactly" in body["error"], "no fleet-wide set through a wildcard"
    assert unit.store.overrides_path.read_bytes() == overrides
    assert unit.store.audit_path.read_bytes() == audit
    assert unit.store.config == before


def test_unknown_clearance_rule_is_refused_and_the_next_start_is_clean(unit: SimpleNamespace,
                                                                        watcher: zenoh.Session):
    """The seam of issue 15: the schema accepts any rule name, the threshold computation does
    not. It runs inside validation, so the plain client gets reply_err naming the key,
    overrides.json is byte-identical and a restart is clean."""
    assert get_replies(watcher, f"{unit.base}/config", payload=b'{"alarm.raise_s": 0.75}')[0][0]
    overrides = unit.store.overrides_path.read_bytes()
    (ok, body, _), = get_replies(watcher, f"{unit.base}/config",
                                 payload=b'{"alarm.clearance_rule": "no-such-rule"}')
    assert not ok and body["schema"] == "towerwatch.error/1"
    assert body["problems"] and all(p.startswith("alarm.clearance_rule:") for p in body["problems"])
    assert "unknown clearance rule 'no-such-rule'" in body["error"]
    assert unit.store.overrides_path.read_bytes() == overrides
    assert unit.store.config.alarm.clearance_rule == "auto"
    reopened = ConfigStore(unit.cfg_path)
    assert reopened.faults() == [] and reopened.config.alarm.raise_s == 0.75


def malformed_payloads(n: int, rng: random.Random) -> Iterator[bytes]:
    keys = ["alarm.raise_s", "alarm.k_sigma", "alarm.thresholds.alarm_m", "alarm.by_class.person.alarm_m",
            "alarm.nope", "unit.site", "links.zenoh.mode", "", "alarm", "alarm..raise_s", "źle"]
    values: list[Any] = [-1, -1e308, 1e308, "x", None, [], {}, True, "NaN", [1, 2], {"a": 1}, 10 ** 40]
    for i in range(n):
        kind = i % 8
        if kind == 0:
            yield bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80)))
        elif kind == 1:
            good = json.dumps({rng.choice(keys): 1.0})
            yield good[: rng.randrange(1, len(good))].encode()          # truncated
        elif kind == 2:
            yield json.dumps({rng.choice(keys): rng.choice(values)}).encode()
        elif kind == 3:
            yield json.dumps(rng.choice([[], [1], "s", 3, None, True, 1.5])).encode()
        elif kind == 4:
            yield b"[" * rng.randrange(1000, 5000)                       # deep nesting
        elif kind == 5:
            yield json.dumps({"alarm": {"raise_s": rng.choice(values[:4] + values[5:])}}).encode()
        elif kind == 6:
            yield b'{"alarm.raise_s": NaN}' if rng.random() < 0.5 else b'{"alarm.raise_s": Infinity}'
        else:
            yield b'{"alarm.raise_s": 1, "alarm.clear_s": "later", "x": ' + b"9" * rng.randrange(1, 50) + b"}"


def test_1000_malformed_config_payloads(unit: SimpleNamespace, watcher: zenoh.Session):
    assert get_replies(watcher, f"{unit.base}/config", payload=b'{"alarm.raise_s": 0.75}')[0][0]
    files = {p: p.read_bytes() for p in (unit.store.overrides_path, unit.store.audit_path, unit.cfg_path)}
    querier = watcher.declare_querier(f"{unit.base}/config", timeout=3.0)
    rng = random.Random(6)
    accepted = []
    try:
        for payload in malformed_payloads(1000, rng):
            replies = list(querier.get(payload=payload))
            if len(replies) != 1 or replies[0].err is None:
                accepted.append(payload)
                continue
            err = json.loads(replies[0].err.payload.to_bytes())
            assert err["error"] and err["schema"] == "towerwatch.error/1"
    finally:
        querier.undeclare()
    assert accepted == [], f"{len(accepted)} not refused, e.g. {accepted[:3]}"
    for p, data in files.items():
        assert p.read_bytes() == data, f"{p.name} changed"
    (ok, body, _), = get_replies(watcher, f"{unit.base}/config")
    assert ok and body["config"]["alarm"]["raise_s"] == 0.75, "still answering"


# -- events queryable ----------------------------------------------------------------------------
def test_events_backfill(unit: SimpleNamespace, router: Router, watcher: zenoh.Session):
    for s in range(1, 26):
        unit.bus.publish("alarm", alarm(s))
    (ok, events, meta), = get_replies(watcher, f"{unit.base}/events?since=0")
    assert ok and [e["seq"] for e in events] == list(range(1, 26)) and events[0] == alarm(1)
    assert meta == {"schema": "towerwatch.events/1", "count": 25, "since": 0, "next_since": 25, "more": False}
    (ok, events, meta), = get_replies(watcher, f"{unit.base}/events?since=20")
    assert [e["seq"] for e in events] == [21, 22, 23, 24, 25]
    (ok, events, meta), = get_replies(watcher, f"{unit.base}/events?since=0;limit=10")
    assert [e["seq"] for e in events] == list(range(1, 11)) and meta["more"] and meta["next_since"] == 10
    (ok, events, meta), = get_replies(watcher, f"{unit.base}/events?since=10&limit=10")
    assert [e["seq"] for e in events] == list(range(11, 21))
    for bad in ("since=abc", "since=-1", "limit=0", "limit=100000"):
        (ok, body, _), = get_replies(watcher, f"{unit.base}/events?{bad}")
        assert not ok and "since" in body["error"], bad


# -- mutual TLS ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    if not have_openssl():
        pytest.skip("openssl not installed: cannot make throwaway certificates")
    root = tmp_path_factory.mktemp("certs")
    return make_certs(root / "ours"), make_certs(root / "foreign")


def test_mutual_tls(certs: tuple[Path, Path]):
    ours, foreign = certs
    r = Router(tls={"root_ca_certificate": str(ours / "ca.pem"), "enable_mtls": True,
                    "listen_certificate": str(ours / "server.pem"),
                    "listen_private_key": str(ours / "server.key")}).start()
    links: list[ZenohLink] = []
    try:
        sub = r.session.declare_subscriber("**", zenoh.handlers.FifoChannel(1000))
        prefix = unique_prefix()

        def tls_link(folder: Path, cert: bool, ca: Path | None = None) -> ZenohLink:
            tls = ZenohTls(enabled=True, root_ca=str(ca or folder / "ca.pem"),
                           cert="client.pem" if cert else "", key="client.key" if cert else "")
            link = make_link(r.endpoint, prefix, tls=tls, resolve_path=lambda p: folder / p)
            links.append(link)
            link.start(None)
            return link

        good = tls_link(ours, cert=True)
        assert wait_until(good.connected, 5), "right CA + CA-signed client cert: connected"
        assert wait_until(lambda: good.publish("alarm", alarm(1)) and sub.try_recv() is not None, 5, 0.1)
        no_cert = tls_link(ours, cert=False)
        wrong_ca = tls_link(foreign, cert=True)
        time.sleep(1.5)
        assert not no_cert.connected() and no_cert.publish("alarm", alarm(2)) is False
        assert not wrong_ca.connected() and wrong_ca.publish("alarm", alarm(3)) is False
        assert good.connected()
        for tls in ({"root_ca_certificate": str(ours / "ca.pem")},
                    {"root_ca_certificate": str(foreign / "ca.pem"), "enable_mtls": True,
                     "connect_certificate": str(foreign / "client.pem"),
                     "connect_private_key": str(foreign / "client.key")}):
            with pytest.raises(zenoh.ZError):
                client(r.endpoint, transport={"link": {"tls": tls}}).close()
        sub.undeclare()
    finally:
        for link in links:
            link.stop()
        r.stop()


def test_user_password(tmp_path: Path):
    users = tmp_path / "users.txt"
    users.write_text("u1:s3cret\n")
    r = Router(auth={"usrpwd": {"dictionary_file": str(users)}}).start()
    prefix = unique_prefix()
    links = [make_link(r.endpoint, prefix, user=user, password=pw)
             for user, pw in (("u1", "s3cret"), ("u1", "wrong"), ("", ""))]
    try:
        for link in links:
            link.start(None)
        assert wait_until(links[0].connected, 5), "right password: connected"
        time.sleep(1.0)
        assert not links[1].connected() and not links[2].connected(), "wrong or no password: refused"
    finally:
        for link in links:
            link.stop()
        r.stop()


def test_config_mapping():
    s = ZenohSection(enabled=True, mode="peer", connect=("tls/10.0.0.1:7447",), listen=("tls/0.0.0.0:7448",),
                     user="unit42", password="pw",
                     tls=ZenohTls(enabled=True, root_ca="ca.pem", cert="c.pem", key="c.key"))
    cfg = zenoh_config(s, lambda p: Path("/etc/tw") / p)
    assert cfg["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    tls = cfg["transport"]["link"]["tls"]
    assert tls["root_ca_certificate"] == "/etc/tw/ca.pem" and tls["enable_mtls"] is True
    assert tls["connect_certificate"] == tls["listen_certificate"] == "/etc/tw/c.pem"
    assert cfg["transport"]["auth"]["usrpwd"] == {"user": "unit42", "password": "pw"}
    assert cfg["listen"]["endpoints"] == ["tls/0.0.0.0:7448"]
    zenoh.Config.from_json5(json.dumps(cfg))                  # zenoh accepts every key
    plain = ZenohSection(enabled=True, connect=("tcp/10.0.0.1:7447",), scouting=True)
    cfg = zenoh_config(plain)
    assert cfg["listen"]["endpoints"] == [] and cfg["scouting"]["multicast"]["enabled"] is True
    assert "transport" not in cfg
    with pytest.raises(ConfigError, match="not a tls/ endpoint"):
        zenoh_config(ZenohSection(enabled=True, connect=("tcp/10.0.0.1:7447",),
                                  tls=ZenohTls(enabled=True, root_ca="ca.pem")))
    with pytest.raises(ConfigError, match="key chunk"):
        ZenohLink(plain, "site/*", UNIT)


# -- no alarm lost ---------------------------------------------------------------------------------
def test_no_alarm_lost_while_router_down(unit: SimpleNamespace, router: Router, watcher: zenoh.Session):
    router.stop()
    assert wait_until(lambda: not unit.link.connected(), 5)
    for s in range(1, 1001):
        assert unit.bus.publish("alarm", alarm(s)) is False
    assert unit.outbox.pending_count("zenoh") == 1000
    router.start()
    assert wait_until(lambda: unit.link.connected() and watcher.info.routers_zid(), 10)
    col = subscribed(watcher, router, f"{unit.base}/**", f"{unit.base}/probe")
    assert flush_all(unit.bus, unit.outbox) == 1000
    assert wait_until(lambda: len(alarms_of(col, unit.base)) >= 1000, 10)
    time.sleep(0.2)
    seqs = [s for s, _, _ in alarms_of(col, unit.base)]
    assert seqs == list(range(1, 1001)), "all 1000, in order, once each"
    assert unit.bus.flush_pending() == 0 and unit.outbox.pending_count("zenoh") == 0
    (ok, events, meta), = get_replies(watcher, f"{unit.base}/events?since=0")
    assert [e["seq"] for e in events] == list(range(1, 1001)) and meta["more"] is False


def test_transport_drop_resends_in_doubt_with_the_same_seq(unit: SimpleNamespace, router: Router,
                                                           watcher: zenoh.Session):
    col = subscribed(watcher, router, f"{unit.base}/**", f"{unit.base}/probe", unit.link)
    for s in range(1, 4):
        assert unit.bus.publish("alarm", alarm(s))
    assert wait_until(lambda: len(alarms_of(col, unit.base)) == 3, 5)
    epoch = unit.link.epoch
    router.stop()                        # delivered, but the bus cannot know that: in doubt
    assert wait_until(lambda: unit.link.epoch > epoch and not unit.link.connected(), 5)
    router.start()
    assert wait_until(lambda: unit.link.connected() and watcher.info.routers_zid(), 10)
    col.sub.undeclare()
    col = subscribed(watcher, router, f"{unit.base}/**", f"{unit.base}/probe", unit.link)
    assert unit.bus.publish("alarm", alarm(4))
    assert wait_until(lambda: len(alarms_of(col, unit.base)) >= 4, 5)
    got = alarms_of(col, unit.base)
    assert [(s, a["resent"]) for s, _, a in got] == [(1, True), (2, True), (3, True), (4, False)]
    assert [b for _, b, _ in got] == [alarm(s) for s in (1, 2, 3, 4)], "a resend is identical"


def test_puts_swallowed_by_a_dead_path_are_resent(tmp_path: Path):
    """The race: the link looks connected, zenoh accepts the puts, and the path is already dead
    (nobody knows until the lease runs out). Those alarms were marked delivered; the transport
    drop puts them back and they arrive after the reconnect."""
    router = Router(lease_ms=1000).start()
    proxy = Proxy(router.port)
    watcher = client(router.endpoint)
    outbox = Outbox(tmp_path / "o.db")
    prefix = unique_prefix()
    link = ZenohLink(section(proxy.endpoint, prefix), SITE, UNIT, extra_config={
        **FAST_RETRY, "transport": {"link": {"tx": {"lease": 1000, "keep_alive": 4}}}}, retry_s=(0.1, 0.5))
    bus = Bus([link], outbox, tick_s=None)
    base = f"{prefix}/{SITE}/{UNIT}"
    try:
        bus.start(None)
        assert wait_until(link.connected, 5)
        col = subscribed(watcher, router, f"{base}/**", f"{base}/probe", link)
        assert bus.publish("alarm", alarm(1))
        assert wait_until(lambda: len(alarms_of(col, base)) == 1, 5)
        proxy.blackhole.set()
        for s in range(2, 7):
            assert bus.publish("alarm", alarm(s)), "zenoh accepted it: the link cannot tell yet"
        assert outbox.pending_count("zenoh") == 0, "so the outbox had them as delivered"
        assert wait_until(lambda: not link.connected(), 10), "lease expired"
        assert [s for s, _, _ in alarms_of(col, base)] == [1], "2..6 were lost on the wire"
        proxy.cut()
        proxy.blackhole.clear()
        assert wait_until(link.connected, 10)
        flush_all(bus, outbox)
        assert wait_until(lambda: len({s for s, _, _ in alarms_of(col, base)}) == 6, 5)
        got = alarms_of(col, base)
        assert first_seen([s for s, _, _ in got]) == [1, 2, 3, 4, 5, 6]
        assert all(a["resent"] for _, _, a in got[1:]), "the repeats say so"
        assert [s for s, _, _ in got].count(1) == 2, "1 was in doubt too: a duplicate, same seq"
    finally:
        bus.stop()
        outbox.close()
        watcher.close()
        proxy.close()
        router.stop()


def test_no_subscriber_means_not_delivered(tmp_path: Path, router: Router, watcher: zenoh.Session):
    """zenoh drops a put locally when it knows no subscriber (and, right after a reconnect, before
    the router told it about them): such alarms stay pending and go out when a collector
    subscribes, without anyone asking."""
    u = start_unit(tmp_path, router, tick_s=0.5)
    try:
        assert wait_until(u.link.connected, 5)
        for s in range(1, 4):
            assert u.bus.publish("alarm", alarm(s)) is False
        assert u.outbox.pending_count("zenoh") == 3
        col = Collector(watcher, f"{u.base}/alarm")
        assert wait_until(lambda: len(alarms_of(col, u.base)) == 3, 5), "pushed once a collector appeared"
        assert [s for s, _, _ in alarms_of(col, u.base)] == [1, 2, 3]
        assert u.outbox.pending_count("zenoh") == 0
    finally:
        u.bus.stop()
        u.outbox.close()


class UnitProcess:
    """tests/zenoh_helpers.py running as the unit (bus + outbox + Zenoh link) in a subprocess."""

    def __init__(self, endpoint: str, prefix: str, db: Path, count: int, interval: float = 0.0,
                 mode: str = "auto"):
        self.proc = subprocess.Popen([sys.executable, str(HELPERS), endpoint, prefix, str(db), str(count),
                                      str(interval), mode], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True)
        self.lines: "queue.Queue[str]" = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.seen: list[str] = []

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.strip())

    def wait_for(self, text: str, timeout: float = 20.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=max(0.01, end - time.monotonic()))
            except queue.Empty:
                break
            self.seen.append(line)
            if line == text:
                return True
        return False

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(10)

    def finish(self) -> int:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            try:
                return self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.kill()
                return -9
        return self.proc.returncode


def check_once_in_order(col: Collector, base: str, n: int) -> tuple[list[int], int]:
    got = alarms_of(col, base)
    seqs = [s for s, _, _ in got]
    assert first_seen(seqs) == list(range(1, n + 1)), "every alarm arrived, first arrivals in order"
    first: dict[int, dict] = {}
    for s, body, att in got:
        if s in first:
            assert body == first[s] and att["resent"], f"a duplicate of {s} differs or is not marked"
        first.setdefault(s, body)
    return seqs, len(seqs) - n


def test_no_alarm_lost_with_kill_9_while_router_down(tmp_path: Path, router: Router, watcher: zenoh.Session):
    prefix = unique_prefix()
    base = f"{prefix}/{SITE}/{UNIT}"
    db = tmp_path / "outbox.db"
    router.stop()
    first = UnitProcess(router.endpoint, prefix, db, 1000, mode="manual")
    procs = [first]
    try:
        assert first.wait_for("stored 500"), first.seen[-3:]
        first.kill()                                    # SIGKILL in the middle
        second = UnitProcess(router.endpoint, prefix, db, 1000, mode="manual")
        procs.append(second)
        assert second.wait_for("stored 1000"), second.seen[-3:]
        resumed = int(second.seen[0].split()[1])
        assert 500 < resumed <= 1001, "the sequence resumed after the last stored event, no reuse"
        router.start()
        assert wait_until(watcher.info.routers_zid, 10)
        col = subscribed(watcher, router, f"{base}/**", f"{base}/probe")
        done = False                                    # the restarted unit resends its outbox
        for _ in range(40):                             # (flush as the daemon's ticker would)
            second.send("flush")
            if second.wait_for("done", 0.5):
                done = True
                break
        assert done, second.seen[-3:]
        assert wait_until(lambda: len({s for s, _, _ in alarms_of(col, base)}) >= 1000, 10)
        time.sleep(0.2)
        seqs, dups = check_once_in_order(col, base, 1000)
        assert dups == 0, "nothing was in doubt: exactly once"
        (ok, events, _), = get_replies(watcher, f"{base}/events?since=0")
        assert [e["seq"] for e in events] == list(range(1, 1001))
    finally:
        for p in procs:
            p.finish()
    assert procs[-1].proc.returncode == 0, "the unit process stopped cleanly"


def test_no_alarm_lost_with_kill_9_while_sending(tmp_path: Path, router: Router, watcher: zenoh.Session):
    prefix = unique_prefix()
    base = f"{prefix}/{SITE}/{UNIT}"
    db = tmp_path / "outbox.db"
    col = subscribed(watcher, router, f"{base}/**", f"{base}/probe")
    first = UnitProcess(router.endpoint, prefix, db, 1000, interval=0.001)
    procs = [first]
    try:
        assert first.wait_for("stored 400"), first.seen[-3:]
        first.kill()
        second = UnitProcess(router.endpoint, prefix, db, 1000)
        procs.append(second)
        assert second.wait_for("done", 30), second.seen[-3:]
        assert wait_until(lambda: len({s for s, _, _ in alarms_of(col, base)}) >= 1000, 10)
        time.sleep(0.3)
        seqs, dups = check_once_in_order(col, base, 1000)
        # in doubt after the kill: what the first process had handed to zenoh in its last 20 s
        resumed = int(second.seen[0].split()[1])
        print(f"kill -9 while sending: {dups} duplicate(s) of {resumed - 1} sent before, all marked resent")
        assert dups <= resumed - 1, "only what the killed process had sent can repeat"
        (ok, events, _), = get_replies(watcher, f"{base}/events?since=0")
        assert [e["seq"] for e in events] == list(range(1, 1001)), "history: once each, in order"
    finally:
        for p in procs:
            p.finish()


def test_unit_process_never_hangs_at_exit_without_stop(tmp_path: Path, router: Router):
    code = (
        "import sys; sys.path[:0] = [%r, %r]\n"
        "from zenoh_helpers import *\n"
        "from comms.zenoh_link import ZenohLink\n"
        "from pipeline.unit_config import ZenohSection\n"
        "link = ZenohLink(ZenohSection(enabled=True, connect=(%r,), key_prefix=%r), 'demo-110', 'u1')\n"
        "link.start(StoreServices(None))\n"
        "assert wait_until(link.connected, 5)\n"
        "print('up', flush=True)\n"          # ends without stop(): must still exit
    ) % (str(HELPERS.parent), str(HELPERS.parent.parent), router.endpoint, unique_prefix())
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "up" in out.stdout, out.stderr[-2000:]
    assert time.monotonic() - t0 < 15


# -- the documentation's snippets ------------------------------------------------------------------
def python_blocks(text: str) -> list[str]:
    blocks, inside, cur = [], False, []
    for line in text.splitlines():
        if line.startswith("```python"):
            inside, cur = True, []
        elif line.startswith("```") and inside:
            inside = False
            blocks.append("\n".join(cur))
        elif inside:
            cur.append(line)
    return blocks


def test_docs_snippets_run(unit: SimpleNamespace, router: Router, watcher: zenoh.Session,
                           capsys: pytest.CaptureFixture[str]):
    doc = (Path(__file__).resolve().parents[1] / "docs" / "zenoh.md").read_text()
    config_block = next(b for b in python_blocks(doc) if "ROUTER =" in b)
    backfill_block = next(b for b in python_blocks(doc) if "def backfill" in b)
    lines = [f'ROUTER = "{router.endpoint}"' if ln.startswith("ROUTER =") else
             f'UNIT = "{unit.base}"' if ln.startswith("UNIT =") else ln for ln in config_block.splitlines()]
    exec(compile("\n".join(lines), "docs/zenoh.md", "exec"), {})
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "raise_s is 0.5" and out[1] == "now 1.0", out
    assert out[2].startswith("refused: alarm.raise_s:"), out
    assert unit.store.config.alarm.raise_s == 1.0
    for s in range(1, 1201):
        unit.bus.publish("alarm", alarm(s))
    ns: dict[str, Any] = {"json": json}
    exec(compile(backfill_block, "docs/zenoh.md", "exec"), ns)
    events = ns["backfill"](watcher, unit.base, 100)
    assert [e["seq"] for e in events] == list(range(101, 1201))
