"""Model manifests: the JSON file beside each ONNX model that says how to feed it and read it.

A model is a plug-in: the runners (detector.py, depth_model.py, the PPCDO runner) know nothing
about a particular network; everything they need comes from the manifest, validated here with the
same key-path messages as the unit config (``classes[2].hazard: expected one of ...``). The
runners then check the manifest against the model's real inputs and outputs at load.
Pure: the caller reads the JSON and the ONNX bytes.

Schema (JSON; every key listed is read, any other key is refused as a typo)::

    common to every kind
      name            text, required        e.g. "towerwatch-det-s"
      version         text, required        e.g. "1.2.0"
      kind            "detector" | "depth" | "ppcdo", required
      file            text, required        the ONNX file, relative to the manifest's folder
      description     text, optional

    input (kinds detector and depth): the image tensor
      name            text, required        the model's input name, e.g. "images"
      width, height   integers >= 1, required: the network input size in pixels
      layout          "NCHW" (default) | "NHWC"
      colour          "rgb" | "bgr", required: channel order the network expects
      scale           number > 0, required: multiplies the uint8 pixel,
                      e.g. 0.00392156862745098 (1/255)
      mean, std       3 numbers each, in the network's channel order, default [0,0,0] / [1,1,1];
                      the tensor value is (pixel * scale - mean[c]) / std[c]
      letterbox       true | false, required: true = resize keeping the aspect ratio and pad;
                      false = stretch to width x height
      pad_value       number in [0, 255], default 114: the uint8 value of the letterbox padding
      pad_position    "centre" (default; Ultralytics) | "top_left" (YOLOX's preprocessing)
    A model input of type uint8 takes the raw pixels: scale must be 1, mean 0 and std 1.

    kind "detector"
      output          table, required:
        name            text, required: the detections output, e.g. "output0"
        decoder         "yolov8" | "yolox" | "nms", required
                          yolov8: [1, 4+nc, N]: cx, cy, w, h (input pixels), then nc class scores
                                  (already sigmoid); Ultralytics YOLOv8 / YOLO11 detect exports
                          yolox:  [1, N, 5+nc]: cx, cy, w, h, objectness, nc class scores
                                  (score = objectness x class score)
                          nms:    [1, N, 6 | 7] (or [N, 6 | 7]): one row per kept detection,
                                  columns in input pixels as `nms_columns` says; NMS already done
        yolox_decoded   true | false, required for yolox: true = boxes already in input pixels;
                        false = raw grid output (x = (p + grid_x) * stride, w = exp(p) * stride)
        yolox_strides   integers, default [8, 16, 32]: the grid strides of a raw YOLOX output;
                        N must equal the sum of (height/s) * (width/s)
        nms_columns     list naming each column, default ["x1","y1","x2","y2","score","class"]
                        for 6 columns and the same plus "batch" for 7; must hold x1, y1, x2, y2,
                        score, class once each and optionally batch (rows with batch != 0 are
                        dropped), e.g. ["batch","x1","y1","x2","y2","class","score"]
      classes         list of tables, required, in the model's class-index order:
        name            text, unique
        hazard          "machine" | "person" | "vehicle" | "foreign_object" | "animal" | "ignore"
                        (detections of "ignore" classes are dropped)
        height_prior    {mean_m > 0, sigma_m > 0} | false (default false): the object's real
                        height for the height cue; false for classes whose height varies (cranes)
      score_threshold number in (0, 1], default 0.35
      nms_iou         number in (0, 1], default 0.45: class-wise NMS (not applied for decoder nms)
      agnostic_nms_iou number in (0, 1], optional: then a class-agnostic pass drops a detection
                        overlapping a better-scoring one of another class by more than this
                        (one machine read as both a crane and a pump truck is one object)
      max_detections  integer >= 1, default 100
      box_edge_sigma  table, optional: σ (px) of one box edge of this detector, measured on
                      recordings it was not trained on: √(floor_px² + (per_height · box height)²)
        floor_px        number > 0, required
        per_height      number >= 0, required: the part that grows with the box
                      (absent: 1.5 px, the σ of a labelled box, pipeline/gcdr.py)
      height_head     table, optional: a second output regressing each object's 3D height
        output          text, required: the output's name
        layout          "channels_first" ([1, 2, N]) | "channels_last" ([1, N, 2]); N as in the
                        detections output (anchors, or rows for decoder nms)
        uncertainty     "log_sigma" | "log_variance", required: what channel 1 holds
                        (channel 0 is the height in metres); runners report ln sigma in metres

    kind "depth"
      output          table, required:
        name            text, required: e.g. "depth"; shape [1, 1, h, w], [1, h, w] or [h, w]
        kind            "relative_inverse" (MiDaS / Depth Anything) | "metric" (metres), required
        scale           number > 0, default 1: multiplies the raw output (e.g. 0.001 for mm)
      dsf             table, optional: the distance-sensitivity table of this network's object
                      depth (pipeline/gcdr.py DistanceSensitivity), measured on recordings
        edges_m         list of numbers > 0, strictly increasing
        factors         list of numbers > 0, one more than edges_m
                      (absent: the placeholder table of pipeline/gcdr.py)

    kind "ppcdo"
      points          integer >= 1, required: N, points per object
      input           {name}: the [1, N, 3] normalised object points
      output          {name}: the [1, N, 3] per-point offsets

    kind "edge" (a box's bottom edge read again from the frame, pipeline/box_edge.py)
      input           table, required:
        name            text, required: the [N, 3, rows, cols] windows
        rows            integer >= 2, required: frame rows in a window
        cols            integer >= 1, required: columns the box's width is resampled to
        margin          number >= 0, required: of the box's width, taken either side
      output          {name}: the [N, rows + 1] logits, one per boundary between rows
      edge_sigma      table, optional: σ (px) of a refined bottom edge, measured on recordings
                      the model was not trained on: √(floor_px² + (per_height · box height)²)
        floor_px        number > 0, required
        per_height      number >= 0, default 0
                      (absent: the detector's box-edge σ stays)

Example (a YOLOv8 detector)::

    {"name": "towerwatch-det-s", "version": "1.0.0", "kind": "detector", "file": "det_s.int8.onnx",
     "input": {"name": "images", "width": 640, "height": 640, "colour": "rgb",
               "scale": 0.00392156862745098, "letterbox": true},
     "output": {"name": "output0", "decoder": "yolov8"},
     "classes": [{"name": "mobile_crane", "hazard": "machine", "height_prior": false},
                 {"name": "person", "hazard": "person",
                  "height_prior": {"mean_m": 1.72, "sigma_m": 0.09}}],
     "score_threshold": 0.35, "nms_iou": 0.45}
"""
from __future__ import annotations

import json
import posixpath
from dataclasses import dataclass
from typing import Any, Union

from .schema import REQUIRED, ConfigError, Node, Problems

KINDS = ("detector", "depth", "ppcdo", "edge")
LAYOUTS = ("NCHW", "NHWC")
COLOURS = ("rgb", "bgr")
PAD_POSITIONS = ("centre", "top_left")
DECODERS = ("yolov8", "yolox", "nms")
HAZARDS = ("machine", "person", "vehicle", "foreign_object", "animal", "ignore")
HEIGHT_LAYOUTS = ("channels_first", "channels_last")
UNCERTAINTIES = ("log_sigma", "log_variance")
DEPTH_KINDS = ("relative_inverse", "metric")
NMS_COLUMN_NAMES = ("x1", "y1", "x2", "y2", "score", "class", "batch")
NMS_COLUMNS_6 = ("x1", "y1", "x2", "y2", "score", "class")
NMS_COLUMNS_7 = NMS_COLUMNS_6 + ("batch",)


@dataclass(frozen=True)
class InputSpec:
    """How an image becomes the network's input tensor."""

    name: str
    width: int
    height: int
    layout: str
    colour: str
    scale: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    letterbox: bool
    pad_value: float
    pad_position: str


@dataclass(frozen=True)
class HeightPrior:
    mean_m: float
    sigma_m: float


@dataclass(frozen=True)
class ClassSpec:
    name: str
    hazard: str
    height_prior: HeightPrior | None


@dataclass(frozen=True)
class HeightHead:
    output: str
    layout: str
    uncertainty: str


@dataclass(frozen=True)
class DetectorOutput:
    name: str
    decoder: str
    yolox_decoded: bool | None = None
    yolox_strides: tuple[int, ...] = (8, 16, 32)
    nms_columns: tuple[str, ...] | None = None   # None: the default for the column count


@dataclass(frozen=True)
class _Common:
    name: str
    version: str
    kind: str
    file: str
    source: str
    description: str

    @property
    def model_path(self) -> str:
        """The ONNX file's path: ``file`` relative to the manifest's folder; the caller reads it."""
        return posixpath.join(posixpath.dirname(self.source.replace("\\", "/")), self.file)


@dataclass(frozen=True)
class DetectorManifest(_Common):
    input: InputSpec
    output: DetectorOutput
    classes: tuple[ClassSpec, ...]
    score_threshold: float
    nms_iou: float
    max_detections: int
    height_head: HeightHead | None
    agnostic_nms_iou: float | None = None
    box_edge_sigma: tuple[float, float] | None = None
    """(floor_px, per_height) of the detector's box-edge σ, or None for the labelled-box default."""


@dataclass(frozen=True)
class DepthManifest(_Common):
    input: InputSpec
    output_name: str
    output_kind: str
    output_scale: float
    dsf: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    """(edges_m, factors) of the network's distance-sensitivity table, or None for the default."""


@dataclass(frozen=True)
class PpcdoManifest(_Common):
    points: int
    input_name: str
    output_name: str


@dataclass(frozen=True)
class EdgeManifest(_Common):
    """A box-edge model (pipeline/box_edge.py): ``rows`` × ``cols`` windows in, ``rows`` + 1
    boundary logits out; ``margin`` of the box's width either side."""

    rows: int
    cols: int
    margin: float
    input_name: str
    output_name: str
    edge_sigma: tuple[float, float] | None = None
    """(floor_px, per_height) of a refined bottom edge's σ, or None to keep the detector's."""


Manifest = Union[DetectorManifest, DepthManifest, PpcdoManifest, EdgeManifest]


def parse_manifest(text: str | bytes, source: str) -> Manifest:
    """``load_manifest`` from JSON text; a JSON syntax error names the source, line and column."""
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        where = (f"line {exc.lineno} column {exc.colno}: {exc.msg}"
                 if isinstance(exc, json.JSONDecodeError) else str(exc))
        raise ConfigError([f"<json>: not valid JSON ({where})"], source) from None
    return load_manifest(data, source)


def load_manifest(data: Any, source: str) -> Manifest:
    """Validate a manifest dict; every problem is collected and raised as one ConfigError."""
    problems = Problems()
    root = Node(data, "", problems)
    name = root.string("name")
    version = root.string("version")
    kind = root.string("kind", choices=KINDS)
    file = root.string("file")
    description = root.string("description", "", nonempty=False)
    common = dict(name=name, version=version, kind=kind, file=file, source=source,
                  description=description)
    result: Manifest | None = None
    if kind == "detector":
        result = _detector(root, common)
    elif kind == "depth":
        result = _depth(root, common)
    elif kind == "ppcdo":
        result = _ppcdo(root, common)
    elif kind == "edge":
        result = _edge(root, common)
    root.finish()
    problems.raise_if_any(source)
    assert result is not None
    return result


def _raw(node: Node, key: str, default: Any) -> Any:
    """The value of an optional key of a shape the Node readers lack (a list of texts, a table
    or false), marked as read so ``finish`` does not call it unknown."""
    return node.raw(key, default)[1]


def _input(node: Node) -> InputSpec | None:
    name = node.string("name")
    width = node.integer("width", min=1)
    height = node.integer("height", min=1)
    layout = node.string("layout", "NCHW", choices=LAYOUTS)
    colour = node.string("colour", choices=COLOURS)
    scale = node.number("scale", min=0, exclusive_min=True)
    mean = node.vector("mean", 3, [0.0, 0.0, 0.0], unit="")
    std = node.vector("std", 3, [1.0, 1.0, 1.0], unit="")
    if std is not None and any(s <= 0 for s in std):
        node.fail("std", "3 positive numbers", std)
        std = None
    letterbox = node.boolean("letterbox")
    pad_value = node.number("pad_value", 114, min=0, max=255)
    pad_position = node.string("pad_position", "centre", choices=PAD_POSITIONS)
    node.finish()
    values = (name, width, height, layout, colour, scale, mean, std, letterbox, pad_value,
              pad_position)
    if any(v is None for v in values):
        return None
    return InputSpec(name, width, height, layout, colour, scale, tuple(mean), tuple(std),
                     letterbox, pad_value, pad_position)


def _classes(root: Node) -> list[ClassSpec]:
    out: list[ClassSpec] = []
    seen: dict[str, str] = {}
    if not root.has("classes"):
        root.problems.add("classes", "required key is missing (expected a list of class tables)")
    for node in root.tables("classes", min_count=1 if root.has("classes") else 0):
        name = node.string("name")
        hazard = node.string("hazard", choices=HAZARDS)
        prior: HeightPrior | None = None
        prior_ok = True
        raw = _raw(node, "height_prior", False)
        if isinstance(raw, dict):
            p = Node(raw, node.key_path("height_prior"), node.problems)
            mean_m = p.number("mean_m", min=0, exclusive_min=True, unit="m")
            sigma_m = p.number("sigma_m", min=0, exclusive_min=True, unit="m")
            p.finish()
            prior_ok = mean_m is not None and sigma_m is not None
            if prior_ok:
                prior = HeightPrior(mean_m, sigma_m)
        elif raw is not False:
            node.fail("height_prior", "a table {mean_m, sigma_m} or false", raw)
            prior_ok = False
        node.finish()
        if name is not None and name in seen:
            node.problems.add(node.key_path("name"),
                              f"class name {name!r} is already used by {seen[name]}")
        elif name is not None:
            seen[name] = node.path
        if name is not None and hazard is not None and prior_ok:
            out.append(ClassSpec(name, hazard, prior))
    return out


def _detector_output(node: Node) -> DetectorOutput | None:
    name = node.string("name")
    decoder = node.string("decoder", choices=DECODERS)
    decoded: bool | None = None
    strides: tuple[int, ...] = (8, 16, 32)
    columns: tuple[str, ...] | None = None
    ok = True
    if decoder == "yolox":
        decoded = node.boolean("yolox_decoded")
        ok = decoded is not None
        raw = _raw(node, "yolox_strides", [8, 16, 32])
        if (not isinstance(raw, list) or not raw
                or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 1
                           for s in raw)):
            node.fail("yolox_strides", "a list of positive integers (pixels)", raw)
            ok = False
        else:
            strides = tuple(raw)
    if decoder == "nms" and node.has("nms_columns"):
        raw = _raw(node, "nms_columns", None)
        valid = (isinstance(raw, list) and len(raw) in (6, 7)
                 and all(isinstance(c, str) and c in NMS_COLUMN_NAMES for c in raw)
                 and len(set(raw)) == len(raw) and set(NMS_COLUMNS_6) <= set(raw))
        if not valid:
            node.fail("nms_columns", "6 or 7 distinct names from " + ", ".join(NMS_COLUMN_NAMES)
                      + " holding x1, y1, x2, y2, score and class", raw)
            ok = False
        else:
            columns = tuple(raw)
    node.finish()
    if name is None or decoder is None or not ok:
        return None
    return DetectorOutput(name, decoder, decoded, strides, columns)


def _edge_sigma(root: Node, key: str, per_height_default: Any = REQUIRED) -> tuple[bool, tuple[float, float] | None]:
    """An optional box-edge σ table {floor_px > 0, per_height >= 0}: (valid, (floor, per_height) or None)."""
    node = root.table(key, required=False)
    if node is None:
        return True, None
    floor = node.number("floor_px", min=0, exclusive_min=True)
    per = node.number("per_height", per_height_default, min=0)
    node.finish()
    ok = None not in (floor, per)
    return ok, (float(floor), float(per)) if ok else None


def _detector(root: Node, common: dict[str, Any]) -> DetectorManifest | None:
    inp = _input(root.table("input"))
    output = _detector_output(root.table("output"))
    classes = _classes(root)
    score = root.number("score_threshold", 0.35, min=0, max=1, exclusive_min=True)
    iou = root.number("nms_iou", 0.45, min=0, max=1, exclusive_min=True)
    agnostic = root.number("agnostic_nms_iou", None, min=0, max=1, exclusive_min=True)
    max_det = root.integer("max_detections", 100, min=1)
    edge_ok, edge = _edge_sigma(root, "box_edge_sigma")
    head: HeightHead | None = None
    head_ok = True
    hnode = root.table("height_head", required=False)
    if hnode is not None:
        h_out = hnode.string("output")
        h_layout = hnode.string("layout", choices=HEIGHT_LAYOUTS)
        h_unc = hnode.string("uncertainty", choices=UNCERTAINTIES)
        hnode.finish()
        head_ok = None not in (h_out, h_layout, h_unc)
        if head_ok:
            head = HeightHead(h_out, h_layout, h_unc)
        if head_ok and output is not None and h_out == output.name:
            hnode.problems.add(hnode.key_path("output"),
                               f"{h_out!r} is the detections output (output.name); the height "
                               "head must be a separate output")
    if None in (inp, output, score, iou, max_det) or not head_ok or not edge_ok:
        return None
    return DetectorManifest(**common, input=inp, output=output, classes=tuple(classes),
                            score_threshold=score, nms_iou=iou, max_detections=max_det,
                            height_head=head, agnostic_nms_iou=agnostic, box_edge_sigma=edge)


def _depth(root: Node, common: dict[str, Any]) -> DepthManifest | None:
    inp = _input(root.table("input"))
    out = root.table("output")
    name = out.string("name")
    okind = out.string("kind", choices=DEPTH_KINDS)
    scale = out.number("scale", 1.0, min=0, exclusive_min=True)
    out.finish()
    dsf, dsf_ok = None, True
    dnode = root.table("dsf", required=False)
    if dnode is not None:
        edges = dnode.vector("edges_m", unit="m", min_length=0)
        factors = dnode.vector("factors", unit="")
        dnode.finish()
        dsf_ok = _dsf_ok(dnode, edges, factors)
        dsf = (tuple(edges), tuple(factors)) if dsf_ok else None
    if None in (inp, name, okind, scale) or not dsf_ok:
        return None
    return DepthManifest(**common, input=inp, output_name=name, output_kind=okind,
                         output_scale=scale, dsf=dsf)


def _dsf_ok(node: Node, edges: list[float] | None, factors: list[float] | None) -> bool:
    """The DSF table's own rules (pipeline/gcdr.py DistanceSensitivity), named by key."""
    if edges is None or factors is None:
        return False
    ok = True
    if any(not e > 0 for e in edges) or any(b <= a for a, b in zip(edges, edges[1:])):
        node.problems.add(node.key_path("edges_m"), f"expected positive, strictly increasing depths, got {edges}")
        ok = False
    if any(not f > 0 for f in factors):
        node.problems.add(node.key_path("factors"), f"expected positive factors, got {factors}")
        ok = False
    if len(factors) != len(edges) + 1:
        node.problems.add(node.key_path("factors"),
                          f"expected {len(edges) + 1} factors (one more than edges_m), got {len(factors)}")
        ok = False
    return ok


def _ppcdo(root: Node, common: dict[str, Any]) -> PpcdoManifest | None:
    points = root.integer("points", min=1)
    inp = root.table("input")
    in_name = inp.string("name")
    inp.finish()
    out = root.table("output")
    out_name = out.string("name")
    out.finish()
    if None in (points, in_name, out_name):
        return None
    return PpcdoManifest(**common, points=points, input_name=in_name, output_name=out_name)


def _edge(root: Node, common: dict[str, Any]) -> EdgeManifest | None:
    inp = root.table("input")
    in_name = inp.string("name")
    rows = inp.integer("rows", min=2)
    cols = inp.integer("cols", min=1)
    margin = inp.number("margin", min=0.0)
    inp.finish()
    out = root.table("output")
    out_name = out.string("name")
    out.finish()
    sigma_ok, sigma = _edge_sigma(root, "edge_sigma", per_height_default=0.0)
    if None in (in_name, rows, cols, margin, out_name) or not sigma_ok:
        return None
    return EdgeManifest(**common, rows=rows, cols=cols, margin=margin, input_name=in_name, output_name=out_name,
                        edge_sigma=sigma)
