"""`towerwatch eval`: score replays against the twin's truth, frame by frame (firmware_host.commands.scoring).

    towerwatch eval REC --results DIR [--config UNIT.toml] [--json]
    towerwatch eval --suite config/eval/heldout.toml [--config UNIT.toml] [--work DIR]
                    [--oracle-boxes] [--oracle-depth] [--json]

A suite is a TOML list of runs (scenario, seed, size, optionally frames). Each run is rendered by
the twin, replayed by the unit as configured (the product path: the config's models, by default
the bundled ones) and scored; one table comes out, scenario x figures, with a pooled row.
The oracle flags are a diagnostic of the geometry, never a headline: the table says which inputs
it ran on. docs/evaluation.md says what each figure means and which seeds are held out.
"""
from __future__ import annotations

import argparse
import fcntl
import json
import math
import sys
import time
import tomllib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from comms.config_store import ConfigStore, load_clearance_file
from firmware_host.unit.models_loader import load_hazard_classes
from pipeline.clearance import thresholds_for
from pipeline.perception import ALARM_HAZARDS
from pipeline.schema import ConfigError, Node, Problems
from pipeline.site import load_site_text
from storage.atomic_file import atomic_write_text
from storage.recording import Recording, RecordingError

from . import scoring
from .replay import add_model_arguments

SUITE_SCHEMA = "towerwatch.eval-suite/1"
REPO = Path(__file__).resolve().parents[2]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="score replay results (or a suite of runs) against the twin's truth")
    p.add_argument("recording", nargs="?", help="recording folder (with --results)")
    p.add_argument("--results", help="the folder `towerwatch replay --out` wrote")
    p.add_argument("--suite", help="a suite TOML (config/eval/heldout.toml): render, replay and score each run")
    add_model_arguments(p)
    p.add_argument("--work", default=str(REPO / "out" / "eval"),
                   help="suite: where recordings (kept and reused) and results go")
    p.add_argument("--max-frames", type=int, default=None, help="suite: at most this many frames per run")
    p.add_argument("--json", action="store_true", help="print JSON (a list of runs with --suite)")
    p.add_argument("--save", help="suite: also write {suite, inputs, runs, pooled} as JSON to this file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if bool(args.suite) == bool(args.recording):
        print("eval: give a recording with --results, or --suite FILE", file=sys.stderr)
        return 2
    if args.suite:
        return run_suite(args)
    if not args.results:
        print("eval: --results DIR is required with a recording", file=sys.stderr)
        return 2
    try:
        score = score_run(Path(args.recording), Path(args.results), args.config)
    except (RecordingError, ConfigError, OSError, ValueError) as exc:
        print(f"eval: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(public(score), indent=2))
    else:
        print_table([score], inputs=score.get("inputs", "unknown"))
    return 0


# -- one run ---------------------------------------------------------------------------------------
def _read_jsonl(path: Path) -> list[dict]:
    rows = []
    with open(path) as fh:
        for n, line in enumerate(fh, 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path}:{n}: not JSON ({exc.msg})") from None
    return rows


def score_run(rec_path: Path, results_dir: Path, config: str | Path) -> dict[str, Any]:
    """Score one replay folder against its recording under the config's thresholds."""
    rec = Recording(rec_path)
    if not rec.truth_by_seq:
        raise ValueError(f"{rec_path}: the recording has no truth.jsonl to score against")
    store = ConfigStore(config, state_dir=results_dir / "state")
    site = load_site_text(rec.site_text or "", str(rec_path / "site.toml"))
    results = {r["seq"]: r for r in _read_jsonl(results_dir / "results.jsonl") if "seq" in r}
    events = _read_jsonl(results_dir / "events.jsonl")
    table = load_clearance_file()
    classes = load_hazard_classes()

    def thresholds(cls: str) -> scoring.LevelThresholds:
        t = thresholds_for(store.config.alarm, table, site.voltage_kv, cls)
        return scoring.LevelThresholds(t.alarm_m, t.warning_m, t.notice_m)

    def alarmable(cls: str) -> bool:  # an unknown class is a hazard, as in the unit
        return cls in classes and classes[cls].hazard in ALARM_HAZARDS or cls not in classes

    last = max(results) if results else 0
    frames = [(e.seq, e.t) for e in rec.frame_index if e.seq <= last]
    score = scoring.evaluate(frames, rec.truth_by_seq, results, events, scoring.SiteElements.of(site),
                             thresholds, alarmable, site.camera.pose.centre, store.config.alarm.hysteresis_m)
    meta = rec.meta.get("source") or {}
    score.update({"recording": str(rec_path), "scenario": meta.get("scenario", rec_path.name),
                  "seed": meta.get("seed"), "inputs": _inputs_of(results_dir)})
    return score


def _inputs_of(results_dir: Path) -> str:
    p = results_dir / "inputs.json"
    if p.exists():
        try:
            return json.loads(p.read_text()).get("inputs", "unknown")
        except (OSError, json.JSONDecodeError):
            pass
    return "unknown"


def public(score: dict[str, Any]) -> dict[str, Any]:
    """The score without the scorer's raw rows."""
    return {k: v for k, v in score.items() if not k.startswith("_")}


# -- the suite -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SuiteRun:
    scenario: str
    seed: int
    size: tuple[int, int] | None
    frames: int | None

    @property
    def tag(self) -> str:
        size = f"-{self.size[0]}x{self.size[1]}" if self.size else ""
        return f"{self.scenario}-s{self.seed}{size}" + (f"-f{self.frames}" if self.frames else "")


def load_suite(path: str | Path) -> tuple[str, list[SuiteRun]]:
    """Read a suite file; a ConfigError names every bad key (``runs[2].seed``)."""
    from sim.scenario import ScenarioError, resolve
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError([f"cannot read the suite: {exc.strerror}"], str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"not valid TOML: {exc}"], str(path)) from None
    problems = Problems()
    root = Node(data, "", problems)
    root.string("schema", SUITE_SCHEMA, choices=(SUITE_SCHEMA,))
    name = root.string("name", path.stem)
    root.string("description", "")
    runs = []
    for node in root.tables("runs", min_count=1):
        scenario = node.string("scenario")
        seed = node.integer("seed", min=0)
        size = node.vector("size", 2, None, unit="pixels") if node.has("size") else None
        if size is not None and not all(v >= 16 and v == int(v) for v in size):
            node.fail("size", "[width, height] in whole pixels, each at least 16", size)
            size = None
        frames = node.integer("frames", None, min=1) if node.has("frames") else None
        node.finish()
        if scenario is not None:
            try:
                resolve(scenario)
            except ScenarioError as exc:
                problems.add(node.key_path("scenario"), str(exc))
                continue
        if scenario is not None and seed is not None:
            runs.append(SuiteRun(scenario, int(seed), tuple(int(v) for v in size) if size is not None else None,
                                 int(frames) if frames else None))
    root.finish()
    problems.raise_if_any(str(path))
    return name or path.stem, runs


@contextmanager
def recording_lock(rec: Path, exclusive: bool) -> Iterator[None]:
    """The recording folder's lock (a file beside it): exclusive while it is rendered, shared while
    a run reads it. Two suites sharing a work folder (a product run and an oracle run that needs
    depth) then never read a recording the other is rewriting; one waits for the other."""
    rec.parent.mkdir(parents=True, exist_ok=True)
    with open(rec.parent / f".{rec.name}.lock", "a+b") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def render(run: SuiteRun, work: Path, with_depth: bool) -> Path:
    """The run's recording, rendered once and reused while its source matches."""
    from sim.scenario import load
    from sim.twin import Twin
    rec = work / "rec" / run.tag
    meta = rec / "meta.json"
    with recording_lock(rec, exclusive=True):
        if meta.exists():
            try:
                m = json.loads(meta.read_text())
                if m.get("source", {}).get("seed") == run.seed and (m.get("has_depth") or not with_depth):
                    return rec
            except (OSError, json.JSONDecodeError):
                pass
        Twin(load(run.scenario), seed=run.seed, size=run.size).write(rec, frames=run.frames, with_depth=with_depth)
    return rec


def inputs_label(args: argparse.Namespace) -> str:
    if args.oracle_boxes or args.oracle_depth:
        parts = [p for p, on in (("truth boxes", args.oracle_boxes), ("truth depth", args.oracle_depth)) if on]
        return "ORACLE (" + " + ".join(parts) + "): a diagnostic of the geometry, not the product"
    named = [f"{k} {getattr(args, k)}" for k in ("detector", "depth", "ppcdo", "edge") if getattr(args, k, None)]
    if named:
        return "product path with " + ", ".join(named) + ("" if args.no_config_models else " (the rest from the config)")
    return "product path (the config's models)"


def replay_run(rec: Path, out: Path, args: argparse.Namespace, progress=None) -> None:
    from .replay import build_processor, replay
    ns = argparse.Namespace(**{**vars(args), "out": str(out)})
    recording = Recording(rec)
    out.mkdir(parents=True, exist_ok=True)
    proc = build_processor(ns, recording)
    replay(recording, proc, out, max_frames=args.max_frames, video=False, progress=progress)
    (out / "inputs.json").write_text(json.dumps({"inputs": inputs_label(args),
                                                 "config": str(args.config)}) + "\n")


class Progress:
    """One line on stderr: [####......] run k/n scenario frame i/m."""

    def __init__(self, n_runs: int, stream=sys.stderr, width: int = 30):
        self.n, self.stream, self.width = n_runs, stream, width
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self._last = 0.0

    def show(self, k: int, label: str, done: int = 0, total: int = 0, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < (0.2 if self.tty else 10.0):
            return
        self._last = now
        frac = (k + (done / total if total else 0.0)) / max(self.n, 1)
        bar = "#" * int(round(frac * self.width))
        line = f"[{bar:<{self.width}}] {k + 1}/{self.n} {label}" + (f" {done}/{total}" if total else "")
        self.stream.write(("\r" + line + "\x1b[K") if self.tty else line + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def run_suite(args: argparse.Namespace) -> int:
    try:
        name, runs = load_suite(args.suite)
        ConfigStore(args.config, state_dir=Path(args.work) / "state")  # a bad config fails before rendering
    except ConfigError as exc:
        print(f"eval: {exc}", file=sys.stderr)
        return 2
    work = Path(args.work)
    label = inputs_label(args)
    tag = "oracle-" + ("b" if args.oracle_boxes else "") + ("d" if args.oracle_depth else "") \
        if (args.oracle_boxes or args.oracle_depth) else "product"
    bar = Progress(len(runs))
    scores = []
    for k, r in enumerate(runs):
        bar.show(k, f"{r.scenario} seed {r.seed}: rendering", force=True)
        try:
            rec = render(r, work, with_depth=args.oracle_depth)
            out = work / "results" / tag / r.tag
            with recording_lock(rec, exclusive=False):
                replay_run(rec, out, args, progress=lambda i, n, k=k, r=r: bar.show(k, f"{r.scenario} seed {r.seed}: replay", i, n))
                bar.show(k, f"{r.scenario} seed {r.seed}: scoring", force=True)
                s = score_run(rec, out, args.config)
        except (RecordingError, ConfigError, OSError, ValueError) as exc:
            bar.end()
            print(f"eval: {r.tag}: {exc}", file=sys.stderr)
            return 2
        s["scenario"], s["seed"], s["inputs"] = r.scenario, r.seed, label
        scores.append(s)
    bar.end()
    if args.save:
        doc = {"suite": str(args.suite), "name": name, "config": str(args.config), "inputs": label,
               "runs": [public(s) for s in scores], "pooled": public(pooled(scores))}
        atomic_write_text(args.save, json.dumps(doc, indent=1) + "\n", mode=0o644)
    if args.json:
        print(json.dumps([public(s) for s in scores], indent=2))
    else:
        print(f"suite {name} ({args.suite}), config {args.config}")
        print_table(scores, inputs=label)
    return 0


# -- output ----------------------------------------------------------------------------------------
def pooled(scores: list[dict[str, Any]]) -> dict[str, Any]:
    """The suite's totals: alarm counts and seconds summed; distance figures over every
    actor-frame of every run (not a mean of medians)."""
    a = [s["alarms"] for s in scores]
    conf = {x: {y: sum(s["confusion"][x][y] for s in a) for y in scoring.LEVELS} for x in scoring.LEVELS}
    seconds = sum(s["seconds"] for s in scores)
    false = sum(x["false_alarm_entries"] for x in a)
    rows = [r for s in scores for r in s.get("_distance_rows", [])]
    quiet = [s for s in scores if s["alarms"]["breaches"] == 0]
    return {"scenario": "ALL", "seed": None, "frames": sum(s["frames"] for s in scores), "seconds": seconds,
            "alarms": {"breaches": sum(x["breaches"] for x in a),
                       "alarmed_within_1s": sum(x["alarmed_within_1s"] for x in a),
                       "missed_breach_s": round(sum(x["missed_breach_s"] for x in a), 3),
                       "over_alarm_s": round(sum(x["over_alarm_s"] for x in a), 3),
                       "over_alarm_s_no_breach_scenes": round(sum(s["alarms"]["over_alarm_s"] for s in quiet), 3),
                       "over_alarm_by_cause_s": {c: round(sum(x.get("over_alarm_by_cause_s", {}).get(c, 0.0) for x in a), 3)
                                                 for c in scoring.OVER_ALARM_CAUSES},
                       "false_alarm_entries": false,
                       "false_alarms_per_hour": false / (seconds / 3600.0) if seconds else None,
                       "confusion": conf},
            "distance": scoring.distance_scores(rows) if rows else None,
            "detection": {"recall": _ratio(scores, "true_positives", "false_negatives"),
                          "precision": _ratio(scores, "true_positives", "false_positives")}}


def _ratio(scores, a: str, b: str) -> float | None:
    x = sum(s["detection"][a] for s in scores)
    y = sum(s["detection"][b] for s in scores)
    return x / (x + y) if x + y else None


def _f(v: Any, fmt: str = ".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


COLUMNS = ("scenario", "seed", "breach", "missed s", "over s", "false", "cover", "err med/p90 m",
           "near med/p90 m (n)", "unsafe", "under d_low", "rel>=5m", "2σ cov", "det R/P")


def table_row(s: dict[str, Any]) -> list[str]:
    a, d, det = s["alarms"], s["distance"] or {}, s["detection"]
    abs_e = d.get("abs_error_m") or {}
    near = d.get("near_threshold") or {}
    ne = near.get("abs_error_m") or {}
    rel = d.get("rel_error_5m_plus") or {}
    return [str(s.get("scenario")), _f(s.get("seed"), "d") if s.get("seed") is not None else "",
            f"{a['alarmed_within_1s']}/{a['breaches']}", _f(a["missed_breach_s"], ".1f"),
            _f(a["over_alarm_s"], ".1f"), str(a["false_alarm_entries"]),
            f"{_f(d.get('coverage'), '.0%')} of {d.get('n', 0)}",
            f"{_f(abs_e.get('median'))}/{_f(abs_e.get('p90'))}",
            f"{_f(ne.get('median'))}/{_f(ne.get('p90'))} ({near.get('n', 0)})",
            _f(d.get("unsafe_share"), ".0%"), _f(d.get("under_d_low_share"), ".1%"), _f(rel.get("median"), ".1%"), _f(d.get("sigma2_coverage"), ".0%"),
            f"{_f(det.get('recall'))}/{_f(det.get('precision'))}"]


def print_table(scores: list[dict[str, Any]], inputs: str, stream=None) -> None:
    stream = stream or sys.stdout
    rows = [table_row(s) for s in scores]
    pool = pooled(scores) if len(scores) > 1 else None
    if pool is not None:
        rows.append(table_row(pool))
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(COLUMNS)]
    print(f"inputs: {inputs}", file=stream)
    print("  ".join(c.ljust(w) for c, w in zip(COLUMNS, widths)), file=stream)
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)), file=stream)
    total = pool["alarms"] if pool is not None else scores[0]["alarms"] if scores else {}
    causes = total.get("over_alarm_by_cause_s") or {}
    if total.get("over_alarm_s"):
        print("over s by what held the ALARM: " + ", ".join(f"{c} {causes.get(c, 0.0):.1f}"
                                                          for c in scoring.OVER_ALARM_CAUSES), file=stream)
    print("breach = alarmed within 1 s / true breaches; missed s = truth under clearance, unit not in ALARM; "
          "over s = ALARM while every hazard > clearance + 2 m; false = ALARM entries with no hazard within "
          "clearance + 2 m; cover = hazard-visible frames ranged; err = |operator distance - truth|; "
          "near = true d < 2 x clearance; unsafe = read > 1 m farther than truth; under d_low = truth "
          "under the unit's d_low, its least distance over depths z +- k sigma (docs/evaluation.md)",
          file=stream)
