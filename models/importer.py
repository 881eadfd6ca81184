"""Propose a manifest for an ONNX model as an exporter wrote it (`towerwatch models import`).

Ultralytics YOLOv8 / YOLO11 exports (plain head or ``nms=True``, static or ``dynamic=True``),
YOLOX exports and depth networks (Depth Anything / MiDaS style relative inverse depth, or metric
depth) are recognised from the graph itself:

* the image input: its name, layout (where the 3 channels are) and size (static dims, else the
  export's ``imgsz`` metadata, else ``--size``);
* the decoder, from the output shapes on one run at that size: ``[1, 4+nc, N]`` with N the grid
  cells of strides 8/16/32 is a YOLOv8/11 raw head; ``[1, N, 6|7]`` an NMS-included export;
  ``[1, N, 5+nc]`` YOLOX; a ``[1, (1,) h, w]`` map with the input's aspect a depth map;
* the class names, from the ``names`` metadata Ultralytics writes (or ``--names FILE``);
* relative or metric depth, from the op that makes the depth output (Depth Anything's relative
  head ends in ReLU, its metric head in Sigmoid x max_depth), or ``--depth-kind``.

Each class name is mapped to a hazard kind: ``--map NAME=KIND`` first (KIND one of the manifest's
hazard kinds, or a class of config/hazard_classes.toml, whose kind and height prior it takes),
then a class of the same name in config/hazard_classes.toml, then the COCO defaults below; a name
with none of these is ``ignore`` and listed, so nothing is dropped unseen.
A models/ tool: imports pipeline only (and the onnx package when installed, for the depth head).
"""
from __future__ import annotations

import ast
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.manifest import HAZARDS, load_manifest

# COCO-80 names (the Ultralytics / YOLOX pretrained set) that are hazards near a line; the other
# COCO names are household objects, food, sports gear: ignored.
COCO_HAZARDS = {
    "person": "person",
    "bicycle": "vehicle", "car": "vehicle", "motorcycle": "vehicle", "bus": "vehicle",
    "train": "vehicle", "truck": "vehicle", "boat": "vehicle",
    "kite": "foreign_object", "umbrella": "foreign_object",
    "bird": "animal", "cat": "animal", "dog": "animal", "horse": "animal", "sheep": "animal",
    "cow": "animal", "elephant": "animal", "bear": "animal", "zebra": "animal",
    "giraffe": "animal",
}
# words in a user's own class names that mean construction machinery
MACHINE_WORDS = ("crane", "excavator", "digger", "bulldozer", "dozer", "loader", "backhoe",
                 "pump", "drill", "piling", "pile_driver", "boom", "aerial_lift", "cherry_picker")
IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]
DEFAULT_SIZE = {"detector": (640, 640), "depth": (518, 518)}   # Ultralytics / Depth Anything
YOLO_STRIDES = (8, 16, 32)
SHAPE_OPS = ("Squeeze", "Unsqueeze", "Reshape", "Identity", "Cast", "Flatten", "Transpose",
             "Mul", "Div", "Add", "Resize", "Slice", "Gather")


class ImportProblem(ValueError):
    """What the importer cannot tell from the model, with the flag that settles it."""


@dataclass
class Proposal:
    manifest: dict[str, Any]
    notes: list[str] = field(default_factory=list)          # what was recognised, and from what
    ignored: list[str] = field(default_factory=list)        # class names mapped to "ignore"
    mapping: list[tuple[str, str, str]] = field(default_factory=list)   # name, hazard, why


def parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX,]\s*(\d+)\s*", text or "")
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise ImportProblem(f"--size: expected WIDTHxHEIGHT in pixels, e.g. 640x384, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def parse_maps(items: list[str] | None, table: dict[str, Any]) -> dict[str, tuple[str, str]]:
    """``NAME=KIND`` items -> {name: (hazard kind, target)}; a bad item names itself."""
    out: dict[str, tuple[str, str]] = {}
    for item in items or []:
        name, sep, target = item.partition("=")
        name, target = name.strip(), target.strip()
        if not sep or not name or not target:
            raise ImportProblem(f"--map {item!r}: expected NAME=KIND, e.g. truck=vehicle")
        if target in HAZARDS:
            out[name] = (target, target)
        elif target in table:
            out[name] = (table[target]["hazard"], target)
        else:
            raise ImportProblem(f"--map {item!r}: {target!r} is neither a hazard kind "
                               f"({', '.join(HAZARDS)}) nor a class of "
                               f"config/hazard_classes.toml ({', '.join(sorted(table))})")
    return out


def read_names_file(path: str | Path) -> list[str]:
    """Class names from a text file (one per line), a JSON list / {index: name} object, or a
    data YAML's ``names:`` block as Ultralytics writes it."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ImportProblem(f"--names {p}: cannot read ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except ValueError:
        data = None
    if data is None:
        block = re.search(r"^names:\s*\n((?:[ \t]+\S.*\n?)+)", text, re.M)
        if block:
            data = {int(k): v.strip().strip("'\"") for k, v in
                    re.findall(r"^[ \t]+(\d+)\s*:\s*(.+?)\s*$", block.group(1), re.M)}
        else:
            data = [ln.strip() for ln in text.splitlines() if ln.strip()]
    names = _names_from(data)
    if not names:
        raise ImportProblem(f"--names {p}: no class names found")
    return names


def _names_from(data: Any) -> list[str]:
    if isinstance(data, dict):
        try:
            keys = sorted(int(k) for k in data)
        except (TypeError, ValueError):
            return []
        if keys != list(range(len(keys))):
            return []
        return [str(data[k] if k in data else data[str(k)]) for k in keys]
    if isinstance(data, (list, tuple)):
        return [str(v) for v in data]
    return []


def metadata_names(meta: dict[str, str]) -> list[str] | None:
    """Ultralytics writes ``names`` as a Python dict literal {0: 'person', ...}."""
    raw = meta.get("names")
    if not raw:
        return None
    try:
        data = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        try:
            data = json.loads(raw)
        except ValueError:
            return None
    return _names_from(data) or None


def _session(path: Path):
    from pipeline.onnx_session import inputs_of, make_session, outputs_of
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ImportProblem(f"{path}: no such file") from None
    s = make_session(data, 1, str(path))
    return s, inputs_of(s), outputs_of(s), dict(s.get_modelmeta().custom_metadata_map)


def _image_input(inputs) -> tuple[Any, str]:
    images = [t for t in inputs if len(t.shape) == 4]
    if len(inputs) != 1 or not images:
        have = "; ".join(t.describe() for t in inputs)
        raise ImportProblem(f"the model needs one image input [1, 3, h, w] or [1, h, w, 3]; it "
                           f"has {have}")
    t = images[0]
    layout = "NHWC" if t.shape[3] == 3 and t.shape[1] != 3 else "NCHW"
    return t, layout


def _static_size(t, layout: str) -> tuple[int, int] | None:
    h, w = (t.shape[2], t.shape[3]) if layout == "NCHW" else (t.shape[1], t.shape[2])
    return (w, h) if isinstance(w, int) and isinstance(h, int) else None


def _metadata_size(meta: dict[str, str]) -> tuple[int, int] | None:
    raw = meta.get("imgsz")
    if not raw:
        return None
    try:
        v = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return None
    if isinstance(v, int):
        return v, v
    if isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, int) for x in v):
        return int(v[1]), int(v[0])          # Ultralytics imgsz is [height, width]
    return None


def _probe_outputs(session, inp, layout: str, size: tuple[int, int]) -> dict[str, tuple]:
    w, h = size
    shape = (1, 3, h, w) if layout == "NCHW" else (1, h, w, 3)
    dtype = {"tensor(uint8)": np.uint8, "tensor(float16)": np.float16}.get(inp.type, np.float32)
    x = np.full(shape, 114 if dtype == np.uint8 else 0.45, dtype=dtype)
    try:
        outs = session.run(None, {inp.name: x})
    except Exception as exc:
        from pipeline.onnx_session import _ort_message
        raise ImportProblem(f"the model does not run at {w}x{h} ({_ort_message(exc)}); give the "
                           "size it was exported for with --size WxH") from None
    return {o.name: tuple(v.shape) for o, v in zip(session.get_outputs(), outs)}


def _is_depth_map(shape: tuple, size: tuple[int, int]) -> bool:
    if len(shape) not in (3, 4) or any(d != 1 for d in shape[:-2]):
        return False
    h, w = shape[-2:]
    aspect = size[1] / size[0]
    return h >= 8 and w >= 8 and abs(h / w - aspect) <= 0.1 * aspect


def depth_kind_from_graph(path: Path, output: str) -> str | None:
    """"metric" when the op making the depth output (through shape and scale ops) is a Sigmoid
    (Depth Anything metric head: sigmoid x max_depth), "relative_inverse" for ReLU / Softplus;
    None when it cannot be told (or the onnx package is missing)."""
    try:
        import onnx
        g = onnx.load(str(path), load_external_data=False).graph
    except Exception:
        return None
    producer = {o: n for n in g.node for o in n.output}
    t, seen = output, 0
    while t in producer and seen < 50:
        n = producer[t]
        seen += 1
        if n.op_type == "Sigmoid":
            return "metric"
        if n.op_type in ("Relu", "Softplus"):
            return "relative_inverse"
        if n.op_type not in SHAPE_OPS:
            return None
        data_inputs = [i for i in n.input if i in producer]
        if not data_inputs:
            return None
        t = data_inputs[0]
    return None


def _load_table() -> dict[str, Any]:
    import tomllib

    import config as config_pkg
    p = Path(config_pkg.__file__).resolve().parent / "hazard_classes.toml"
    return tomllib.loads(p.read_text(encoding="utf-8")).get("classes", {})


def map_classes(names: list[str], maps: dict[str, tuple[str, str]], table: dict[str, Any]
                ) -> tuple[list[dict[str, Any]], list[tuple[str, str, str]], list[str]]:
    """Manifest class tables, (name, hazard, why) for each, and the ignored names."""
    classes, why, ignored = [], [], []
    unused = set(maps) - set(names)
    if unused:
        raise ImportProblem(f"--map: {', '.join(sorted(unused))} not among the model's class "
                           f"names ({', '.join(names[:12])}{', ...' if len(names) > 12 else ''})")
    for name in names:
        key = name.strip().lower().replace(" ", "_").replace("-", "_")
        target = None
        if name in maps:
            hazard, target = maps[name]
            reason = f"--map {name}={target}"
        elif name in table or key in table:
            target = name if name in table else key
            hazard, reason = table[target]["hazard"], f"config/hazard_classes.toml [{target}]"
        elif key in HAZARDS:
            hazard, reason = key, "the name is a hazard kind"
        elif key in COCO_HAZARDS:
            hazard, reason = COCO_HAZARDS[key], "COCO default"
        elif any(w in key for w in MACHINE_WORDS):
            hazard, reason = "machine", "construction-machine name"
        else:
            hazard, reason = "ignore", "no hazard class"
        entry: dict[str, Any] = {"name": name, "hazard": hazard}
        row = table.get(target) if target else None
        if row is None and hazard != "ignore":
            row = table.get(key)
        if row and row.get("height_prior", True) is not False and "height_m" in row:
            entry["height_prior"] = {"mean_m": row["height_m"], "sigma_m": row["height_sigma_m"]}
        classes.append(entry)
        why.append((name, hazard, reason))
        if hazard == "ignore":
            ignored.append(name)
    if all(c["hazard"] == "ignore" for c in classes):
        raise ImportProblem("no class name maps to a hazard (all would be ignored); map them with "
                           "--map NAME=KIND, KIND one of " + ", ".join(HAZARDS[:-1]))
    return classes, why, ignored


def propose(path: str | Path, *, size: tuple[int, int] | None = None, kind: str | None = None,
            maps: list[str] | None = None, names: list[str] | None = None,
            depth_kind: str | None = None, yolox_raw: bool = False, name: str | None = None,
            score_threshold: float | None = None) -> Proposal:
    """The manifest for the model at ``path`` as it would be written beside it."""
    path = Path(path)
    session, inputs, outputs, meta = _session(path)
    inp, layout = _image_input(inputs)
    notes: list[str] = []
    table = _load_table()
    mapped = parse_maps(maps, table)
    if meta.get("task") and meta["task"] != "detect":
        raise ImportProblem(f"the export's task is {meta['task']!r}; the unit takes detection "
                           "models (task 'detect') and depth models")
    static = _static_size(inp, layout)
    if static and size and size != static:
        raise ImportProblem(f"--size {size[0]}x{size[1]}: the model's input is fixed at "
                           f"{static[0]}x{static[1]}")
    chosen = size or static or _metadata_size(meta)
    origin = ("--size" if size else "the model's input shape" if static
              else "the export's imgsz metadata" if chosen else None)
    guess_kind = kind
    if chosen is None:
        # dynamic and no metadata: probe at a detector size first; a depth map tells itself
        chosen = DEFAULT_SIZE[kind or "detector"]
        origin = f"default for a dynamic input ({chosen[0]}x{chosen[1]}; set it with --size)"
    shapes = _probe_outputs(session, inp, layout, chosen)
    depth_outs = [n for n, s in shapes.items() if _is_depth_map(s, chosen)]
    if guess_kind is None:
        guess_kind = "depth" if depth_outs and len(shapes) == 1 else "detector"
        if guess_kind == "depth" and size is None and not static and not _metadata_size(meta):
            chosen = DEFAULT_SIZE["depth"]
            origin = ("default for a dynamic depth input (Depth Anything's 518x518; set it with "
                      "--size, a multiple of 14 for ViT models)")
            shapes = _probe_outputs(session, inp, layout, chosen)
            depth_outs = [n for n, s in shapes.items() if _is_depth_map(s, chosen)]
    notes.append(f"input {inp.describe()}: {layout}, {chosen[0]}x{chosen[1]} from {origin}")
    w, h = chosen
    desc = meta.get("description", "").strip()
    base = {"name": name or path.stem, "version": str(meta.get("version", "0")),
            "kind": guess_kind, "file": path.name}
    if guess_kind == "depth":
        if not depth_outs:
            raise ImportProblem("no output is a depth map with the input's aspect; outputs: "
                               + "; ".join(f"{n} {list(s)}" for n, s in shapes.items()))
        out = depth_outs[0]
        dk = depth_kind or depth_kind_from_graph(path, out)
        how = ("--depth-kind" if depth_kind else "the op that makes the output" if dk
               else "default: could not be told from the graph, set --depth-kind")
        dk = dk or "relative_inverse"
        notes.append(f"depth output {out!r} {list(shapes[out])}: {dk} ({how})")
        hf = inp.name == "pixel_values"
        base["input"] = {"name": inp.name, "width": w, "height": h, "layout": layout,
                         "colour": "rgb", "scale": 1 / 255, "letterbox": False}
        if hf:
            base["input"].update(mean=IMAGENET_MEAN, std=IMAGENET_STD)
            notes.append("input 'pixel_values': a transformers export; ImageNet mean/std, RGB, "
                         "stretched to the input size as its image processor does")
        else:
            notes.append("input normalised as pixel/255, RGB, no mean/std: check the model's card")
        base["output"] = {"name": out, "kind": dk}
        base["description"] = (desc + " " if desc else "") + f"Imported from {path.name}."
        prop = Proposal(base, notes)
    else:
        prop = _detector(path, base, inp, layout, chosen, shapes, meta, names, mapped, table,
                         yolox_raw, notes)
        if score_threshold is not None:
            prop.manifest["score_threshold"] = score_threshold
        prop.manifest["description"] = (desc + " " if desc else "") + f"Imported from {path.name}."
    load_manifest(prop.manifest, str(path.with_suffix(".json")))    # the schema accepts it
    return prop


def _detector(path, base, inp, layout, size, shapes, meta, names, mapped, table, yolox_raw,
              notes) -> Proposal:
    w, h = size
    cands = {n: s for n, s in shapes.items() if len(s) == 3 and s[0] == 1}
    if not cands:
        raise ImportProblem("no detections output [1, A, B] among "
                           + "; ".join(f"{n} {list(s)}" for n, s in shapes.items()))
    out, (_, a, b) = next(iter(cands.items()))
    if names is None:
        names = metadata_names(meta)
        src = "the export's names metadata" if names else None
    else:
        src = "--names"
    nc = len(names) if names else None
    strides = [s for s in YOLO_STRIDES if w % s == 0 and h % s == 0]
    grid = sum((w // s) * (h // s) for s in YOLO_STRIDES) if len(strides) == 3 else None
    end2end = str(meta.get("end2end", "")).lower() == "true" or "'nms': True" in meta.get("args", "")
    decoder = None
    if b in (6, 7) and (end2end or nc is None or a != 4 + nc) and a != grid:
        decoder, why = "nms", f"[1, {a}, {b}]: one row per kept box (x1, y1, x2, y2, score, class)"
    elif (nc is not None and a == 4 + nc) or (nc is None and b == grid):
        decoder, why = "yolov8", f"[1, 4+nc={a}, N={b}]: a YOLOv8/11 raw head"
    elif (nc is not None and b == 5 + nc) or (nc is None and a == grid):
        decoder, why = "yolox", f"[1, N={a}, 5+nc={b}]: a YOLOX head"
    if decoder is None:
        raise ImportProblem(f"output {out!r} [1, {a}, {b}] is none of the detector layouts "
                           f"(YOLOv8/11 [1, 4+nc, N], NMS [1, N, 6|7], YOLOX [1, N, 5+nc])"
                           + (f" for the {nc} class names" if nc else ""))
    if names is None:
        if decoder == "nms":
            raise ImportProblem("the model's metadata has no class names and an NMS output does "
                               "not tell their number; give --names FILE (one name per line, or "
                               "the training data YAML)")
        nc = a - 4 if decoder == "yolov8" else b - 5
        names = [f"class{i}" for i in range(nc)]
        src = "none in the metadata: numbered; give --names FILE for the real ones"
    if decoder == "yolov8" and a != 4 + len(names):
        raise ImportProblem(f"output {out!r} [1, {a}, {b}] has {a - 4} classes but {src} lists "
                           f"{len(names)}")
    if decoder == "yolox" and b != 5 + len(names):
        raise ImportProblem(f"output {out!r} [1, {a}, {b}] has {b - 5} classes but {src} lists "
                           f"{len(names)}")
    notes.append(f"detections output {out!r} {why}: decoder {decoder!r}")
    notes.append(f"{len(names)} class names from {src}")
    classes, mapping, ignored = map_classes(names, mapped, table)
    m = dict(base)
    if decoder == "yolox":
        m["input"] = {"name": inp.name, "width": w, "height": h, "layout": layout,
                      "colour": "bgr", "scale": 1, "letterbox": True, "pad_value": 114,
                      "pad_position": "top_left"}
        m["output"] = {"name": out, "decoder": "yolox", "yolox_decoded": not yolox_raw}
        notes.append("YOLOX preprocessing: BGR, raw 0-255 pixels, top-left letterbox; boxes "
                     + ("raw grid (--yolox-raw)" if yolox_raw else
                        "decoded in the graph (YOLOX's export default; --yolox-raw if not)"))
    else:
        m["input"] = {"name": inp.name, "width": w, "height": h, "layout": layout,
                      "colour": "rgb", "scale": 1 / 255, "letterbox": True, "pad_value": 114,
                      "pad_position": "centre"}
        m["output"] = {"name": out, "decoder": decoder}
        notes.append("Ultralytics preprocessing: RGB, pixel/255, centred letterbox, pad 114")
    m["classes"] = classes
    if decoder == "nms":
        m["max_detections"] = max(1, a)
    return Proposal(m, notes, ignored, mapping)


def write_manifest(prop: Proposal, model: str | Path, out: str | Path | None = None,
                   force: bool = False) -> Path:
    model = Path(model)
    dest = Path(out) if out else model.with_suffix(".json")
    if dest.exists() and not force:
        raise ImportProblem(f"{dest}: already exists; --force to replace it, or --out ANOTHER.json")
    data = dict(prop.manifest)
    if dest.resolve().parent != model.resolve().parent:
        import os
        data["file"] = os.path.relpath(model.resolve(), dest.resolve().parent).replace(os.sep, "/")
    load_manifest(data, str(dest))
    tmp = dest.with_name(dest.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    tmp.replace(dest)
    return dest
