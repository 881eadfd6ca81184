"""`towerwatch calibrate`: solve the camera pose from surveyed landmarks and write a calibrated
copy of the site file.

The operator's site file is never edited in place by default: the copy keeps every line and
comment of it and only replaces the values in ``[camera.pose]`` and ``[camera.calibration]``.
Exit codes: 0 written; 2 refused or bad input (nothing written); 1 the write or its re-check
failed.
"""
from __future__ import annotations

import argparse
import csv
import math
import os
import re
import sys
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from pipeline.calibration import METHOD, CalibrationRefused, CalibrationResult, solve_pose
from pipeline.camera import Pose
from pipeline.schema import ConfigError
from pipeline.site import load_site_text
from storage.atomic_file import atomic_write_text

COLUMNS = ("name", "u", "v", "x", "y", "z")
EXIT_OK, EXIT_FAILED, EXIT_REFUSED = 0, 1, 2


class PointsFileError(ValueError):
    """A landmark file problem, naming the file, line and column."""


class SiteEditError(ValueError):
    """The site file's layout does not allow a textual pose update."""


@dataclass(frozen=True)
class Landmarks:
    names: tuple[str, ...]
    image_points: np.ndarray
    site_points: np.ndarray
    lines: tuple[int, ...]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate", help="solve the camera pose from landmarks and write a calibrated site file",
        description="Solve the camera extrinsics from image <-> site landmark pairs (PnP with "
                    "RANSAC and LM refinement) and write a copy of the site file with the new "
                    "[camera.pose] and [camera.calibration].")
    p.add_argument("--site", required=True, metavar="SITE.toml", help="the site file to calibrate")
    p.add_argument("--points", required=True, metavar="POINTS.csv",
                   help="landmarks: CSV with header name,u,v,x,y,z (pixels, site metres); # comments")
    p.add_argument("--out", metavar="OUT.toml",
                   help="where to write the calibrated copy (default: <site>.calibrated.toml beside it)")
    p.add_argument("--max-rms", type=_positive_px, default=2.0, metavar="PX",
                   help="refuse when the inlier reprojection RMS exceeds this (default 2.0 px)")
    p.add_argument("--ransac-px", type=_positive_px, default=4.0, metavar="PX",
                   help="a point farther than this from the consensus pose is an outlier (default 4.0)")
    p.add_argument("--force", action="store_true",
                   help="allow --out to name the input site file itself and replace it")
    p.set_defaults(func=run)


def _positive_px(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number of pixels, got {text!r}")
    return value


def run(args: argparse.Namespace) -> int:
    site_path = Path(args.site)
    out_path = Path(args.out) if args.out else site_path.with_name(f"{site_path.stem}.calibrated.toml")
    try:
        site_text = site_path.read_text(encoding="utf-8")
        site = load_site_text(site_text, source=str(site_path))
        landmarks = parse_points_csv(Path(args.points).read_text(encoding="utf-8-sig"),
                                     source=str(args.points))
    except (OSError, ConfigError, PointsFileError) as exc:
        return _refuse(str(exc))
    if _is_same_file(site_path, out_path) and not (args.out and args.force):
        return _refuse(f"{out_path} is the input site file: to replace it, name it with --out "
                       f"and add --force")

    old = site.camera.pose
    try:
        result = solve_pose(landmarks.image_points, landmarks.site_points, site.camera.intrinsics,
                            ransac_px=args.ransac_px, max_rms_px=args.max_rms,
                            names=landmarks.names)
    except CalibrationRefused as exc:
        if exc.result is not None:
            print(format_residuals(landmarks, exc.result))
        return _refuse(f"calibration refused: {exc.reason}")

    print(format_residuals(landmarks, result))
    print()
    print(format_pose(result, old))
    for w in result.warnings:
        print(f"warning: {w}")

    calibration = {"rms_px": result.rms_px, "points": result.n_inliers, "method": METHOD,
                   "date": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
    new_pose = _near_old_yaw(result.pose, old.yaw_deg)
    try:
        new_text = rewrite_site_text(site_text, new_pose, calibration)
        load_site_text(new_text, source=str(out_path))
    except (SiteEditError, ConfigError) as exc:
        return _refuse(f"cannot update {site_path} automatically: {exc}")

    try:
        mode = site_path.stat().st_mode & 0o777
        atomic_write_text(out_path, new_text, mode=mode)
        written = load_site_text(out_path.read_text(encoding="utf-8"), source=str(out_path))
    except (OSError, ConfigError) as exc:
        print(f"error: writing {out_path} failed: {exc}", file=sys.stderr)
        return EXIT_FAILED
    moved = float(np.linalg.norm(written.camera.pose.centre - new_pose.centre))
    if moved > 1e-3:
        print(f"error: {out_path} re-loads with a pose {moved:.3f} m from the solved one",
              file=sys.stderr)
        return EXIT_FAILED
    print(f"\nwrote {out_path} (re-loaded and valid)")
    return EXIT_OK


def _refuse(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    print("nothing written", file=sys.stderr)
    return EXIT_REFUSED


def _is_same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _near_old_yaw(pose: Pose, old_yaw: float) -> Pose:
    """The same pose with yaw written in the operator's convention (e.g. -10 rather than 350)."""
    yaw = pose.yaw_deg + 360.0 * round((old_yaw - pose.yaw_deg) / 360.0)
    if not -360.0 <= yaw <= 360.0:
        yaw = pose.yaw_deg
    return Pose(pose.position, yaw, pose.pitch_deg, pose.roll_deg)


def parse_points_csv(text: str, source: str = "points.csv") -> Landmarks:
    """Landmarks from CSV text: a header naming the columns name,u,v,x,y,z (any order), then one
    landmark a row; blank lines and anything after '#' are ignored."""
    header: dict[str, int] | None = None
    names: list[str] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    seen: dict[str, int] = {}
    for lineno, raw in enumerate(text.removeprefix("\ufeff").splitlines(), 1):
        line = raw.split("#", 1)[0]
        if not line.strip():
            continue
        fields = [f.strip() for f in next(csv.reader([line]))]
        where = f"{source}:{lineno}"
        if header is None:
            header = _header(fields, where)
            continue
        if len(fields) != len(header):
            raise PointsFileError(f"{where}: expected {len(header)} columns "
                                  f"({', '.join(header)}), got {len(fields)}")
        name = fields[header["name"]]
        if not name:
            raise PointsFileError(f"{where}: column 'name': empty landmark name")
        if name in seen:
            raise PointsFileError(f"{where}: column 'name': landmark {name!r} already given on "
                                  f"line {seen[name]}")
        values = []
        for col in COLUMNS[1:]:
            cell = fields[header[col]]
            try:
                value = float(cell)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                unit = "pixels" if col in "uv" else "metres"
                raise PointsFileError(f"{where}: column '{col}' (column {header[col] + 1}): "
                                      f"expected a number of {unit}, got {cell!r}")
            values.append(value)
        seen[name] = lineno
        names.append(name)
        rows.append(values)
        lines.append(lineno)
    if header is None:
        raise PointsFileError(f"{source}: empty: expected a header line {','.join(COLUMNS)}")
    if not rows:
        raise PointsFileError(f"{source}: no landmark rows after the header")
    arr = np.array(rows, dtype=float)
    return Landmarks(tuple(names), arr[:, :2], arr[:, 2:], tuple(lines))


def _header(fields: list[str], where: str) -> dict[str, int]:
    cols = [f.lower() for f in fields]
    unknown = [c for c in cols if c not in COLUMNS]
    missing = [c for c in COLUMNS if c not in cols]
    if unknown or missing or len(set(cols)) != len(cols):
        parts = []
        if missing:
            parts.append("missing " + ", ".join(missing))
        if unknown:
            parts.append("unknown " + ", ".join(repr(c) for c in unknown))
        if len(set(cols)) != len(cols):
            parts.append("repeated columns")
        raise PointsFileError(f"{where}: header must name the columns {','.join(COLUMNS)} "
                              f"({'; '.join(parts)})")
    return {c: i for i, c in enumerate(cols)}


def format_residuals(landmarks: Landmarks, result: CalibrationResult) -> str:
    width = max(8, *(len(n) for n in landmarks.names))
    out = [f"{'landmark':<{width}}  {'u':>8} {'v':>8}  {'reproj u':>8} {'reproj v':>8}  "
           f"{'resid px':>8}"]
    for i, name in enumerate(landmarks.names):
        u, v = landmarks.image_points[i]
        ru, rv = result.reprojected_uv[i]
        flag = "" if result.inliers[i] else "  OUTLIER (not used)"
        out.append(f"{name:<{width}}  {u:8.1f} {v:8.1f}  {ru:8.1f} {rv:8.1f}  "
                   f"{result.residuals_px[i]:8.2f}{flag}")
    out.append(f"RMS {result.rms_px:.2f} px over {result.n_inliers} of {result.n_points} points")
    return "\n".join(out)


def format_pose(result: CalibrationResult, old: Pose) -> str:
    p, s = result.pose, result.position_sigma_m
    a = result.angle_sigma_deg
    d = p.centre - old.centre
    dyaw = (p.yaw_deg - old.yaw_deg + 180.0) % 360.0 - 180.0
    return "\n".join([
        f"position  x {p.position[0]:.3f}  y {p.position[1]:.3f}  z {p.position[2]:.3f} m   "
        f"(1-sigma {s[0]:.3f} / {s[1]:.3f} / {s[2]:.3f} m)",
        f"angles    yaw {p.yaw_deg:.4f}  pitch {p.pitch_deg:.4f}  roll {p.roll_deg:.4f} deg   "
        f"(1-sigma {a[0]:.4f} / {a[1]:.4f} / {a[2]:.4f} deg)",
        f"change    position {d[0]:+.3f} {d[1]:+.3f} {d[2]:+.3f} m ({np.linalg.norm(d):.3f} m); "
        f"yaw {dyaw:+.4f}  pitch {p.pitch_deg - old.pitch_deg:+.4f}  "
        f"roll {p.roll_deg - old.roll_deg:+.4f} deg",
    ])


# -- textual TOML editing ---------------------------------------------------------------------

_HEADER = re.compile(r"^\s*\[(?!\[)\s*([^\[\]]+?)\s*\]\s*(#.*)?$")
_ARRAY_HEADER = re.compile(r"^\s*\[\[")
_KEY = re.compile(r"^(\s*)([A-Za-z0-9_\-]+|\"[^\"]*\"|'[^']*')(\s*=\s*)")


@dataclass
class _Entry:
    """One ``key = value`` at table level: its first and last line (multi-line arrays)."""

    key: str
    first: int
    last: int


@dataclass
class _Table:
    name: str
    header: int
    end: int
    entries: list[_Entry]


def _normalise_table_name(name: str) -> str:
    return ".".join(part.strip().strip("\"'") for part in name.split("."))


def _scan_tables(lines: list[str]) -> list[_Table]:
    """Tables of a TOML text by line: headers, and key entries with the lines they span.
    Brackets and triple-quoted strings are tracked so multi-line values are never mistaken for
    headers."""
    tables: list[_Table] = [_Table("", -1, len(lines), [])]
    depth = 0
    in_string: str | None = None
    for i, line in enumerate(lines):
        top = depth == 0 and in_string is None
        if top and (_ARRAY_HEADER.match(line) or _HEADER.match(line)):
            m = _HEADER.match(line)
            name = _normalise_table_name(m.group(1)) if m else "[[array]]"
            tables[-1].end = i
            tables.append(_Table(name, i, len(lines), []))
            continue
        if top:
            km = _KEY.match(line)
            if km:
                tables[-1].entries.append(_Entry(km.group(2).strip("\"'"), i, i))
        depth, in_string = _scan_line(line, depth, in_string)
        if not top and tables[-1].entries:
            tables[-1].entries[-1].last = i
    return tables


def _scan_line(line: str, depth: int, in_string: str | None) -> tuple[int, str | None]:
    j = 0
    n = len(line)
    while j < n:
        if in_string is not None:
            if in_string in ('"', '"""') and line[j] == "\\":
                j += 2
                continue
            if line.startswith(in_string, j):
                j += len(in_string)
                in_string = None
                continue
            j += 1
            continue
        c = line[j]
        if c == "#":
            break
        if c in "\"'":
            triple = c * 3
            in_string = triple if line.startswith(triple, j) else c
            j += len(in_string)
            continue
        if c in "[{":
            depth += 1
        elif c in "]}":
            depth = max(0, depth - 1)
        j += 1
    if in_string in ('"', "'"):
        in_string = None
    return depth, in_string


def _trailing_comment(line: str) -> str:
    """The ``  # comment`` after a value on this line, with its leading spaces, or ''."""
    body = line.rstrip("\r\n")
    in_string = None
    j = 0
    while j < len(body):
        c = body[j]
        if in_string:
            if c == "\\" and in_string == '"':
                j += 2
                continue
            if c == in_string:
                in_string = None
        elif c in "\"'":
            in_string = c
        elif c == "#":
            k = j
            while k > 0 and body[k - 1] in " \t":
                k -= 1
            return body[k:]
        j += 1
    return ""


def _set_values(lines: list[str], table: _Table, values: dict[str, str], newline: str) -> list[str]:
    """Replace (or add) ``key = value`` entries of one table, keeping indentation, the text
    around '=' and trailing comments."""
    out = list(lines)
    done = set()
    for entry in sorted(table.entries, key=lambda e: -e.first):
        if entry.key not in values or entry.key in done:
            continue
        first = out[entry.first]
        km = _KEY.match(first)
        comment = _trailing_comment(first) if entry.first == entry.last else ""
        ending = newline if out[entry.last].endswith(("\n", "\r")) else ""
        new = f"{km.group(1)}{km.group(2)}{km.group(3)}{values[entry.key]}{comment}{ending}"
        out[entry.first:entry.last + 1] = [new]
        done.add(entry.key)
    missing = [k for k in values if k not in done]
    if missing:
        anchor = _insertion_line(out, table)
        if anchor > 0 and not out[anchor - 1].endswith(("\n", "\r")):
            out[anchor - 1] += newline
        out[anchor:anchor] = [f"{k} = {values[k]}{newline}" for k in missing]
    return out


def _insertion_line(lines: list[str], table: _Table) -> int:
    """Line index just after the table's last entry (or its header), in the edited lines."""
    fresh = _scan_tables(lines)
    for t in fresh:
        if t.header == table.header:
            return (t.entries[-1].last if t.entries else t.header) + 1
    raise SiteEditError(f"lost track of table [{table.name}]")


def _toml_str(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _decimal_text(value: float, digits: int) -> str:
    text = f"{value:.{digits}f}"
    return text.lstrip("-") if float(text) == 0 else text


def rewrite_site_text(text: str, pose: Pose, calibration: dict) -> str:
    """The site file text with new ``[camera.pose]`` values and a written or replaced
    ``[camera.calibration]`` table; every other line is kept byte for byte."""
    newline = "\r\n" if "\r\n" in text else "\n"
    lines = text.splitlines(keepends=True)
    pose_values = {
        "position": "[" + ", ".join(_decimal_text(c, 3) for c in pose.position) + "]",
        "yaw_deg": _decimal_text(pose.yaw_deg, 4),
        "pitch_deg": _decimal_text(pose.pitch_deg, 4),
        "roll_deg": _decimal_text(pose.roll_deg, 4),
    }
    cal_values = {
        "rms_px": _decimal_text(float(calibration["rms_px"]), 3),
        "points": str(int(calibration["points"])),
        "method": _toml_str(str(calibration["method"])),
        "date": _toml_str(str(calibration["date"])),
    }
    tables = {t.name: t for t in _scan_tables(lines) if t.header >= 0}
    if "camera.pose" not in tables:
        raise SiteEditError("no [camera.pose] table (a pose written as an inline table or with "
                            "dotted keys must be turned into a [camera.pose] table first)")
    lines = _set_values(lines, tables["camera.pose"], pose_values, newline)
    tables = {t.name: t for t in _scan_tables(lines) if t.header >= 0}
    if "camera.calibration" in tables:
        lines = _set_values(lines, tables["camera.calibration"], cal_values, newline)
    else:
        at = _insertion_line(lines, tables["camera.pose"])
        if at > 0 and not lines[at - 1].endswith(("\n", "\r")):
            lines[at - 1] += newline
        block = [newline, f"[camera.calibration]{newline}"]
        block += [f"{k} = {v}{newline}" for k, v in cal_values.items()]
        lines[at:at] = block
    return "".join(lines)
