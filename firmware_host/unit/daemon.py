"""The unit's host process (docs/architecture.md §2); `towerwatch run` (commands/run.py) starts it.

capture thread (the source) → bounded queue → this loop: perception + alarm policy → bus (outbox
first for events, then Zenoh / Modbus) and the IO board. The loop runs the step as two stages
(pipelined.py): the models of the next frame on a worker while this thread finishes the frame
before it, frames and alarms in capture order. Faults are states that go out on every
link; the loop keeps alarming on whatever still works. systemd: READY=1 once models and links
are up, WATCHDOG=1 from this loop only, STATUS= with fps and state, STOPPING=1 on the way out.
"""
from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any, Callable

import cv2

from comms.bus import Bus
from comms.config_store import ConfigChange, ConfigStore, check_thresholds
from comms.messages import FRAME_FAULTS, ConfigChangeEvent, Fault, ObjectsMessage, UnitState
from comms.outbox import Outbox
from pipeline.events import EventSequence, Level
from pipeline.unit import nearest_distance
from pipeline.unit_config import UnitConfig

from . import sdnotify
from .annotate import annotate
from .health import Health, status_line
from .pipelined import CLOSE_TIMEOUT_S, PipelinedStep, Stepped
from .processing import UnitProcessor, load_models
from .sources import make_source

log = logging.getLogger("towerwatch.daemon")

SEQ_MARK_KEY = "event_seq_mark"


class Services:
    """What links may ask of the unit: config get/set through the one change path, history."""

    def __init__(self, store: ConfigStore, outbox: Outbox):
        self.store = store
        self.outbox = outbox

    def get_config(self) -> dict[str, Any]:
        return self.store.config.as_dict()

    def set_config(self, changes: dict[str, Any], source: str) -> dict[str, Any]:
        self.store.apply(changes, source=source)
        return self.store.config.as_dict()

    def events_since(self, seq: int, limit: int = 1000) -> list[dict[str, Any]]:
        return self.outbox.since(seq, limit)


class Daemon:
    def __init__(self, store: ConfigStore, *, source_uri: str | None = None, fast: bool = False,
                 oracle_boxes: bool = False, oracle_depth: bool = False,
                 dai_factory: Callable[[], Any] | None = None,
                 notify: Callable[..., bool] = sdnotify.notify, overlap: bool | None = None,
                 stop_event: threading.Event | None = None):
        self.store = store
        self.notify = notify
        cfg = store.config
        self.site = store.site()
        src_cfg = cfg.source
        if source_uri is not None or fast:
            from dataclasses import replace

            src_cfg = replace(src_cfg, uri=source_uri or src_cfg.uri, realtime=src_cfg.realtime and not fast)
        self.source_cfg = src_cfg
        self.models = load_models(cfg.models, store.resolve, use_config=not oracle_boxes)
        store.state_dir.mkdir(parents=True, exist_ok=True)
        self.outbox = Outbox(store.state_dir / "outbox.sqlite", cfg.storage.outbox_max_mb, cfg.storage.retention_days)
        mark = _int(self.outbox.take_meta(SEQ_MARK_KEY))
        if mark is not None:
            self.outbox.set_meta(SEQ_MARK_KEY, mark)  # read, not consume: a crash now keeps it
        start = EventSequence.resume(mark, self.outbox.max_seq())
        self.sequence = EventSequence(start, reserve=self._reserve_seq)
        self.processor = UnitProcessor(self.site, (src_cfg.width, src_cfg.height), cfg.alarm, self.models,
                                       sequence=self.sequence, oracle_boxes=oracle_boxes,
                                       oracle_depth=oracle_depth, wire_watch=cfg.models.wire_watch,
                                       slewing_plane=cfg.models.slewing_plane)
        self.source = make_source(src_cfg, dai_factory=dai_factory,
                                  **({"with_depth": True} if oracle_depth and src_cfg.kind == "replay" else {}))
        self.links = self._make_links(cfg)
        self.ioboard = self._make_ioboard(cfg)
        self.health = Health()
        self.bus = Bus(self.links, self.outbox, state_source=self.state)
        self.services = Services(store, self.outbox)
        self.watchdog = sdnotify.Watchdog()
        self.stop_event = stop_event if stop_event is not None else threading.Event()
        self.faults: set[str] = set()
        self._last: dict[str, Any] = {"unit_level": Level.NONE, "nearest": None, "track_count": 0}
        self._last_event: tuple[int | None, float | None] = (None, None)
        self._snapshots = store.state_dir / "snapshots"
        self.exit_at_end = False
        # the two-stage loop (pipelined.py) unless [models] overlap = false (or the caller) says
        # one frame at a time
        self.overlap = cfg.models.overlap if overlap is None else overlap
        self.pipeline: PipelinedStep | None = None
        # what _on_config_change would refuse is refused before the save (issue 15): the policy's
        # thresholds for every class it may meet, the detector manifest's classes included
        store.add_check(self._check_config, "alarm policy")
        if store.recheck():  # overrides the manifest's classes refuse: quarantined, run on the file
            self.processor.set_alarm_config(store.config.alarm)
        store.on_change(self._on_config_change)

    # -- construction helpers --------------------------------------------------------------------
    def _reserve_seq(self, mark: int) -> None:
        if not self.outbox.set_meta(SEQ_MARK_KEY, mark):
            raise RuntimeError("cannot persist the event sequence mark")

    def _make_links(self, cfg: UnitConfig) -> list:
        links = []
        if cfg.links.zenoh.enabled:
            from comms.zenoh_link import ZenohLink

            links.append(ZenohLink(cfg.links.zenoh, self.site.site_id, self.site.unit_id, self.store.resolve))
        if cfg.links.modbus_tcp.enabled or cfg.links.modbus_rtu.enabled:
            from comms.modbus.link import ModbusLink

            links.append(ModbusLink.from_config(cfg, voltage_kv=self.site.voltage_kv))
        return links

    def _make_ioboard(self, cfg: UnitConfig):
        if not cfg.ioboard.enabled:
            return None
        from .ioboard import IoBoard

        return IoBoard(cfg.ioboard.port, cfg.ioboard.baudrate)

    def _check_config(self, config: UnitConfig) -> None:
        check_thresholds(config.alarm, self.processor.table, self.site.voltage_kv, self.processor.classes)

    # -- state -----------------------------------------------------------------------------------
    def unit_faults(self) -> set[str]:
        """The daemon's own faults and the config store's (CONFIG_QUARANTINED, CONFIG_NOT_APPLIED)."""
        return set(self.faults) | set(self.store.faults())

    def state(self) -> dict[str, Any]:
        snap = self.health.snapshot()
        st = self.source.status()
        faults = self.unit_faults()
        if st.fault:
            faults.add(st.fault)
        if self.ioboard is not None and self.ioboard.status().fault:
            faults.add(self.ioboard.status().fault)
        th = self.processor.thresholds(None)
        seq, t = self._last_event
        return UnitState(
            site_id=self.site.site_id, unit_id=self.site.unit_id, time=time.time(),
            faults=sorted(faults), unit_level=int(self._last["unit_level"]),
            unit_level_name=Level(self._last["unit_level"]).name,
            nearest=self._last["nearest"], track_count=self._last["track_count"],
            hazard_unmeasured=self._last.get("hazard_unmeasured", []),
            last_event_seq=seq, last_event_time=t, fps=snap.get("fps"),
            latency_ms=snap.get("latency_ms"), temperatures={"cpu_c": snap.get("cpu_temp_c"),
                                                             "camera_c": st.temperature_c},
            thresholds_m={"alarm": th.alarm_m, "warning": th.warning_m, "notice": th.notice_m},
            rule={"id": th.rule_id, "verified": th.verified, "status": th.status},
            voltage_kv=self.site.voltage_kv, source={"connected": st.connected, "frames": st.frames,
                                                     "drops": st.drops, "reconnects": st.reconnects},
            health=snap, config=self.store.status(),
        ).to_dict()

    def _on_config_change(self, config: UnitConfig, change: ConfigChange) -> None:
        """Apply an accepted (saved) change. Should this still fail, the store makes it the fault
        CONFIG_NOT_APPLIED; the change event goes out either way, since the change is saved."""
        try:
            self.processor.set_alarm_config(config.alarm)
        finally:
            done = change.as_dict()
            event = ConfigChangeEvent(seq=self.sequence.next(), time=change.time, site_id=self.site.site_id,
                                      unit_id=self.site.unit_id, source=done["source"], changes=done["changes"])
            self.bus.publish("config", event.to_dict())
            log.info("config changed by %s: %s", change.source, json.dumps(change.as_dict()["changes"]))

    # -- the loop --------------------------------------------------------------------------------
    def run(self) -> int:
        self.bus.start(self.services)
        if self.ioboard is not None:
            self.ioboard.start()
        self.source.start()
        self.notify("READY=1", f"STATUS=running: {self.site.site_id}/{self.site.unit_id}")
        log.info("unit %s/%s running: %d link(s), source %s, %s loop", self.site.site_id, self.site.unit_id,
                 len(self.links), self.source_cfg.kind, "two-stage" if self.overlap else "serial")
        for q in self.store.quarantined():
            log.warning("CONFIG_QUARANTINED: %s (clear: towerwatch config clear-quarantine)", q.reason)
        last_status = 0.0
        self.pipeline = pipe = PipelinedStep(self.processor, overlap=self.overlap)
        try:
            while not self.stop_event.is_set():
                self.watchdog.kick()
                # with a frame in flight, only a frame already waiting is taken: the one in
                # flight never waits for its successor to arrive
                frame = self.source.read(timeout=0.0 if pipe.pending else 0.5)
                if frame is None:
                    for done in pipe.drain():
                        self._process(done)
                    if not (self.exit_at_end and self.source.status().ended):
                        continue
                    # the capture thread says ``ended`` after it queued its last frame, which
                    # may have arrived since the read above: the replay ends when none is left
                    frame = self.source.read(timeout=0.0)
                    if frame is None:
                        break
                for done in pipe.push(frame, time.monotonic()):
                    self._process(done)
                if time.monotonic() - last_status > 2.0:
                    last_status = time.monotonic()
                    self.notify(f"STATUS={status_line(self.health.snapshot(), tuple(sorted(self.unit_faults())))}")
        finally:
            try:   # the frame still in flight goes out too, unless its models hang
                for done in pipe.drain(timeout=CLOSE_TIMEOUT_S):
                    self._process(done)
            except Exception:  # noqa: BLE001 - shutting down whatever happens
                log.exception("finishing the last frame failed")
            finally:
                pipe.close(CLOSE_TIMEOUT_S)
                self.shutdown()
        return 0

    def _process(self, done: Stepped) -> None:
        frame, t_read = done.frame, done.tag
        blind = False
        if done.error is None:
            step = done.output
            self.faults.discard(Fault.MODEL_FAILED)
        else:  # a model that fails at run time is a fault, not a crash
            err = done.error
            log.error("processing frame %d failed", frame.seq, exc_info=(type(err), err, err.__traceback__))
            self.faults.add(Fault.MODEL_FAILED)
            try:   # blind: every level held, the unit at least WARNING (docs/alarms.md §2.10)
                step, blind = self.processor.blind(frame), True
            except Exception:
                log.exception("holding the alarm state through frame %d failed", frame.seq)
                return
        r = step.result
        for f in FRAME_FAULTS if not blind else ():   # a blind frame says nothing of the view
            (self.faults.add if f in r.faults else self.faults.discard)(f)
        for name, ms in r.stage_ms.items():
            self.health.stage(name, ms / 1000.0)
        d, s, near = nearest_distance(r)
        self._last = {"unit_level": step.unit_level, "track_count": sum(1 for t in r.tracks if t.confirmed),
                      "hazard_unmeasured": list(step.hazard_unmeasured),
                      "nearest": None if near is None else {
                          "distance_m": d, "sigma_m": s, "d_low_m": near.clearance.nearest.d_low_m,
                          "hazard_class": near.detection.class_name, "track_id": near.track_id,
                          "element": near.clearance.nearest.element_id}}
        for ev in step.events:
            payload = ev.to_dict()
            self.bus.publish("alarm", payload)
            self._last_event = (ev.seq, ev.time)
            if ev.scope == "unit":
                self._snapshot(frame, step, payload)
        if self.ioboard is not None:
            self.ioboard.set_level(step.unit_level)
        self.bus.publish("objects", ObjectsMessage(frame.seq, frame.t_capture, r.as_dict()["tracks"]).to_dict())
        self.health.frame()
        self.health.latency(time.monotonic() - t_read)

    def _snapshot(self, frame, step, event: dict[str, Any]) -> None:
        img = annotate(frame.image, step.result, self.processor.perception.camera, step.levels, step.unit_level)
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
        if not ok:
            return
        data = jpg.tobytes()
        self.bus.publish(f"snapshot/{event['seq']}", data, attachment={"event": event})
        try:
            self._snapshots.mkdir(parents=True, exist_ok=True)
            (self._snapshots / f"{event['seq']:010d}.jpg").write_bytes(data)
            keep = self.store.config.storage.snapshot_keep
            old = sorted(self._snapshots.glob("*.jpg"))[:-keep or None] if keep else []
            for p in old:
                p.unlink(missing_ok=True)
        except OSError as exc:
            log.warning("snapshot not kept on disk: %s", exc)

    def shutdown(self) -> None:
        self.notify("STOPPING=1")
        self.source.stop()
        if self.ioboard is not None:
            self.ioboard.stop()
        self.bus.stop()
        self.outbox.close()
        log.info("unit stopped")


def _int(v: Any) -> int | None:
    try:
        return int(v)
    except (TypeError, ValueError):
        return None
