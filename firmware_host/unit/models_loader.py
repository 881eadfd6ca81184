"""Read model manifests and ONNX files from disk and build the pipeline's runners.

pipeline/ never opens files; this is where a path becomes a runner, and where a missing or
corrupt file becomes an error that names it (the daemon's MODEL_FAILED)."""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from comms.config_store import read_toml
from pipeline.depth_model import DepthModel
from pipeline.detector import Detector
from pipeline.gcdr import ClassPrior
from pipeline.box_edge import EdgeModel
from pipeline.manifest import DepthManifest, DetectorManifest, EdgeManifest, PpcdoManifest, parse_manifest
from pipeline.onnx_session import ModelError
from pipeline.schema import ConfigError
from pipeline.perception import HazardClass, hazard_classes_from_dict
from pipeline.ppcdo import Ppcdo

import config as config_pkg

CLASSES_FILE = Path(config_pkg.__file__).resolve().parent / "hazard_classes.toml"


def read_manifest(path: str | Path, kind: type) -> Any:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ModelError(["manifest not found"], str(p)) from None
    manifest = parse_manifest(text, str(p))
    if not isinstance(manifest, kind):
        raise ModelError([f"kind: expected a {kind.__name__.replace('Manifest', '').lower()} manifest, "
                          f"got {manifest.kind!r}"], str(p))
    return manifest


def read_model_bytes(manifest: Any) -> bytes:
    p = Path(manifest.model_path)
    try:
        return p.read_bytes()
    except FileNotFoundError:
        raise ModelError([f"file: model file {manifest.file!r} not found"], f"{p} (manifest {manifest.source})") from None


def load_detector(path: str | Path, threads: int = 2, score_threshold: float | None = None, *,
                  max_objects: int | None = None) -> Detector:
    m = read_manifest(path, DetectorManifest)
    return Detector(m, read_model_bytes(m), threads, score_threshold=score_threshold,
                    max_objects=max_objects)


def load_depth(path: str | Path, threads: int = 2) -> DepthModel:
    m = read_manifest(path, DepthManifest)
    return DepthModel(m, read_model_bytes(m), threads)


def load_ppcdo(path: str | Path, threads: int = 2) -> Ppcdo:
    m = read_manifest(path, PpcdoManifest)
    return Ppcdo(m, read_model_bytes(m), threads)


def load_edge(path: str | Path, threads: int = 2) -> EdgeModel:
    m = read_manifest(path, EdgeManifest)
    return EdgeModel(m, read_model_bytes(m), threads)


def load_hazard_classes(path: str | Path = CLASSES_FILE, detector: Detector | None = None) -> dict[str, HazardClass]:
    """The class table, with the detector manifest's hazard kinds and height priors on top."""
    classes = hazard_classes_from_dict(read_toml(path), str(path))
    if detector is not None:
        for spec in detector.manifest.classes:
            base = classes.get(spec.name)
            prior = base.prior if base else None
            hp = spec.height_prior
            prior = replace(prior or ClassPrior(), height_prior=hp is not None,
                            height_m=hp.mean_m if hp else float("nan"),
                            height_sigma_m=hp.sigma_m if hp else float("nan"))
            classes[spec.name] = (replace(base, hazard=spec.hazard, prior=prior) if base
                                  else HazardClass(spec.name, spec.hazard, prior))
    return classes


@dataclass
class Models:
    detector: Detector | None = None
    depth: DepthModel | None = None
    ppcdo: Ppcdo | None = None
    edge: EdgeModel | None = None


def check_configured_models(section: Any, resolve: Any, source_size: tuple[int, int]
                            ) -> tuple[list[str], list[str], list[str]]:
    """Open every model the unit config's ``[models]`` names, as the daemon will: the manifest,
    the graph against it, and the network input against the source frame size.

    Returns (problems, found, warnings): problems as ``models.detector: <file>: <why>`` (what
    ``config check`` fails on), a line per model that loaded, and warnings (a stretched input
    whose aspect differs from the frame's, a network input larger than the frame)."""
    problems: list[str] = []
    found: list[str] = []
    warnings: list[str] = []
    loaders = {"detector": load_detector, "depth": load_depth, "ppcdo": load_ppcdo, "edge": load_edge}
    fw, fh = source_size
    for key, loader in loaders.items():
        value = getattr(section, key, "")
        if not value:
            continue
        path = resolve(value)
        try:
            runner = loader(path, 1)
        except ConfigError as exc:       # names the file and the manifest key
            problems.append(f"models.{key}: {' '.join(str(exc).split())}")
            continue
        except OSError as exc:
            problems.append(f"models.{key}: {path}: cannot read ({exc.strerror or exc})")
            continue
        m = runner.manifest
        inp = getattr(m, "input", None)
        if inp is not None and hasattr(inp, "width"):
            found.append(f"models.{key}: {path} ({m.kind} {m.name} {m.version}, input "
                         f"{inp.width}x{inp.height} for {fw}x{fh} frames)")
            if not inp.letterbox and abs((inp.width / inp.height) / (fw / fh) - 1) > 0.1:
                warnings.append(f"models.{key}: {path}: the input {inp.width}x{inp.height} is "
                                f"stretched from {fw}x{fh} frames (letterbox false), distorting "
                                f"the aspect by {abs((inp.width / inp.height) / (fw / fh) - 1):.0%}")
            if inp.width > fw and inp.height > fh:
                warnings.append(f"models.{key}: {path}: the network input {inp.width}x"
                                f"{inp.height} is larger than the {fw}x{fh} frames (upscaled)")
        else:
            found.append(f"models.{key}: {path} ({m.kind} {m.name} {m.version})")
    return problems, found, warnings
