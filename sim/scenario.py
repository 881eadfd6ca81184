"""Scenario files (sim/scenarios/*.toml; format in docs/twin.md): a site, scenery, conditions,
camera disturbances and actors with their motion over time, loaded into plain dataclasses.

Schedules are keyframes ``[[t, value], ...]`` (or a constant); values between keys are eased
(smoothstep), before the first and after the last key they hold. Paths are rows
``[t, x, y]`` or ``[t, x, y, heading_deg]``, interpolated linearly; without a heading column the
actor faces where it drives (and keeps its last heading when it stops).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .actors import CLASSES, FLYING, JOINTS
from .scene import Road, Scenery

REPO = Path(__file__).resolve().parents[1]
SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"


class ScenarioError(ValueError):
    pass


@dataclass
class Schedule:
    t: np.ndarray
    v: np.ndarray

    @staticmethod
    def parse(value: Any, what: str) -> "Schedule":
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return Schedule(np.array([0.0]), np.array([float(value)]))
        try:
            arr = np.asarray(value, float)
        except (TypeError, ValueError):
            raise ScenarioError(f"{what}: expected a number or [[t, value], ...], got {value!r}") from None
        if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) == 0:
            raise ScenarioError(f"{what}: expected a number or [[t, value], ...], got {value!r}")
        if np.any(np.diff(arr[:, 0]) < 0):
            raise ScenarioError(f"{what}: key times must not decrease")
        return Schedule(arr[:, 0].copy(), arr[:, 1].copy())

    def __call__(self, t: float) -> float:
        if len(self.t) == 1 or t <= self.t[0]:
            return float(self.v[0])
        if t >= self.t[-1]:
            return float(self.v[-1])
        k = int(np.searchsorted(self.t, t, side="right")) - 1
        t0, t1 = self.t[k], self.t[k + 1]
        if t1 <= t0:
            return float(self.v[k + 1])
        s = (t - t0) / (t1 - t0)
        s = s * s * (3 - 2 * s)
        return float(self.v[k] + (self.v[k + 1] - self.v[k]) * s)


@dataclass
class Path2D:
    rows: np.ndarray            # (K, 3 or 4)
    heading0: float | None = None

    def at(self, t: float) -> tuple[float, float, float, float]:
        """x, y, heading_deg, distance travelled so far."""
        r = self.rows
        ts = r[:, 0]
        seglen = np.hypot(np.diff(r[:, 1]), np.diff(r[:, 2]))
        cum = np.concatenate([[0.0], np.cumsum(seglen)])
        if len(r) == 1 or t <= ts[0]:
            k, s = 0, 0.0
        elif t >= ts[-1]:
            k, s = len(r) - 2, 1.0
        else:
            k = int(np.searchsorted(ts, t, side="right")) - 1
            s = 0.0 if ts[k + 1] <= ts[k] else (t - ts[k]) / (ts[k + 1] - ts[k])
        if len(r) == 1:
            x, y = r[0, 1], r[0, 2]
            travelled = 0.0
        else:
            x = r[k, 1] + s * (r[k + 1, 1] - r[k, 1])
            y = r[k, 2] + s * (r[k + 1, 2] - r[k, 2])
            travelled = cum[k] + s * seglen[k]
        if r.shape[1] >= 4:
            if len(r) == 1:
                h = r[0, 3]
            else:
                h0, h1 = r[k, 3], r[k + 1, 3]
                dh = (h1 - h0 + 180.0) % 360.0 - 180.0
                h = h0 + s * dh
        else:
            h = None
            # heading of the last segment with motion at or before this one
            kk = k if len(r) > 1 else -1
            while kk >= 0:
                if seglen[kk] > 1e-6:
                    h = math.degrees(math.atan2(r[kk + 1, 1] - r[kk, 1], r[kk + 1, 2] - r[kk, 2]))
                    break
                kk -= 1
            if h is None:
                # not moved yet: the given heading, else the direction it will first drive in
                h = self.heading0
                if h is None:
                    nz = np.flatnonzero(seglen > 1e-6) if len(r) > 1 else np.zeros(0, int)
                    h = 0.0
                    if nz.size:
                        i = nz[0]
                        h = math.degrees(math.atan2(r[i + 1, 1] - r[i, 1], r[i + 1, 2] - r[i, 2]))
        return float(x), float(y), float(h % 360.0), float(travelled)


@dataclass
class ActorSpec:
    ident: int
    cls: str
    path: Path2D
    joints: dict[str, Schedule]
    altitude: Schedule
    style: int | None = None
    appear_s: float = -math.inf
    leave_s: float = math.inf
    phase: float = 0.0


@dataclass
class Bump:
    t: float
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0


@dataclass
class Conditions:
    time_of_day: str = "day"
    sun_azimuth_deg: float = 160.0
    sun_elevation_deg: float = 40.0
    haze: float = 0.0
    rain: float = 0.0
    noise: float = 0.012
    blur: float = 0.0
    exposure: float = 1.0
    jpeg_quality: int = 90
    sway_deg: float = 0.0
    sway_hz: float = 0.3
    light_drift: float = 0.0        # slow brightness change (passing clouds), fraction of exposure


@dataclass
class Scenario:
    name: str
    description: str
    site_path: Path
    site_text: str
    fps: float
    duration_s: float
    size: tuple[int, int]
    scenery: Scenery
    conditions: Conditions
    bumps: list[Bump]
    actors: list[ActorSpec]
    source: str = ""

    @property
    def n_frames(self) -> int:
        return max(1, int(round(self.duration_s * self.fps)))


def list_scenarios() -> list[tuple[str, str]]:
    out = []
    for p in sorted(SCENARIO_DIR.glob("*.toml")):
        try:
            data = tomllib.loads(p.read_text())
            out.append((p.stem, str(data.get("description", "")).strip().splitlines()[0]
                        if data.get("description") else ""))
        except (tomllib.TOMLDecodeError, OSError) as exc:
            out.append((p.stem, f"(unreadable: {exc})"))
    return out


def resolve(name_or_file: str) -> Path:
    p = Path(name_or_file)
    if p.suffix == ".toml" and p.exists():
        return p
    q = SCENARIO_DIR / f"{name_or_file}.toml"
    if q.exists():
        return q
    if p.exists():
        return p
    known = ", ".join(n for n, _ in list_scenarios())
    raise ScenarioError(f"no scenario {name_or_file!r} (not a file; known: {known})")


def load(name_or_file: str) -> Scenario:
    path = resolve(name_or_file)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    return from_dict(data, base=path.parent, source=str(path))


def _site_path(value: str, base: Path) -> Path:
    for root in (base, REPO):
        p = (root / value).resolve()
        if p.exists():
            return p
    raise ScenarioError(f"site file {value!r} not found (relative to {base} or {REPO})")


def from_dict(data: dict[str, Any], base: Path = REPO, source: str = "",
              site_text: str | None = None) -> Scenario:
    known = {"name", "description", "site", "fps", "duration_s", "size", "scenery", "conditions",
             "camera_bumps", "actors"}
    extra = set(data) - known
    if extra:
        raise ScenarioError(f"{source}: unknown keys {sorted(extra)}")
    name = str(data.get("name", Path(source).stem if source else "scenario"))
    if site_text is None:
        if "site" not in data:
            raise ScenarioError(f"{source}: 'site' (path of a site file) is required")
        site_path = _site_path(str(data["site"]), base)
        site_text = site_path.read_text()
    else:
        site_path = Path(data.get("site", "<inline>"))
    fps = float(data.get("fps", 10.0))
    duration = float(data.get("duration_s", 10.0))
    if not (fps > 0 and duration > 0):
        raise ScenarioError(f"{source}: fps and duration_s must be positive")
    size = data.get("size", [640, 360])
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v >= 16 for v in size)):
        raise ScenarioError(f"{source}: size must be [width, height] in pixels, got {size!r}")

    sc = dict(data.get("scenery", {}))
    roads = [Road(np.asarray(r["points"], float), float(r.get("width", 7.0))) for r in sc.pop("roads", [])]
    scenery = Scenery(trees=int(sc.pop("trees", 40)), bushes=int(sc.pop("bushes", 30)),
                      buildings=int(sc.pop("buildings", 3)), roads=roads,
                      clouds=float(sc.pop("clouds", 0.4)),
                      keep_clear=[np.asarray(p, float).reshape(-1, 2) for p in sc.pop("keep_clear", [])],
                      sag_state=sc.pop("sag_state", None))
    if "region" in sc:
        scenery.region = tuple(float(v) for v in sc.pop("region"))
    if sc:
        raise ScenarioError(f"{source}: unknown scenery keys {sorted(sc)}")

    cd = dict(data.get("conditions", {}))
    cond = Conditions()
    for k in list(cd):
        if not hasattr(cond, k):
            raise ScenarioError(f"{source}: unknown conditions key {k!r}")
        setattr(cond, k, type(getattr(cond, k))(cd.pop(k)))
    if cond.time_of_day not in ("day", "dusk", "night_ir"):
        raise ScenarioError(f"{source}: time_of_day must be day, dusk or night_ir")

    bumps = [Bump(float(b["t"]), float(b.get("yaw_deg", 0.0)), float(b.get("pitch_deg", 0.0)),
                  float(b.get("roll_deg", 0.0))) for b in data.get("camera_bumps", [])]

    actors = []
    used = set()
    for i, a in enumerate(data.get("actors", [])):
        what = f"{source}: actors[{i}]"
        cls = a.get("class")
        if cls not in CLASSES:
            raise ScenarioError(f"{what}: class must be one of {', '.join(CLASSES)}, got {cls!r}")
        ident = int(a.get("id", i + 1))
        if not 1 <= ident <= 65535 or ident in used:
            raise ScenarioError(f"{what}: id must be unique in 1..65535")
        used.add(ident)
        rows = np.asarray(a.get("path", [[0.0, 0.0, 0.0]]), float)
        if rows.ndim != 2 or rows.shape[1] not in (3, 4):
            raise ScenarioError(f"{what}: path rows are [t, x, y] or [t, x, y, heading_deg]")
        joints = {}
        for k, v in dict(a.get("joints", {})).items():
            if k not in JOINTS[cls]:
                raise ScenarioError(f"{what}: {cls} has no joint {k!r} (has {', '.join(JOINTS[cls]) or 'none'})")
            joints[k] = Schedule.parse(v, f"{what}.joints.{k}")
        alt = Schedule.parse(a.get("altitude_m", 20.0 if cls == "bird" else (15.0 if cls in FLYING else 0.0)),
                             f"{what}.altitude_m")
        actors.append(ActorSpec(ident, cls, Path2D(rows, None if a.get("heading_deg") is None else float(a["heading_deg"])), joints, alt,
                                a.get("style"), float(a.get("appear_s", -math.inf)),
                                float(a.get("leave_s", math.inf)), float(a.get("phase", 0.0))))
    return Scenario(name=name, description=str(data.get("description", "")).strip(), site_path=site_path,
                    site_text=site_text, fps=fps, duration_s=duration, size=(size[0], size[1]),
                    scenery=scenery, conditions=cond, bumps=bumps, actors=actors, source=source)
