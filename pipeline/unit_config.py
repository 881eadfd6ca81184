"""The unit configuration: typed, validated, layered (built-in defaults < TOML file < overrides).

One validator for every source: the operator's TOML, the persisted override file, a Zenoh
`config` set and a Modbus holding-register write all end in ``unit_config_from_layers``.
Pure: callers read the files (comms/config_store.py).
"""
from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field
from typing import Any, Iterator

from .schema import ConfigError, Node, Problems

SOURCE_KINDS = ("replay", "depthai", "opencv")
ZENOH_MODES = ("client", "peer")
PARITIES = ("N", "E", "O")
LOG_LEVELS = ("debug", "info", "warning", "error")

# Keys a remote peer (Zenoh `config` set, Modbus holding registers) may change while running.
# Everything else needs the operator's file and a restart.
LIVE_PREFIXES = ("alarm.",)


@dataclass(frozen=True)
class UnitSection:
    site: str
    state_dir: str
    log_level: str = "info"


@dataclass(frozen=True)
class SourceSection:
    kind: str = "replay"
    uri: str = ""
    fps: float = 15.0
    width: int = 640
    height: int = 360
    realtime: bool = True
    loop: bool = False


@dataclass(frozen=True)
class ModelsSection:
    detector: str = ""
    depth: str = ""
    ppcdo: str = ""
    edge: str = ""            # box-edge model (pipeline/box_edge.py); empty: the detector's bottom edge as it is
    intra_op_threads: int = 2
    score_threshold: float = 0.35
    max_objects: int = 16     # per-frame bound on detections (best score first): DETECTIONS_CAPPED
    overlap: bool = True      # two-stage loop (firmware_host/unit/pipelined.py); false: one frame at a time
    wire_watch: bool = True   # foreign objects on the conductors from the wires' own pixels (pipeline/wire_watch.py)
    slewing_plane: bool = False   # an articulated machine's working parts snapped onto one vertical plane (gcdr)


@dataclass(frozen=True)
class ClassThresholds:
    notice_m: float | None = None
    warning_m: float | None = None
    alarm_m: float | None = None


@dataclass(frozen=True)
class AlarmSection:
    clearance_rule: str = "auto"
    k_sigma: float = 2.0
    raise_s: float = 0.5
    clear_s: float = 3.0
    hysteresis_m: float = 0.5
    lost_s: float = 10.0
    lost_stationary_s: float = 60.0
    warning_margin_m: float = 2.0
    notice_margin_m: float = 5.0
    thresholds: ClassThresholds = ClassThresholds()
    by_class: dict[str, ClassThresholds] = field(default_factory=dict)


@dataclass(frozen=True)
class ZenohTls:
    enabled: bool = False
    root_ca: str = ""
    cert: str = ""
    key: str = ""


@dataclass(frozen=True)
class ZenohSection:
    enabled: bool = False
    mode: str = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    scouting: bool = False
    key_prefix: str = "towerwatch"
    user: str = ""
    password: str = ""
    tls: ZenohTls = ZenohTls()


@dataclass(frozen=True)
class ModbusTcpSection:
    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = 502
    unit_id: int = 1


@dataclass(frozen=True)
class ModbusRtuSection:
    enabled: bool = False
    port: str = "/dev/ttyUSB0"
    baudrate: int = 19200
    parity: str = "E"
    stopbits: int = 1
    unit_id: int = 1


@dataclass(frozen=True)
class ModbusSection:
    unlock_code: int = 0
    unlock_timeout_s: float = 60.0


@dataclass(frozen=True)
class LinksSection:
    zenoh: ZenohSection = ZenohSection()
    modbus_tcp: ModbusTcpSection = ModbusTcpSection()
    modbus_rtu: ModbusRtuSection = ModbusRtuSection()
    modbus: ModbusSection = ModbusSection()


@dataclass(frozen=True)
class IoBoardSection:
    enabled: bool = False
    port: str = "/dev/ttyACM0"
    baudrate: int = 115200


@dataclass(frozen=True)
class StorageSection:
    outbox_max_mb: float = 200.0
    retention_days: float = 90.0
    snapshot_keep: int = 500


@dataclass(frozen=True)
class UnitConfig:
    unit: UnitSection
    source: SourceSection = SourceSection()
    models: ModelsSection = ModelsSection()
    alarm: AlarmSection = AlarmSection()
    links: LinksSection = LinksSection()
    ioboard: IoBoardSection = IoBoardSection()
    storage: StorageSection = StorageSection()

    def as_dict(self) -> dict[str, Any]:
        return _plain(asdict(self))


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


# -- layering ------------------------------------------------------------------------------------
def deep_merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``; tables merge key by key, everything else is replaced."""
    out = copy.deepcopy(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def leaves(data: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted.key, value) for every non-table value."""
    for key, value in data.items():
        path = f"{prefix}.{key}" if prefix else key
        if isinstance(value, dict) and value:
            yield from leaves(value, path)
        else:
            yield path, value


def nested(dotted: dict[str, Any]) -> dict[str, Any]:
    """{"alarm.raise_s": 1} -> {"alarm": {"raise_s": 1}}; nested input passes through."""
    out: dict[str, Any] = {}
    for key, value in dotted.items():
        parts = key.split(".")
        cursor = out
        for part in parts[:-1]:
            nxt = cursor.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError([f"{key}: conflicts with the value given for {part}"])
            cursor = nxt
        if isinstance(value, dict) and isinstance(cursor.get(parts[-1]), dict):
            cursor[parts[-1]] = deep_merge(cursor[parts[-1]], value)
        else:
            cursor[parts[-1]] = value
    return out


def check_live_keys(changes: dict[str, Any]) -> None:
    """Refuse a remote change touching keys that need the operator's file and a restart."""
    bad = [k for k, _ in leaves(changes) if not k.startswith(LIVE_PREFIXES)]
    if bad:
        raise ConfigError([f"{k}: cannot be changed remotely (only {', '.join(p + '*' for p in LIVE_PREFIXES)})"
                           for k in bad])


@dataclass(frozen=True)
class Layer:
    """One config source: its name (shown to the operator) and its nested values."""

    name: str
    data: dict[str, Any]


def unit_config_from_layers(layers: list[Layer]) -> tuple[UnitConfig, dict[str, str]]:
    """Validate the merge of ``layers`` (lowest first). Returns the config and, per dotted key of
    the effective config, the name of the layer it came from ("default" when none set it)."""
    merged: dict[str, Any] = {}
    for layer in layers:
        merged = deep_merge(merged, layer.data)
    config = unit_config_from_dict(merged)
    origin: dict[str, str] = {}
    for key, _ in leaves(config.as_dict()):
        origin[key] = "default"
        for layer in layers:
            if _has_path(layer.data, key):
                origin[key] = layer.name
    return config, origin


_ABSENT = object()


def lookup(data: dict[str, Any], dotted: str, default: Any = None) -> Any:
    """The value at a dotted key path (``alarm.raise_s``) of nested tables, or ``default``."""
    node: Any = data
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return default
        node = node[part]
    return node


def _has_path(data: dict[str, Any], dotted: str) -> bool:
    return lookup(data, dotted, _ABSENT) is not _ABSENT


# -- validation ----------------------------------------------------------------------------------
def unit_config_from_dict(data: dict[str, Any], source: str | None = None) -> UnitConfig:
    problems = Problems()
    root = Node(data, "", problems)
    unit = _unit(root.table("unit"))
    src = _source(root.table("source", required=False))
    models = _models(root.table("models", required=False))
    alarm = _alarm(root.table("alarm", required=False))
    links = _links(root.table("links", required=False))
    ioboard = _ioboard(root.table("ioboard", required=False))
    storage = _storage(root.table("storage", required=False))
    root.finish()
    problems.raise_if_any(source)
    return UnitConfig(unit=unit, source=src, models=models, alarm=alarm, links=links,
                      ioboard=ioboard, storage=storage)


def _section(node: Node | None, cls: type, readers: dict[str, Any]) -> Any:
    """Build dataclass ``cls`` from ``node``, one reader call per field. An absent table gives the
    defaults; a table with a bad value gives the defaults too, the problem having been recorded
    (validation fails as a whole at the end)."""
    if node is None:
        return cls()
    values = {name: read(node) for name, read in readers.items()}
    node.finish()
    return cls() if None in values.values() else cls(**values)


def _unit(node: Node) -> UnitSection | None:
    d = UnitSection("", "")
    values = {
        "site": node.string("site"),
        "state_dir": node.string("state_dir"),
        "log_level": node.string("log_level", d.log_level, choices=LOG_LEVELS),
    }
    node.finish()
    return None if None in values.values() else UnitSection(**values)


def _source(node: Node | None) -> SourceSection:
    d = SourceSection()
    return _section(node, SourceSection, {
        "kind": lambda n: n.string("kind", d.kind, choices=SOURCE_KINDS),
        "uri": lambda n: n.string("uri", d.uri, nonempty=False),
        "fps": lambda n: n.number("fps", d.fps, min=0, exclusive_min=True, max=120,
                                  expected="frames per second in (0, 120]"),
        "width": lambda n: n.integer("width", d.width, min=64, max=8192),
        "height": lambda n: n.integer("height", d.height, min=64, max=8192),
        "realtime": lambda n: n.boolean("realtime", d.realtime),
        "loop": lambda n: n.boolean("loop", d.loop),
    })


def _models(node: Node | None) -> ModelsSection:
    d = ModelsSection()
    return _section(node, ModelsSection, {
        "detector": lambda n: n.string("detector", d.detector, nonempty=False),
        "depth": lambda n: n.string("depth", d.depth, nonempty=False),
        "ppcdo": lambda n: n.string("ppcdo", d.ppcdo, nonempty=False),
        "edge": lambda n: n.string("edge", d.edge, nonempty=False),
        "intra_op_threads": lambda n: n.integer("intra_op_threads", d.intra_op_threads, min=1, max=64),
        "score_threshold": lambda n: n.number("score_threshold", d.score_threshold, min=0.01, max=0.99),
        "max_objects": lambda n: n.integer("max_objects", d.max_objects, min=1, max=256),
        "overlap": lambda n: n.boolean("overlap", d.overlap),
        "wire_watch": lambda n: n.boolean("wire_watch", d.wire_watch),
        "slewing_plane": lambda n: n.boolean("slewing_plane", d.slewing_plane),
    })


def _thresholds(node: Node | None) -> ClassThresholds:
    if node is None:
        return ClassThresholds()
    values = {k: node.number(k, None, min=0, exclusive_min=True, max=1000, unit="m",
                             expected="a clearance in metres, in (0, 1000]")
              for k in ("notice_m", "warning_m", "alarm_m")}
    node.finish()
    given = [(k, v) for k, v in values.items() if v is not None]
    order = {"alarm_m": 0, "warning_m": 1, "notice_m": 2}
    given.sort(key=lambda kv: order[kv[0]])
    for (k1, v1), (k2, v2) in zip(given, given[1:]):
        if v1 > v2:
            node.problems.add(node.key_path(k2), f"expected at least {k1} ({v1:g} m), got {v2:g}")
    return ClassThresholds(**values)


def _alarm(node: Node | None) -> AlarmSection:
    if node is None:
        return AlarmSection()
    d = AlarmSection()
    values = {
        "clearance_rule": node.string("clearance_rule", d.clearance_rule),
        "k_sigma": node.number("k_sigma", d.k_sigma, min=0, max=5),
        "raise_s": node.number("raise_s", d.raise_s, min=0, max=60, unit="s"),
        "clear_s": node.number("clear_s", d.clear_s, min=0, max=600, unit="s"),
        "hysteresis_m": node.number("hysteresis_m", d.hysteresis_m, min=0, max=10, unit="m"),
        "lost_s": node.number("lost_s", d.lost_s, min=0, max=600, unit="s"),
        "lost_stationary_s": node.number("lost_stationary_s", d.lost_stationary_s, min=0, max=3600, unit="s"),
        "warning_margin_m": node.number("warning_margin_m", d.warning_margin_m, min=0, max=50, unit="m"),
        "notice_margin_m": node.number("notice_margin_m", d.notice_margin_m, min=0, max=100, unit="m"),
        "thresholds": _thresholds(node.table("thresholds", required=False)),
    }
    by_class_node = node.table("by_class", required=False)
    by_class: dict[str, ClassThresholds] = {}
    if by_class_node is not None:
        for name in list(by_class_node.data):
            by_class[name] = _thresholds(by_class_node.table(name))
        by_class_node.finish()
    node.finish()
    if values["warning_margin_m"] is not None and values["notice_margin_m"] is not None \
            and values["notice_margin_m"] < values["warning_margin_m"]:
        node.problems.add(node.key_path("notice_margin_m"),
                          f"expected at least warning_margin_m ({values['warning_margin_m']:g} m), "
                          f"got {values['notice_margin_m']:g}")
    if None in values.values():
        return d
    return AlarmSection(**values, by_class=by_class)


def _links(node: Node | None) -> LinksSection:
    if node is None:
        return LinksSection()
    zd, td, rd, md = ZenohSection(), ModbusTcpSection(), ModbusRtuSection(), ModbusSection()
    zenoh_node = node.table("zenoh", required=False)
    tls = ZenohTls()
    if zenoh_node is not None:
        tls_node = zenoh_node.table("tls", required=False)
        tls = _section(tls_node, ZenohTls, {
            "enabled": lambda n: n.boolean("enabled", False),
            "root_ca": lambda n: n.string("root_ca", "", nonempty=False),
            "cert": lambda n: n.string("cert", "", nonempty=False),
            "key": lambda n: n.string("key", "", nonempty=False),
        })
        if tls.enabled and not tls.root_ca:
            zenoh_node.problems.add("links.zenoh.tls.root_ca", "required when tls.enabled is true")
        if bool(tls.cert) != bool(tls.key):
            zenoh_node.problems.add("links.zenoh.tls.key", "cert and key go together (mutual TLS)")
    zenoh = _section(zenoh_node, ZenohSection, {
        "enabled": lambda n: n.boolean("enabled", zd.enabled),
        "mode": lambda n: n.string("mode", zd.mode, choices=ZENOH_MODES),
        "connect": lambda n: _endpoints(n, "connect"),
        "listen": lambda n: _endpoints(n, "listen"),
        "scouting": lambda n: n.boolean("scouting", zd.scouting),
        "key_prefix": lambda n: n.string("key_prefix", zd.key_prefix),
        "user": lambda n: n.string("user", zd.user, nonempty=False),
        "password": lambda n: n.string("password", zd.password, nonempty=False),
        "tls": lambda n: tls,
    })
    tcp = _section(node.table("modbus_tcp", required=False), ModbusTcpSection, {
        "enabled": lambda n: n.boolean("enabled", td.enabled),
        "host": lambda n: n.string("host", td.host),
        "port": lambda n: n.integer("port", td.port, min=1, max=65535),
        "unit_id": lambda n: n.integer("unit_id", td.unit_id, min=1, max=247),
    })
    rtu = _section(node.table("modbus_rtu", required=False), ModbusRtuSection, {
        "enabled": lambda n: n.boolean("enabled", rd.enabled),
        "port": lambda n: n.string("port", rd.port),
        "baudrate": lambda n: n.integer("baudrate", rd.baudrate, min=1200, max=921600),
        "parity": lambda n: n.string("parity", rd.parity, choices=PARITIES),
        "stopbits": lambda n: n.integer("stopbits", rd.stopbits, min=1, max=2),
        "unit_id": lambda n: n.integer("unit_id", rd.unit_id, min=1, max=247),
    })
    modbus = _section(node.table("modbus", required=False), ModbusSection, {
        "unlock_code": lambda n: n.integer("unlock_code", md.unlock_code, min=0, max=65535),
        "unlock_timeout_s": lambda n: n.number("unlock_timeout_s", md.unlock_timeout_s, min=1, max=3600,
                                               unit="s"),
    })
    node.finish()
    return LinksSection(zenoh=zenoh, modbus_tcp=tcp, modbus_rtu=rtu, modbus=modbus)


def _endpoints(node: Node, key: str) -> tuple[str, ...] | None:
    expected = "a list of Zenoh endpoints like \"tcp/127.0.0.1:7447\""
    present, value = node.raw(key, [], expected)
    if not present:
        return ()
    if not isinstance(value, list) or not all(isinstance(v, str) and "/" in v for v in value):
        node.fail(key, expected, value)
        return None
    return tuple(value)


def _ioboard(node: Node | None) -> IoBoardSection:
    d = IoBoardSection()
    return _section(node, IoBoardSection, {
        "enabled": lambda n: n.boolean("enabled", d.enabled),
        "port": lambda n: n.string("port", d.port),
        "baudrate": lambda n: n.integer("baudrate", d.baudrate, min=1200, max=921600),
    })


def _storage(node: Node | None) -> StorageSection:
    d = StorageSection()
    return _section(node, StorageSection, {
        "outbox_max_mb": lambda n: n.number("outbox_max_mb", d.outbox_max_mb, min=1, max=100000),
        "retention_days": lambda n: n.number("retention_days", d.retention_days, min=0.01, max=3650),
        "snapshot_keep": lambda n: n.integer("snapshot_keep", d.snapshot_keep, min=0, max=1000000),
    })
