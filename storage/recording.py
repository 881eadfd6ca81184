"""Recording folders (docs/recording.md): the writer the twin and the unit use, and the reader
that replay, evaluation and training use.

A recording is a folder of JPEG frames with a JSON-lines index, optional metric depth, instance
masks and truth. The index line of a frame is written last, so a frame exists once its line does;
meta.json is written last of all, so a folder without it is an unfinished recording. The reader
never raises on a damaged entry: it records a FrameProblem and goes on with the next frame.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator

import cv2
import numpy as np

from pipeline.frame import Frame

from .atomic_file import atomic_write_text

FORMAT = "towerwatch-recording"
VERSION = 1

META = "meta.json"
SITE = "site.toml"
INDEX = "frames.jsonl"
TRUTH = "truth.jsonl"
FRAMES_DIR = "frames"
DEPTH_DIR = "depth"
MASKS_DIR = "masks"

DEPTH_NONE = 0
DEPTH_BEYOND = 65535
DEPTH_MAX_FINITE = 65534

_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"
_RECORDING_ENTRIES = (META, META + ".tmp", INDEX, TRUTH, SITE, FRAMES_DIR, DEPTH_DIR, MASKS_DIR)


def frame_file(seq: int) -> str:
    """Relative path of a frame image: frames/000001.jpg (at least 6 digits)."""
    return f"{FRAMES_DIR}/{seq:06d}.jpg"


def depth_file(seq: int) -> str:
    """Relative path of a frame's depth PNG: depth/000001.png."""
    return f"{DEPTH_DIR}/{seq:06d}.png"


def mask_file(seq: int) -> str:
    """Relative path of a frame's instance mask PNG: masks/000001.png."""
    return f"{MASKS_DIR}/{seq:06d}.png"


def encode_depth(depth_m: np.ndarray, unit_m: float) -> np.ndarray:
    """Metres (float) to stored uint16: NaN, zero, negative and -inf become 0 (no depth), +inf
    and anything past 65534 units become 65535 (beyond range); a positive depth under half a
    unit is stored as 1 so that it never reads back as "no depth"."""
    d = np.asarray(depth_m, dtype=np.float64)
    units = np.zeros(d.shape, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    units[valid] = np.rint(d[valid] / unit_m)
    out = np.clip(units, 1, DEPTH_MAX_FINITE).astype(np.uint16)
    out[~valid] = DEPTH_NONE
    out[valid & (units > DEPTH_MAX_FINITE)] = DEPTH_BEYOND
    out[np.isposinf(d)] = DEPTH_BEYOND
    return out


def decode_depth(raw: np.ndarray, unit_m: float) -> np.ndarray:
    """Stored uint16 to float32 metres: 0 -> NaN, 65535 -> +inf."""
    depth = (raw.astype(np.float64) * unit_m).astype(np.float32)
    depth[raw == DEPTH_NONE] = np.nan
    depth[raw == DEPTH_BEYOND] = np.inf
    return depth


def _json_default(value: Any) -> Any:
    """Lets truth dicts carry numpy scalars and arrays."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _holds_recording(path: Path) -> bool:
    return (path / INDEX).exists() or (path / META).exists()


class RecordingWriter:
    """Writes one recording folder frame by frame; ``close()`` (or leaving the ``with`` block
    normally) writes meta.json atomically and so marks the recording finished. Leaving the
    ``with`` block by an exception closes the files without meta.json: the folder then reads as
    the unfinished recording it is."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        fps: float,
        width: int,
        height: int,
        site_text: str | None = None,
        source: dict[str, Any] | None = None,
        depth_unit_m: float = 0.001,
        jpeg_quality: int = 92,
        overwrite: bool = False,
    ):
        if not _is_positive_number(fps):
            raise ValueError(f"fps must be a positive number, got {fps!r}")
        for name, value in (("width", width), ("height", height)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not _is_positive_number(depth_unit_m):
            raise ValueError(f"depth_unit_m must be a positive number of metres, got {depth_unit_m!r}")
        if not isinstance(jpeg_quality, (int, np.integer)) or not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be an integer 1..100, got {jpeg_quality!r}")
        if source is not None and not isinstance(source, dict):
            raise ValueError(f"source must be a dict, got {type(source).__name__}")
        if site_text is not None and not isinstance(site_text, str):
            raise ValueError(f"site_text must be the site file's text (str), got {type(site_text).__name__}")
        self.source = dict(source or {})
        try:
            json.dumps(self.source, default=_json_default, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise ValueError(f"source is not strict JSON ({e})") from e

        self.path = Path(path)
        self.fps = float(fps)
        self.width = int(width)
        self.height = int(height)
        self.depth_unit_m = float(depth_unit_m)
        self.jpeg_quality = int(jpeg_quality)
        self.created = datetime.now(timezone.utc).isoformat(timespec="seconds")
        self.frame_count = 0
        self.last_seq = 0
        self._has = {"depth": False, "masks": False, "truth": False}
        self._closed = False
        self._truth_file = None

        self._prepare_folder(overwrite)
        (self.path / FRAMES_DIR).mkdir()
        if site_text is not None:
            with open(self.path / SITE, "w", encoding="utf-8", newline="") as f:
                f.write(site_text)
        self._index_file = open(self.path / INDEX, "a", encoding="utf-8", newline="\n")

    def _prepare_folder(self, overwrite: bool) -> None:
        p = self.path
        if p.exists() and not p.is_dir():
            raise FileExistsError(f"{p} exists and is not a folder")
        if p.is_dir() and any(p.iterdir()):
            if not _holds_recording(p):
                raise FileExistsError(
                    f"{p} is not empty and holds no recording; refusing to write into it")
            if not overwrite:
                raise FileExistsError(
                    f"{p} already holds a recording; pass overwrite=True to replace it")
            for name in _RECORDING_ENTRIES:
                entry = p / name
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                elif entry.exists() or entry.is_symlink():
                    entry.unlink()
        p.mkdir(parents=True, exist_ok=True)

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._close_files()

    def write(
        self,
        image_bgr: np.ndarray,
        t_capture: float,
        *,
        depth: np.ndarray | None = None,
        mask: np.ndarray | None = None,
        truth: dict[str, Any] | None = None,
        seq: int | None = None,
    ) -> int:
        """Writes one frame and returns its seq. Everything is validated and encoded before the
        first byte is written, so a ValueError leaves the recording as it was."""
        if self._closed:
            raise ValueError(f"recording writer for {self.path} is closed")
        seq = self._check_seq(seq)
        if not _is_finite_number(t_capture):
            raise ValueError(f"t_capture must be a finite number of epoch seconds, got {t_capture!r}")
        self._check_image(image_bgr)
        ok, jpeg = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise ValueError(f"frame {seq}: JPEG encoding failed")
        self._check_side_data(seq, depth=depth is not None, masks=mask is not None)
        depth_png = self._encode_depth(depth, seq) if depth is not None else None
        mask_png = self._encode_mask(mask, seq) if mask is not None else None
        truth_line = self._truth_line(truth, seq) if truth is not None else None

        name = frame_file(seq)
        (self.path / name).write_bytes(jpeg.tobytes())
        if depth_png is not None:
            (self.path / DEPTH_DIR).mkdir(exist_ok=True)
            (self.path / depth_file(seq)).write_bytes(depth_png)
            self._has["depth"] = True
        if mask_png is not None:
            (self.path / MASKS_DIR).mkdir(exist_ok=True)
            (self.path / mask_file(seq)).write_bytes(mask_png)
            self._has["masks"] = True
        if truth_line is not None:
            if self._truth_file is None:
                self._truth_file = open(self.path / TRUTH, "a", encoding="utf-8", newline="\n")
            self._truth_file.write(truth_line + "\n")
            self._truth_file.flush()
            self._has["truth"] = True
        self._index_file.write(json.dumps({"seq": seq, "t": float(t_capture), "file": name}) + "\n")
        self._index_file.flush()
        self.last_seq = seq
        self.frame_count += 1
        return seq

    def _check_seq(self, seq: int | None) -> int:
        if seq is None:
            return self.last_seq + 1
        if not isinstance(seq, (int, np.integer)) or isinstance(seq, bool) or seq < 1:
            raise ValueError(f"seq must be a positive integer, got {seq!r}")
        if seq <= self.last_seq:
            raise ValueError(f"seq {seq} is not greater than the previous seq {self.last_seq}")
        return int(seq)

    def _check_side_data(self, seq: int, **given: bool) -> None:
        """Depth and masks are all-or-nothing: the first frame decides, so a missing PNG in a
        recording that has them is always damage, never a frame that had none."""
        if self.frame_count == 0:
            return
        for kind, present in given.items():
            if present != self._has[kind]:
                had = "every frame has" if self._has[kind] else "no frame has"
                raise ValueError(f"frame {seq}: {kind} {'given' if present else 'missing'}, "
                                 f"but in this recording {had} {kind} (the first frame decides)")

    def _check_image(self, image: np.ndarray) -> None:
        if not isinstance(image, np.ndarray):
            raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
        if image.dtype != np.uint8:
            raise ValueError(f"image dtype is {image.dtype}, expected uint8 (BGR)")
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image shape is {image.shape}, expected (height, width, 3) BGR")
        h, w = image.shape[:2]
        if (w, h) != (self.width, self.height):
            raise ValueError(
                f"image is {w}x{h} (width x height), recording is {self.width}x{self.height}")

    def _check_plane(self, what: str, array: np.ndarray, seq: int) -> None:
        if not isinstance(array, np.ndarray):
            raise ValueError(f"frame {seq}: {what} must be a numpy array, got {type(array).__name__}")
        if array.shape != (self.height, self.width):
            raise ValueError(
                f"frame {seq}: {what} shape is {array.shape}, expected ({self.height}, {self.width})")

    def _encode_depth(self, depth: np.ndarray, seq: int) -> bytes:
        self._check_plane("depth", depth, seq)
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"frame {seq}: depth dtype is {depth.dtype}, expected float metres")
        ok, png = cv2.imencode(".png", encode_depth(depth, self.depth_unit_m))
        if not ok:
            raise ValueError(f"frame {seq}: depth PNG encoding failed")
        return png.tobytes()

    def _encode_mask(self, mask: np.ndarray, seq: int) -> bytes:
        self._check_plane("mask", mask, seq)
        if not (np.issubdtype(mask.dtype, np.integer) or mask.dtype == np.bool_):
            raise ValueError(f"frame {seq}: mask dtype is {mask.dtype}, expected integer instance ids")
        if mask.size and (int(mask.min()) < 0 or int(mask.max()) > 65535):
            raise ValueError(
                f"frame {seq}: mask ids must be 0..65535, got {int(mask.min())}..{int(mask.max())}")
        ok, png = cv2.imencode(".png", mask.astype(np.uint16))
        if not ok:
            raise ValueError(f"frame {seq}: mask PNG encoding failed")
        return png.tobytes()

    def _truth_line(self, truth: dict[str, Any], seq: int) -> str:
        if not isinstance(truth, dict):
            raise ValueError(f"frame {seq}: truth must be a dict, got {type(truth).__name__}")
        if "seq" in truth and truth["seq"] != seq:
            raise ValueError(f"frame {seq}: truth carries seq {truth['seq']!r}")
        try:
            return json.dumps({"seq": seq, **{k: v for k, v in truth.items() if k != "seq"}},
                              default=_json_default, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise ValueError(f"frame {seq}: truth is not strict JSON ({e}); use null for no value") from e

    def _close_files(self) -> None:
        if self._closed:
            return
        self._closed = True
        for f in (self._index_file, self._truth_file):
            if f is not None:
                f.flush()
                os.fsync(f.fileno())
                f.close()

    def close(self) -> None:
        """Flushes and syncs the index and truth, then writes meta.json by temp file, fsync and
        rename. Calling it again does nothing."""
        if self._closed:
            return
        self._close_files()
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "fps": self.fps,
            "width": self.width,
            "height": self.height,
            "frame_count": self.frame_count,
            "source": self.source,
            "created": self.created,
            "has_depth": self._has["depth"],
            "has_masks": self._has["masks"],
            "has_truth": self._has["truth"],
            "depth_unit_m": self.depth_unit_m,
        }
        atomic_write_text(self.path / META, json.dumps(meta, indent=2, default=_json_default) + "\n",
                          mode=None, temp_name=META + ".tmp")


class RecordingError(Exception):
    """The folder cannot be read as a recording at all (missing, no frames.jsonl, foreign or
    newer format)."""


@dataclass
class FrameProblem:
    """One damaged entry the reader skipped or read only in part. ``file`` is relative to the
    recording folder; ``reason`` says what is wrong, with the line number for index and truth
    lines."""

    seq: int | None
    file: str
    reason: str

    def __str__(self) -> str:
        head = f"seq {self.seq}: " if self.seq is not None else ""
        return f"{head}{self.file}: {self.reason}"


@dataclass(frozen=True)
class FrameEntry:
    """One valid line of frames.jsonl."""

    seq: int
    t: float
    file: str
    line: int


class Recording:
    """Reads a recording folder. Opening parses meta.json, frames.jsonl and truth.jsonl; images,
    depth and masks are read as frames are asked for. Damage never raises: it lands in
    ``problems`` (each only once) and the entry is skipped."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        if not self.path.exists():
            raise RecordingError(f"{self.path}: no such recording folder")
        if not self.path.is_dir():
            raise RecordingError(f"{self.path}: not a folder")
        index_path = self.path / INDEX
        if not index_path.is_file():
            raise RecordingError(f"{index_path}: missing; not a recording (or not started)")
        try:
            index_data = index_path.read_bytes()
        except OSError as e:
            raise RecordingError(f"{index_path}: cannot be read: {e.strerror or e}") from e

        self.problems: list[FrameProblem] = []
        self.warnings: list[str] = []
        self._problem_keys: set[tuple[int | None, str, str]] = set()
        self._root = self.path.resolve()

        self.meta: dict[str, Any] = self._read_meta()
        self.finished = bool(self.meta)
        self.frame_index: list[FrameEntry] = self._read_index(index_data)
        self._by_seq = {e.seq: e for e in self.frame_index}
        self.truth_by_seq: dict[int, dict[str, Any]] = self._read_truth()
        self.site_text: str | None = self._read_site()

        self.fps: float | None = self._meta_number("fps")
        w, h = self._meta_int("width"), self._meta_int("height")
        self.size: tuple[int, int] | None = (w, h) if w and h else None
        self.depth_unit_m: float | None = self._meta_number("depth_unit_m")
        self.has_depth = self._meta_flag("has_depth", (self.path / DEPTH_DIR).is_dir())
        self.has_masks = self._meta_flag("has_masks", (self.path / MASKS_DIR).is_dir())
        self.has_truth = self._meta_flag("has_truth", (self.path / TRUTH).is_file())
        self._fill_in_missing_meta()

    def _problem(self, seq: int | None, file: str, reason: str) -> None:
        key = (seq, file, reason)
        if key not in self._problem_keys:
            self._problem_keys.add(key)
            self.problems.append(FrameProblem(seq, file, reason))

    def _read_meta(self) -> dict[str, Any]:
        meta_path = self.path / META
        if not meta_path.exists():
            self.warnings.append(
                f"{META} missing: unfinished recording (the writer did not close); "
                "fps, size and flags are inferred")
            return {}
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as e:
            self.warnings.append(f"{META} unreadable ({e}); read as an unfinished recording")
            return {}
        if not isinstance(meta, dict):
            self.warnings.append(f"{META} is not a JSON object; read as an unfinished recording")
            return {}
        if meta.get("format") != FORMAT:
            raise RecordingError(f"{meta_path}: format is {meta.get('format')!r}, expected {FORMAT!r}")
        if meta.get("version") != VERSION:
            raise RecordingError(
                f"{meta_path}: version {meta.get('version')!r} is not supported (this reader knows {VERSION})")
        return meta

    def _meta_number(self, key: str) -> float | None:
        if key not in self.meta:
            return None
        value = self.meta[key]
        if _is_positive_number(value):
            return float(value)
        self.warnings.append(f"{META}: {key} is {value!r}, expected a positive number; ignored")
        return None

    def _meta_int(self, key: str) -> int | None:
        value = self._meta_number(key)
        if value is not None and value != int(value):
            self.warnings.append(f"{META}: {key} is {value!r}, expected an integer; ignored")
            return None
        return int(value) if value is not None else None

    def _meta_flag(self, key: str, inferred: bool) -> bool:
        value = self.meta.get(key)
        return value if isinstance(value, bool) else inferred

    def _fill_in_missing_meta(self) -> None:
        if self.fps is None:
            self.fps = self._infer_fps()
            if self.finished:
                self.warnings.append(f"{META}: no valid fps; inferred from capture times")
        if self.size is None:
            self.size = self._infer_size()
            if self.finished:
                self.warnings.append(f"{META}: no valid width/height; taken from the first frame")
        if self.depth_unit_m is None and self.has_depth:
            self.warnings.append(
                f"depth unit unknown without a valid {META}: depth is not returned "
                "(the twin writes 0.01 m, the writer's default is 0.001 m; guessing would be off by 10x)")
        count = self.meta.get("frame_count")
        if self.finished and count != len(self.frame_index):
            self.warnings.append(
                f"{META} says frame_count {count!r}, {INDEX} has {len(self.frame_index)} valid entries")

    def _infer_fps(self) -> float | None:
        t = np.array([e.t for e in self.frame_index], dtype=np.float64)
        dt = np.diff(t)
        dt = dt[dt > 0]
        if dt.size == 0:
            self.warnings.append("fps unknown: fewer than two frames with increasing capture times")
            return None
        return float(1.0 / np.median(dt))

    def _infer_size(self) -> tuple[int, int] | None:
        for entry in self.frame_index:
            image = self._load_image(entry, None)
            if image is not None:
                return image.shape[1], image.shape[0]
        self.warnings.append("frame size unknown: no readable frame")
        return None

    def _json_lines(self, name: str, data: bytes | None = None) -> Iterator[tuple[int, Any]]:
        """Yields (line number, parsed value) for each non-blank line; bad lines become problems."""
        if data is None:
            try:
                data = (self.path / name).read_bytes()
            except OSError as e:
                self._problem(None, name, f"cannot be read: {e.strerror or e}")
                return
        for number, raw in enumerate(data.split(b"\n"), start=1):
            if not raw.strip():
                continue
            try:
                yield number, json.loads(raw.decode("utf-8"))
            except (UnicodeDecodeError, ValueError) as e:
                self._problem(None, name, f"line {number}: not valid JSON ({e})")

    def _read_index(self, data: bytes) -> list[FrameEntry]:
        entries: list[FrameEntry] = []
        first_line: dict[int, int] = {}
        for number, obj in self._json_lines(INDEX, data):
            where = f"line {number}"
            if not isinstance(obj, dict):
                self._problem(None, INDEX, f"{where}: not a JSON object")
                continue
            seq = obj.get("seq")
            if not _is_int(seq) or seq < 1:
                self._problem(None, INDEX, f"{where}: seq is {seq!r}, expected a positive integer")
                continue
            t = obj.get("t")
            if not _is_finite_number(t):
                self._problem(seq, INDEX, f"{where}: t is {t!r}, expected finite epoch seconds")
                continue
            file = obj.get("file")
            if not isinstance(file, str) or not file:
                self._problem(seq, INDEX, f"{where}: file is {file!r}, expected a relative path")
                continue
            if not self._inside(file):
                self._problem(seq, INDEX, f"{where}: file {file!r} lies outside the recording folder")
                continue
            if seq in first_line:
                self._problem(seq, INDEX, f"{where}: duplicate seq {seq} (first at line {first_line[seq]})")
                continue
            if entries and seq <= entries[-1].seq:
                self._problem(seq, INDEX,
                              f"{where}: seq {seq} is not greater than the previous seq {entries[-1].seq}")
                continue
            first_line[seq] = number
            entries.append(FrameEntry(seq, float(t), file, number))
        return entries

    def _inside(self, file: str) -> bool:
        if os.path.isabs(file):
            return False
        try:
            (self._root / file).resolve().relative_to(self._root)
        except ValueError:
            return False
        return True

    def _read_truth(self) -> dict[int, dict[str, Any]]:
        truth: dict[int, dict[str, Any]] = {}
        if not (self.path / TRUTH).exists():
            return truth
        first_line: dict[int, int] = {}
        for number, obj in self._json_lines(TRUTH):
            where = f"line {number}"
            if not isinstance(obj, dict):
                self._problem(None, TRUTH, f"{where}: not a JSON object")
                continue
            seq = obj.get("seq")
            if not _is_int(seq) or seq < 1:
                self._problem(None, TRUTH, f"{where}: seq is {seq!r}, expected a positive integer")
                continue
            if seq in first_line:
                self._problem(seq, TRUTH, f"{where}: duplicate seq {seq} (first at line {first_line[seq]})")
                continue
            first_line[seq] = number
            truth[seq] = obj
        return truth

    def _read_site(self) -> str | None:
        site = self.path / SITE
        if not site.exists():
            return None
        try:
            with open(site, encoding="utf-8", newline="") as f:
                return f.read()
        except (OSError, UnicodeDecodeError) as e:
            self.warnings.append(f"{SITE} unreadable ({e})")
            return None

    def __len__(self) -> int:
        return len(self.frame_index)

    def _load_image(self, entry: FrameEntry, size: tuple[int, int] | None) -> np.ndarray | None:
        try:
            data = (self.path / entry.file).read_bytes()
        except FileNotFoundError:
            self._problem(entry.seq, entry.file, f"missing (listed at {INDEX} line {entry.line})")
            return None
        except OSError as e:
            self._problem(entry.seq, entry.file, f"cannot be read: {e.strerror or e}")
            return None
        if data.startswith(_JPEG_SOI) and not data.rstrip(b"\x00").endswith(_JPEG_EOI):
            self._problem(entry.seq, entry.file, "truncated JPEG: no FFD9 end-of-image marker")
            return None
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            self._problem(entry.seq, entry.file, f"cannot be decoded as an image ({len(data)} bytes)")
            return None
        if size is not None and (image.shape[1], image.shape[0]) != size:
            self._problem(entry.seq, entry.file,
                          f"image is {image.shape[1]}x{image.shape[0]}, recording is {size[0]}x{size[1]}")
            return None
        return image

    def _load_plane(self, seq: int, name: str, expected: bool) -> np.ndarray | None:
        """Reads a 16-bit (masks: or 8-bit) single-channel PNG of the recording's size."""
        path = self.path / name
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            if expected:
                self._problem(seq, name, "missing")
            return None
        except OSError as e:
            self._problem(seq, name, f"cannot be read: {e.strerror or e}")
            return None
        plane = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if plane is None:
            self._problem(seq, name, f"cannot be decoded as a PNG ({len(data)} bytes)")
            return None
        if plane.ndim != 2:
            self._problem(seq, name, f"has {plane.shape[2]} channels, expected 1")
            return None
        if self.size is not None and (plane.shape[1], plane.shape[0]) != self.size:
            self._problem(seq, name, f"is {plane.shape[1]}x{plane.shape[0]}, "
                                     f"recording is {self.size[0]}x{self.size[1]}")
            return None
        return plane

    def _load_depth(self, seq: int) -> np.ndarray | None:
        if self.depth_unit_m is None:
            return None
        name = depth_file(seq)
        raw = self._load_plane(seq, name, self.has_depth)
        if raw is None:
            return None
        if raw.dtype != np.uint16:
            self._problem(seq, name, f"is {raw.dtype}, expected a 16-bit PNG")
            return None
        return decode_depth(raw, self.depth_unit_m)

    def _load_mask(self, seq: int) -> np.ndarray | None:
        name = mask_file(seq)
        raw = self._load_plane(seq, name, self.has_masks)
        if raw is None:
            return None
        if raw.dtype not in (np.uint16, np.uint8):
            self._problem(seq, name, f"is {raw.dtype}, expected a 16-bit PNG")
            return None
        return raw.astype(np.uint16, copy=False)

    def _build(self, entry: FrameEntry, with_depth: bool, with_masks: bool,
               with_truth: bool) -> Frame | None:
        image = self._load_image(entry, self.size)
        if image is None:
            return None
        return Frame(
            seq=entry.seq,
            t_capture=entry.t,
            image=image,
            source=str(self.path),
            depth=self._load_depth(entry.seq) if with_depth else None,
            mask=self._load_mask(entry.seq) if with_masks else None,
            truth=self.truth_by_seq.get(entry.seq) if with_truth else None,
        )

    def read_frame(self, seq: int, *, with_depth: bool = False, with_masks: bool = False,
                   with_truth: bool = True) -> Frame | None:
        """The frame with this seq, or None if its image is damaged (see ``problems``).
        KeyError if the index has no such seq."""
        entry = self._by_seq.get(seq)
        if entry is None:
            raise KeyError(f"seq {seq} is not in {self.path / INDEX}")
        return self._build(entry, with_depth, with_masks, with_truth)

    def frames(
        self,
        *,
        realtime: bool = False,
        speed: float = 1.0,
        with_depth: bool = False,
        with_masks: bool = False,
        with_truth: bool = True,
        start: int = 0,
        stop: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> Iterator[Frame]:
        """Yields the readable frames of ``frame_index[start:stop]`` in order, skipping damaged
        ones. With ``realtime``, frame i is held until (t_i − t_first) / speed has passed on
        ``clock`` since the first frame was yielded; a consumer that falls behind gets the next
        frames without pause until it catches up."""
        if realtime and not _is_positive_number(speed):
            raise ValueError(f"speed must be a positive number, got {speed!r}")
        return self._iter_frames(self.frame_index[start:stop], realtime, float(speed),
                                 with_depth, with_masks, with_truth, clock, sleep)

    def _iter_frames(self, entries: list[FrameEntry], realtime: bool, speed: float,
                     with_depth: bool, with_masks: bool, with_truth: bool,
                     clock: Callable[[], float], sleep: Callable[[float], None]) -> Iterator[Frame]:
        wall0: float | None = None
        t0 = 0.0
        for entry in entries:
            frame = self._build(entry, with_depth, with_masks, with_truth)
            if frame is None:
                continue
            if realtime:
                if wall0 is None:
                    wall0, t0 = clock(), entry.t
                else:
                    delay = wall0 + (entry.t - t0) / speed - clock()
                    if delay > 0:
                        sleep(delay)
            yield frame


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_finite_number(value: Any) -> bool:
    return (isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
            and math.isfinite(value))


def _is_positive_number(value: Any) -> bool:
    return _is_finite_number(value) and value > 0
