"""Helpers for the Modbus tests: a unit config in tmp, UnitServices over a ConfigStore, a pty pair
standing in for an RS-485 line, raw Modbus/TCP frames and a model of what the server must answer."""
from __future__ import annotations

import os
import pty
import select
import socket
import struct
import threading
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from comms import register_map as rm
from comms.config_store import ConfigStore

from conftest import CONFIG_DIR

UNLOCK_CODE = 1234


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_unit_config(tmp_path: Path, unlock_code: int = UNLOCK_CODE) -> Path:
    """The bundled config with an absolute site path, a state folder in tmp_path and Modbus
    writes enabled with ``unlock_code``."""
    text = (CONFIG_DIR / "default.toml").read_text()
    assert "unlock_code = 0 " in text
    text = text.replace("unlock_code = 0 ", f"unlock_code = {unlock_code} ")
    text = text.replace('site = "sites/span_110kv.toml"', f'site = "{CONFIG_DIR / "sites/span_110kv.toml"}"')
    text = text.replace('state_dir = "/var/lib/towerwatch"', f'state_dir = "{tmp_path / "state"}"')
    path = tmp_path / "unit.toml"
    path.write_text(text)
    return path


class StoreServices:
    """UnitServices over a ConfigStore, as the daemon provides them."""

    def __init__(self, store: ConfigStore):
        self.store = store
        self.calls: list[tuple[dict[str, Any], str]] = []

    def get_config(self) -> dict[str, Any]:
        return self.store.config.as_dict()

    def set_config(self, changes: dict[str, Any], source: str) -> dict[str, Any]:
        self.calls.append((dict(changes), source))
        self.store.apply(changes, source)
        return self.store.config.as_dict()

    def events_since(self, seq: int, limit: int = 1000) -> list[dict[str, Any]]:
        return []


class PtyLine:
    """Two pty pairs bridged by a thread: the server opens ``server_port``, the client
    ``client_port``; bytes written on one side come out on the other (a two-node RS-485 line)."""

    def __init__(self) -> None:
        self._m1, s1 = pty.openpty()
        self._m2, s2 = pty.openpty()
        for fd in (s1, s2):
            tty.setraw(fd)
        self._slaves = (s1, s2)
        self.server_port, self.client_port = os.ttyname(s1), os.ttyname(s2)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._bridge, name="pty-bridge", daemon=True)
        self._thread.start()

    def _bridge(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._m1, self._m2], [], [], 0.05)
                for fd in ready:
                    data = os.read(fd, 4096)
                    os.write(self._m2 if fd == self._m1 else self._m1, data)
            except OSError:
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        for fd in (self._m1, self._m2, *self._slaves):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "PtyLine":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# -- raw Modbus/TCP -------------------------------------------------------------------------------
def mbap(tid: int, uid: int, pdu: bytes, *, pid: int = 0, length: int | None = None) -> bytes:
    n = len(pdu) + 1 if length is None else length
    return struct.pack(">HHHB", tid & 0xFFFF, pid & 0xFFFF, n & 0xFFFF, uid & 0xFF) + pdu


@dataclass(frozen=True)
class Expect:
    """What the server must answer to one raw frame: nothing (``kind`` "none"), a normal response
    ("ok", with ``count`` registers for a read) or an exception with one of ``codes``."""

    kind: str
    fc: int = 0
    codes: tuple[int, ...] = ()
    count: int = 0
    tid: int = 0
    uid: int = 0


def expect(frame: bytes, unit_id: int = 1, last_seq: int = 0) -> Expect:
    """The answer the server owes ``frame`` (sent alone on a fresh connection), with writes
    locked and ``UNLOCK_CODE`` never sent. Mirrors the MBAP framing of pymodbus 3.16 (a frame
    with a non-zero protocol id or fewer bytes than its length field is waited on, not answered;
    more than 264 bytes at once empty its buffer) and the rules of docs/modbus.md."""
    if len(frame) < 8 or len(frame) > 264:  # longer than any legal ADU (260): dropped whole
        return Expect("none")
    tid, pid, length, uid = struct.unpack(">HHHB", frame[:7])
    msg_len = length + 6
    if pid != 0 or len(frame) < msg_len:
        return Expect("none")
    if msg_len == 8 and len(frame) == 9:
        msg_len = 9
    pdu = frame[7:msg_len]
    if not pdu:
        return Expect("none")
    fc, body = pdu[0], pdu[1:]
    exc = lambda *codes: Expect("exc", (fc & 0x7F) | 0x80, codes, tid=tid, uid=uid)  # noqa: E731
    if uid != unit_id:
        return exc(0x0B)
    if fc not in (3, 4, 6, 16):
        return exc(1)
    if fc in (3, 4):
        if len(body) < 4:
            return exc(3)
        address, count = struct.unpack(">HH", body[:4])
        if not 1 <= count <= 125:
            return exc(3)
        size = rm.TABLE_SIZE[rm.INPUT if fc == 4 else rm.HOLDING]
        if address + count > size:
            return exc(2)
        return Expect("ok", fc, count=count, tid=tid, uid=uid)
    if fc == 6:
        if len(body) < 4:
            return exc(3)
        address, value = struct.unpack(">HH", body[:4])
        values = [value]
    else:
        if len(body) < 5:
            return exc(3)
        address, count, byte_count = struct.unpack(">HHB", body[:5])
        if not 1 <= count <= 123 or byte_count != 2 * count or len(body) - 5 != byte_count:
            return exc(3)
        values = [struct.unpack(">H", body[5 + 2 * i:7 + 2 * i])[0] for i in range(count)]
    end = address + len(values)
    if end > rm.TABLE_SIZE[rm.HOLDING]:
        return exc(2)
    if any(not p.writable for p in rm.points_at(rm.HOLDING, address, len(values))):
        return exc(2)
    try:
        parts = rm.split_write(address, values)
    except rm.WriteRefused as refused:
        return exc(refused.code)
    p, words = parts[0]
    if p.name == "unlock":
        raw = p.decode_raw(words)
        assert raw != UNLOCK_CODE, "the fuzzer must never send the unlock code"
        return Expect("ok", fc, tid=tid, uid=uid) if raw == 0 else exc(3, 6)
    if p.name == "acknowledge":
        return Expect("ok", fc, tid=tid, uid=uid) if p.decode_raw(words) <= last_seq else exc(3)
    return exc(1)  # a config write while locked


def read_answers(sock: socket.socket, n: int) -> list[bytes]:
    """``n`` MBAP responses from a stream (fewer if it times out or closes first)."""
    data, out = b"", []
    while len(out) < n:
        while len(data) >= 6 and len(data) >= 6 + struct.unpack(">H", data[4:6])[0]:
            size = 6 + struct.unpack(">H", data[4:6])[0]
            out.append(data[:size])
            data = data[size:]
        if len(out) >= n:
            break
        try:
            chunk = sock.recv(4096)
        except (socket.timeout, TimeoutError, ConnectionError):
            break
        if not chunk:
            break
        data += chunk
    return out


def read_answer(sock: socket.socket) -> bytes:
    """One MBAP response (or what came before EOF/timeout)."""
    data = b""
    while True:
        try:
            chunk = sock.recv(512)
        except (socket.timeout, TimeoutError, ConnectionError):
            return data
        if not chunk:
            return data
        data += chunk
        if len(data) >= 6 and len(data) >= 6 + struct.unpack(">H", data[4:6])[0]:
            return data
