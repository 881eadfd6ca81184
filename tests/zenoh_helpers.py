"""Test helpers for the Zenoh link: a Python router standing in for zenohd, independent client
sessions, the unit services over a real ConfigStore + Outbox, throwaway TLS certificates, and
(run as a script) a unit process for the kill -9 test.

Everything listens on 127.0.0.1 only, with multicast scouting and gossip off; no session here
uses a Python callback (FIFO channels only), so a forgotten session cannot hang the run.
"""
from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable

import zenoh

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from comms.config_store import ConfigStore  # noqa: E402
from comms.outbox import Outbox  # noqa: E402

CONFIG_DIR = REPO / "config"
NO_SCOUTING = {"multicast": {"enabled": False}, "gossip": {"enabled": False}, "delay": 0}
# for the unit's link in tests: reconnect fast, no 0.5 s peer start-up delay
FAST_RETRY = {"connect": {"retry": {"period_init_ms": 100, "period_max_ms": 400,
                                    "period_increase_factor": 2}},
              "scouting": {"delay": 0}}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def unique_prefix() -> str:
    return "twtest" + uuid.uuid4().hex[:10]


def wait_until(pred: Callable[[], Any], timeout: float = 5.0, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while True:
        if pred():
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(step)


def zconfig(mode: str, *, listen: list[str] | None = None, connect: list[str] | None = None,
            **extra: Any) -> zenoh.Config:
    d: dict[str, Any] = {"mode": mode, "scouting": NO_SCOUTING,
                         "listen": {"endpoints": listen or []}}
    conn: dict[str, Any] = {"endpoints": connect or []}
    if mode != "router":
        conn["retry"] = FAST_RETRY["connect"]["retry"]
    d["connect"] = conn
    for k, v in extra.items():
        d[k] = v
    return zenoh.Config.from_json5(json.dumps(d))


class Router:
    """A Python session in router mode on a fixed 127.0.0.1 port; stop() and start() again
    simulate a router outage."""

    def __init__(self, port: int | None = None, tls: dict[str, Any] | None = None,
                 lease_ms: int | None = None, auth: dict[str, Any] | None = None):
        self.port = port or free_port()
        self.tls = tls
        self.lease_ms = lease_ms
        self.auth = auth
        self.session: zenoh.Session | None = None

    @property
    def endpoint(self) -> str:
        return f"{'tls' if self.tls else 'tcp'}/127.0.0.1:{self.port}"

    def start(self) -> "Router":
        link: dict[str, Any] = {}
        if self.tls:
            link["tls"] = self.tls
        if self.lease_ms:
            link["tx"] = {"lease": self.lease_ms, "keep_alive": 4}
        transport: dict[str, Any] = {"link": link} if link else {}
        if self.auth:
            transport["auth"] = self.auth
        extra = {"transport": transport} if transport else {}
        deadline = time.monotonic() + 5
        while True:
            try:
                self.session = zenoh.open(zconfig("router", listen=[self.endpoint], **extra))
                return self
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def stop(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> "Router":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


class Proxy:
    """A TCP relay 127.0.0.1:port -> 127.0.0.1:upstream. ``blackhole`` swallows the bytes both
    ways while the local TCP stack keeps accepting them: the far end "died" and nobody has
    noticed yet (what a cut cable or a dead router looks like until the lease runs out)."""

    def __init__(self, upstream: int):
        self.upstream = upstream
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(16)
        self.listener.settimeout(0.1)
        self.port = self.listener.getsockname()[1]
        self.blackhole = threading.Event()
        self.closed = threading.Event()
        self.socks: list[socket.socket] = []
        self.swallowed = 0
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while not self.closed.is_set():
            try:
                down, _ = self.listener.accept()
            except OSError:
                continue
            try:
                up = socket.create_connection(("127.0.0.1", self.upstream), timeout=2)
            except OSError:
                down.close()
                continue
            self.socks += [down, up]
            for a, b in ((down, up), (up, down)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                if self.blackhole.is_set():
                    self.swallowed += len(data)
                else:
                    dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.close()
            except OSError:
                pass

    def cut(self) -> None:
        """Drop every relayed connection (new ones are accepted)."""
        socks, self.socks = self.socks, []
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    def close(self) -> None:
        self.closed.set()
        self.cut()
        self.listener.close()


def client(endpoint: str, **extra: Any) -> zenoh.Session:
    return zenoh.open(zconfig("client", connect=[endpoint], **extra))


class Collector:
    """An independent subscriber session collecting JSON samples from one key expression."""

    def __init__(self, session: zenoh.Session, key: str):
        self.sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(100_000))
        self.samples: list[tuple[str, Any, dict[str, Any] | None, float]] = []

    def drain(self) -> list[tuple[str, Any, dict[str, Any] | None, float]]:
        while True:
            s = self.sub.try_recv()
            if s is None:
                return self.samples
            raw = s.payload.to_bytes()
            try:
                body: Any = json.loads(raw)
            except ValueError:
                body = raw
            att = json.loads(s.attachment.to_bytes()) if s.attachment is not None else None
            self.samples.append((str(s.key_expr), body, att, time.monotonic()))

    def bodies(self) -> list[Any]:
        return [b for _, b, _, _ in self.drain()]


def first_seen(seqs: list[int]) -> list[int]:
    """De-duplicate on seq keeping first arrival (what a collector does: at-least-once)."""
    seen: set[int] = set()
    out = []
    for s in seqs:
        if s not in seen:
            seen.add(s)
            out.append(s)
    return out


def get_replies(session: zenoh.Session, selector: str, payload: bytes | None = None,
                timeout: float = 3.0) -> list[tuple[bool, Any, Any]]:
    """(ok, body, attachment) for each reply; err bodies decoded from JSON when they are."""
    out = []
    for r in session.get(selector, payload=payload, timeout=timeout):
        if r.ok is not None:
            att = r.ok.attachment
            out.append((True, json.loads(r.ok.payload.to_bytes()),
                        json.loads(att.to_bytes()) if att is not None else None))
        else:
            raw = r.err.payload.to_bytes()
            try:
                body: Any = json.loads(raw)
            except ValueError:
                body = raw
            out.append((False, body, None))
    return out


# -- the unit side --------------------------------------------------------------------------------
def write_unit_config(folder: Path, state_dir: Path) -> Path:
    """The bundled default.toml with an absolute site path and a temporary state folder."""
    text = (CONFIG_DIR / "default.toml").read_text()
    text = text.replace('site = "sites/span_110kv.toml"', f'site = "{CONFIG_DIR / "sites/span_110kv.toml"}"')
    text = text.replace('state_dir = "/var/lib/towerwatch"', f'state_dir = "{state_dir}"')
    path = folder / "unit.toml"
    path.write_text(text)
    return path


class StoreServices:
    """UnitServices over the real config store and outbox (what the daemon wires)."""

    def __init__(self, store: ConfigStore, outbox: Outbox | None = None):
        self.store = store
        self.outbox = outbox

    def get_config(self) -> dict[str, Any]:
        return self.store.config.as_dict()

    def set_config(self, changes: dict[str, Any], source: str) -> dict[str, Any]:
        self.store.apply(changes, source)
        return self.store.config.as_dict()

    def events_since(self, seq: int, limit: int = 1000) -> list[dict[str, Any]]:
        return self.outbox.since(seq, limit) if self.outbox is not None else []


def alarm(seq: int, level: str = "ALARM") -> dict[str, Any]:
    """An event shaped like pipeline.events.AlarmEvent.to_dict() (the link only relies on
    "schema" and "seq")."""
    return {"schema": "towerwatch.alarm/1", "seq": seq, "time": 1_800_000_000.0 + seq,
            "site_id": "demo-110", "unit_id": "u1", "scope": "track", "track_id": 7,
            "hazard_class": "crane", "level": level, "previous_level": "WARNING",
            "distance_m": 4.2, "sigma_m": 0.3, "d_low_m": 3.6, "element": "conductor:L1",
            "threshold_m": 4.6, "rule_id": "demo", "reason": "escalate", "verified": True,
            "rule_status": ""}


# -- certificates ---------------------------------------------------------------------------------
def make_certs(folder: Path) -> Path:
    """CA, server cert (SAN localhost, 127.0.0.1) and a client cert, like make_test_certs.sh."""
    folder.mkdir(parents=True, exist_ok=True)

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True, timeout=60)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=test-ca")
    for name, cn, san in (("server", "localhost", "DNS:localhost,IP:127.0.0.1"),
                          ("client", "unit42", "DNS:unit42")):
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
            "-subj", f"/CN={cn}")
        (folder / f"{name}.ext").write_text(
            f"subjectAltName={san}\nbasicConstraints=CA:FALSE\n"
            "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")
    return folder


def have_openssl() -> bool:
    return shutil.which("openssl") is not None


# -- a unit process (for the kill -9 test) --------------------------------------------------------
def unit_main(argv: list[str]) -> int:
    """python tests/zenoh_helpers.py ENDPOINT PREFIX DB COUNT [INTERVAL_S [auto|manual]]

    Produces alarms max_seq+1 .. COUNT through Bus(outbox, ZenohLink), printing "stored N" after
    each, then "done" once nothing is pending. "auto": the bus ticker resends on its own (as in
    the daemon); "manual": only when a "flush" line arrives on stdin (so a test can first make
    sure its subscriber is reachable). Stops cleanly when stdin closes."""
    import logging
    import threading

    from comms.bus import Bus
    from comms.zenoh_link import ZenohLink
    from pipeline.unit_config import ZenohSection

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    endpoint, prefix, db, count = argv[0], argv[1], argv[2], int(argv[3])
    interval = float(argv[4]) if len(argv) > 4 else 0.0
    manual = len(argv) > 5 and argv[5] == "manual"
    outbox = Outbox(db)
    section = ZenohSection(enabled=True, mode="client", connect=(endpoint,), key_prefix=prefix)
    link = ZenohLink(section, "demo-110", "u1", extra_config=FAST_RETRY, retry_s=(0.1, 0.5))

    class History:
        def get_config(self) -> dict[str, Any]:
            return {}

        def set_config(self, changes: dict[str, Any], source: str) -> dict[str, Any]:
            raise RuntimeError("not here")

        def events_since(self, seq: int, limit: int = 1000) -> list[dict[str, Any]]:
            return outbox.since(seq, limit)

    bus = Bus([link], outbox, tick_s=None if manual else 0.2)
    bus.start(History())                                  # type: ignore[arg-type]
    stop = threading.Event()

    def commands() -> None:
        for line in sys.stdin:
            if line.strip() == "flush":
                bus.flush_pending()
        stop.set()
    threading.Thread(target=commands, daemon=True).start()
    start = outbox.max_seq() + 1
    print(f"resume {start}", flush=True)
    for seq in range(start, count + 1):
        bus.publish("alarm", alarm(seq))
        print(f"stored {seq}", flush=True)
        if interval:
            time.sleep(interval)
    while not stop.is_set() and outbox.pending_count(link.name):
        time.sleep(0.05)
    print("done", flush=True)
    stop.wait(60)
    bus.stop()
    outbox.close()
    return 0


if __name__ == "__main__":
    sys.exit(unit_main(sys.argv[1:]))
