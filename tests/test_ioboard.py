"""IO board protocol and link over a pty pair: a fake board on the master side decodes frames,
checks CRCs, follows the outputs and answers with its inputs; corrupt frames are rejected; the
pty closing gives IO_BOARD_LOST and a new pty at the same path recovers."""
from __future__ import annotations

import binascii
import os
import select
import struct
import threading
import time
import tty

import pytest
import serial

from firmware_host.unit import ioboard as io
from firmware_host.unit.ioboard import (ACK, HEARTBEAT, IO_BOARD_LOST, RELAY, SET_OUTPUTS, SIREN,
                                        STATUS, STROBE, FrameDecoder, IoBoard, Level, cobs_decode,
                                        cobs_encode, crc16_ccitt, encode_frame)
from firmware_host.unit.sources.backoff import Backoff


from conftest import wait_for  # noqa: E402


# -- codec ----------------------------------------------------------------------------------

def test_crc16_ccitt_false_check_value():
    assert crc16_ccitt(b"123456789") == 0x29B1
    assert crc16_ccitt(b"") == 0xFFFF
    data = bytes(range(256)) * 3
    assert crc16_ccitt(data) == binascii.crc_hqx(data, 0xFFFF)     # an independent oracle


@pytest.mark.parametrize("data", [b"", b"\x00", b"\x00\x00", b"\x11\x22\x00\x33",
                                  bytes(range(1, 255)), bytes(range(0, 256)) * 2, b"\x01" * 300])
def test_cobs_roundtrip_and_no_zero_bytes(data):
    enc = cobs_encode(data)
    assert 0 not in enc and len(enc) <= len(data) + 1 + len(data) // 254 + 1
    assert cobs_decode(enc) == data


def test_documented_example_frame():
    """docs/ioboard.md §3 example: SET_OUTPUTS seq 5, outputs 0x07 (ALARM), level 3."""
    frame = encode_frame(SET_OUTPUTS, 5, bytes([0x07, 0x03]))
    body = bytes([0x01, 0x05, 0x07, 0x03])
    crc = crc16_ccitt(body)
    assert frame == cobs_encode(body + struct.pack(">H", crc)) + b"\x00"
    assert frame.hex(" ") == "07 01 05 07 03 b0 70 00"


def test_decoder_rejects_corruption_and_resyncs():
    dec = FrameDecoder()
    good = encode_frame(STATUS, 0, io.status_payload(1, 0, 0, 10, 0))
    flipped = bytearray(good)
    flipped[3] ^= 0x10                                   # one bit on the wire
    truncated = good[:4] + b"\x00"
    noise = b"\xff" * 80 + b"\x00"                       # longer than any frame
    msgs = dec.feed(b"\x00\x00" + bytes(flipped) + truncated + noise + good + good[:5])
    assert [m.type for m in msgs] == [STATUS]
    assert dec.errors == 3
    assert dec.feed(good[5:]) == [io.Message(STATUS, 0, io.status_payload(1, 0, 0, 10, 0))]
    with pytest.raises(ValueError):
        encode_frame(1, 1, b"x" * 33)
    body = bytes([STATUS, 0]) + b"x" * 33                  # one byte over the limit
    assert dec.feed(cobs_encode(body + struct.pack(">H", crc16_ccitt(body))) + b"\x00") == []
    assert dec.last_error.startswith("frame too long")


def test_level_to_outputs_mapping():
    assert io.outputs_for_level(Level.NONE) == 0
    assert io.outputs_for_level("notice") == 0
    assert io.outputs_for_level(2) == STROBE
    assert io.outputs_for_level("ALARM") == SIREN | STROBE | RELAY
    with pytest.raises(ValueError):
        io.outputs_for_level(7)


# -- a fake board on a pty ------------------------------------------------------------------

class FakeBoard:
    """The board end: reads the pty master, decodes with its own decoder (CRC checked), applies
    outputs, ACKs SET_OUTPUTS, answers HEARTBEAT with STATUS. ``link`` is a symlink that always
    points at the current slave (like /dev/serial/by-id/...)."""

    def __init__(self, link: str):
        self.link = link
        self.lock = threading.Lock()
        self.inputs = 0
        self.outputs = 0
        self.received: list[io.Message] = []
        self.bad_from_host = 0
        self.silent = False
        self.corrupt_replies = False
        self.master = self.slave = -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.open()

    def open(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tmp = self.link + ".new"
        os.symlink(os.ttyname(self.slave), tmp)
        os.replace(tmp, self.link)
        self.decoder = FrameDecoder()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Unplug: both pty ends go away."""
        self._stop.set()
        if self._thread:
            self._thread.join(2)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def send(self, msg_type: int, seq: int, payload: bytes, corrupt: bool = False) -> None:
        frame = bytearray(encode_frame(msg_type, seq, payload))
        if corrupt:
            frame[2] ^= 0x01
        os.write(self.master, bytes(frame))

    def status_payload(self) -> bytes:
        return io.status_payload(self.inputs, self.outputs, io.FLAG_BOOTED, 42, self.bad_from_host)

    def set_inputs(self, inputs: int) -> None:
        """An input changed: the board reports it at once (seq 0)."""
        self.inputs = inputs
        self.send(STATUS, 0, self.status_payload())

    def messages(self, msg_type: int) -> list[io.Message]:
        with self.lock:
            return [m for m in self.received if m.type == msg_type]

    def _run(self) -> None:
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.02)
            if not r:
                continue
            try:
                data = os.read(self.master, 256)
            except OSError:
                return
            for msg in self.decoder.feed(data):
                with self.lock:
                    self.received.append(msg)
                if self.silent:
                    continue
                if msg.type == SET_OUTPUTS:
                    self.outputs = msg.payload[0]
                    self.send(ACK, msg.seq, bytes([msg.seq, io.ACK_OK]))
                elif msg.type == HEARTBEAT:
                    _, self.outputs = io.parse_heartbeat(msg.payload)
                    self.send(STATUS, msg.seq, self.status_payload(), corrupt=self.corrupt_replies)
            self.bad_from_host = self.decoder.errors


def pty_factory(port, **kw):
    return serial.serial_for_url(port, **kw)


@pytest.fixture
def board(tmp_path):
    b = FakeBoard(str(tmp_path / "ttyIO"))
    yield b
    b.close()


@pytest.fixture
def host(board):
    h = IoBoard(board.link, 115200, heartbeat_s=0.1,          # default serial_for_url factory
                lost_after_s=0.5, ack_timeout_s=0.2, poll_s=0.02,
                backoff=Backoff(initial=0.05, maximum=0.2, jitter=0.0))
    h.start()
    yield h
    h.stop()


def test_heartbeats_outputs_follow_level_and_inputs_arrive(board, host):
    # connected comes with the first valid frame; the board's input report may follow it
    assert wait_for(lambda: host.status().connected and host.inputs().valid, 3)
    assert host.status().fault is None
    host.set_level(Level.ALARM)
    assert wait_for(lambda: board.outputs == SIREN | STROBE | RELAY, 1)
    assert wait_for(lambda: host.status().outputs_confirmed == 0x07, 1)
    sets = board.messages(SET_OUTPUTS)
    assert sets[-1].payload == bytes([0x07, 3])
    host.set_level("WARNING")
    assert wait_for(lambda: board.outputs == STROBE, 1)
    n0 = len(board.messages(HEARTBEAT))
    time.sleep(0.55)
    beats = board.messages(HEARTBEAT)[n0:]
    assert 2 <= len(beats) <= 8                          # every 0.1 s (loose: a busy CI box)
    counters = [io.parse_heartbeat(m.payload)[0] for m in beats]
    assert counters == list(range(counters[0], counters[0] + len(counters)))
    assert all(io.parse_heartbeat(m.payload)[1] == STROBE for m in beats)
    board.set_inputs(io.DOOR_OPEN)
    assert wait_for(lambda: host.inputs().door_open, 1)
    assert not host.inputs().tamper
    board.set_inputs(io.DOOR_OPEN | io.TAMPER)
    assert wait_for(lambda: host.inputs().tamper, 1)
    st = host.status()
    assert board.bad_from_host == 0 and st.rx_errors == 0 and st.board_rx_errors == 0
    assert st.board_uptime_s == 42 and st.board_flags == io.FLAG_BOOTED and st.level == 2


def test_corrupt_frames_from_the_board_are_rejected(board, host):
    assert wait_for(lambda: host.status().connected, 2)
    board.send(STATUS, 0, io.status_payload(io.TAMPER, 0, 0, 1, 0), corrupt=True)
    os.write(board.master, b"\x13\x37garbage\x00")
    assert wait_for(lambda: host.status().rx_errors >= 2, 1)
    time.sleep(0.15)
    assert not host.inputs().tamper                      # the corrupt report changed nothing
    board.corrupt_replies = True                         # every heartbeat reply is damaged
    assert wait_for(lambda: host.status().fault == IO_BOARD_LOST, 1.5)
    board.corrupt_replies = False
    assert wait_for(lambda: host.status().fault is None, 2)


def test_unacked_outputs_are_resent(board, host):
    assert wait_for(lambda: host.status().connected, 2)
    board.silent = True
    host.set_level(Level.ALARM)
    time.sleep(0.35)
    board.silent = False
    assert len([m for m in board.messages(SET_OUTPUTS) if m.payload[0] == 7]) >= 2


def test_pty_closes_gives_io_board_lost_then_recovers(board, host):
    """Must-show: the IO board pty closes → IO_BOARD_LOST; a new one appears → recovery, and
    the board gets the current outputs at once."""
    assert wait_for(lambda: host.status().connected, 2)
    host.set_level(Level.ALARM)
    assert wait_for(lambda: board.outputs == 7, 1)
    board.close()
    t = time.monotonic()
    assert wait_for(lambda: host.status().fault == IO_BOARD_LOST, 1.0)
    assert time.monotonic() - t < 1.0
    st = host.status()
    assert not st.connected and not host.inputs().valid and st.outputs_confirmed is None
    time.sleep(0.3)                                      # reopen attempts fail meanwhile
    board.received.clear()
    board.outputs = 0
    board.open()                                         # replugged (a new pty behind the link)
    assert wait_for(lambda: host.status().connected, 2)
    st = host.status()
    assert st.fault is None and st.reconnects == 1
    assert wait_for(lambda: host.inputs().valid, 1)     # the first STATUS after the replug
    assert wait_for(lambda: board.outputs == 7, 1)
    assert wait_for(lambda: host.status().outputs_confirmed == 7, 1)


def test_silent_board_is_lost_and_missing_port_retries(tmp_path, board, host):
    assert wait_for(lambda: host.status().connected, 2)
    board.silent = True
    assert wait_for(lambda: host.status().fault == IO_BOARD_LOST, 1.5)
    board.silent = False
    assert wait_for(lambda: host.status().connected, 2)
    nowhere = IoBoard(str(tmp_path / "no-such-tty"), serial_factory=pty_factory,
                      backoff=Backoff(initial=0.05, maximum=0.1))
    with nowhere:
        assert wait_for(lambda: nowhere.status().fault == IO_BOARD_LOST, 1)
        assert "cannot open" in nowhere.status().error


def test_port_is_opened_exclusively(board, host):
    assert wait_for(lambda: host.status().connected, 2)
    second = IoBoard(board.link, backoff=Backoff(initial=0.05, maximum=0.1))
    with second:
        assert wait_for(lambda: second.status().fault == IO_BOARD_LOST, 1)
        assert "lock" in second.status().error.lower()
    assert host.status().connected


def test_reconnect_cycles_leak_no_file_descriptors(board, host):
    def fds() -> int:
        return len(os.listdir("/proc/self/fd"))

    assert wait_for(lambda: host.status().connected, 2)
    baseline = fds()
    for cycle in range(1, 4):
        board.close()
        assert wait_for(lambda: host.status().fault == IO_BOARD_LOST, 1)
        board.open()
        assert wait_for(lambda: host.status().connected, 2)
        assert host.status().reconnects == cycle
    assert wait_for(lambda: fds() == baseline, 1), (fds(), baseline)


def test_an_unmeasured_hazard_shows_the_warning_pattern_on_the_board(board, host):
    """Issue 13: HAZARD_UNMEASURED is a level. A crane cut by the bottom border (no cue) drives the
    unit to WARNING, and the board, which follows the unit level as the daemon hands it on, shows
    the WARNING pattern (strobe)."""
    import copy
    import tomllib

    import numpy as np

    from conftest import SITES_DIR
    from firmware_host.unit.models_loader import Models
    from firmware_host.unit.processing import UnitProcessor
    from pipeline.frame import Frame
    from pipeline.site import site_from_dict
    from pipeline.unit_config import AlarmSection

    site = site_from_dict(copy.deepcopy(tomllib.loads((SITES_DIR / "span_110kv.toml").read_text())))
    up = UnitProcessor(site, (640, 360), AlarmSection(), Models(), oracle_boxes=True)
    truth = {"objects": [{"id": 1, "class": "mobile_crane", "box2d": [200.0, 100.0, 260.0, 359.5]}]}
    image = np.zeros((360, 640, 3), np.uint8)
    assert wait_for(lambda: host.status().connected, 3)
    for k in range(20):
        step = up.step(Frame(k + 1, 1.75e9 + k / 10, image, truth=truth))
        host.set_level(step.unit_level)
    assert step.unit_level == Level.WARNING and "HAZARD_UNMEASURED" in step.result.faults
    assert wait_for(lambda: board.outputs == STROBE, 1)
