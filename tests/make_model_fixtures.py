"""Build the "bring your own model" fixtures in tests/fixtures/byom/ (re-runnable; deterministic).

    .venv/bin/python tests/make_model_fixtures.py                  # the committed fixtures (KBs)
    /path/to/torchvenv/bin/python tests/make_model_fixtures.py --ultralytics OUT/
        # real exports, where ultralytics and torch are installed (not committed: 12 MB each)

The committed files are *structurally equivalent* to what the exporters write, built here with
onnx's helper API so that they stay a few KB (a random-init YOLOv8n is 12.2 MiB at any input
size, its weights are what is big). Equivalent means what towerwatch reads is the same:

* ``yolov8n_320.onnx``: Ultralytics ``YOLO("yolov8n.yaml").export(format="onnx", opset=17,
  imgsz=320)``: input ``images`` [1, 3, 320, 320] float; output ``output0`` [1, 84, 2100]
  (cx, cy, w, h in input pixels from distances to the anchor points of strides 8/16/32, then 80
  sigmoid class scores); metadata_props as Ultralytics 8.4 writes them (``names`` as a Python
  dict literal of the 80 COCO names, ``stride``, ``imgsz`` [h, w], ``task``, ``end2end``, ...).
  A strided-conv backbone with one 1x1 head per level instead of CSP blocks and DFL.
* ``yolov8n_320_nms.onnx``: the same with ``nms=True``: ``output0`` [1, 300, 6] (x1, y1, x2, y2,
  score, class), ``end2end`` True. The 300 rows are the top-300 scores (TopK), not a real NMS.
* ``yolov8n_320_dynamic.onnx``: ``dynamic=True``: input [batch, 3, height, width], output
  [batch, 84, anchors]; the anchor grid is a constant of the 320 x 320 grid, so it runs at
  320 x 320 only (Ultralytics builds the grid in the graph).
* ``yolov8n_320_ext.onnx`` + ``yolov8n_320_ext.onnx.data``: the plain model with every tensor over
  1 KB in an external data file, as torch 2.13's default (dynamo) exporter writes large models
  (small shape constants stay inline: onnxruntime cannot read a Reshape shape from external data).
* ``depth_relative.onnx`` / ``depth_metric.onnx``: Depth Anything V2 through transformers
  (``torch.onnx.export`` of ``AutoModelForDepthEstimation``): input ``pixel_values`` [batch, 3,
  height, width], output ``predicted_depth`` [batch, height, width]; the relative head ends in
  ReLU, the metric head in Sigmoid x max_depth (20 m), as transformers' DepthAnythingDepthHead.

With ``--ultralytics OUT`` the script instead exports a random-initialised YOLOv8n with the COCO
names through Ultralytics itself (plain, ``nms=True``, ``dynamic=True``) and re-saves the plain
one with external data. On this project's machine Ultralytics 8.4.190 with torch 2.13.0+cpu
exported the plain and dynamic models; ``nms=True`` needs a torchvision whose C++ ops match
torch (it failed here with ``operator torchvision::nms does not exist``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "fixtures" / "byom"
COCO = ["person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat",
        "traffic light", "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat",
        "dog", "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "backpack",
        "umbrella", "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball",
        "kite", "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket",
        "bottle", "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple",
        "sandwich", "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair",
        "couch", "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse",
        "remote", "keyboard", "cell phone", "microwave", "oven", "toaster", "sink",
        "refrigerator", "book", "clock", "vase", "scissors", "teddy bear", "hair drier",
        "toothbrush"]
SIZE = 320
STRIDES = (8, 16, 32)


def ultralytics_metadata(nms: bool, dynamic: bool) -> dict[str, str]:
    """metadata_props as Ultralytics 8.4's ONNX exporter writes them (values are str())."""
    names = {i: n for i, n in enumerate(COCO)}
    return {"description": "Ultralytics YOLOv8n model ", "author": "Ultralytics",
            "date": "2026-01-01T00:00:00+00:00", "version": "8.4.190",
            "license": "AGPL-3.0 License (https://ultralytics.com/license)",
            "docs": "https://docs.ultralytics.com", "stride": "32", "task": "detect",
            "batch": "1", "imgsz": str([SIZE, SIZE]), "names": str(names), "channels": "3",
            "end2end": str(nms), "head": "Detect",
            "args": str({"batch": 1, "half": False, "dynamic": dynamic, "simplify": False,
                         "opset": 17, "nms": nms})}


def _anchors() -> tuple[np.ndarray, np.ndarray]:
    pts, strides = [], []
    for s in STRIDES:
        n = SIZE // s
        yv, xv = np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5, indexing="ij")
        pts.append(np.stack([xv.ravel(), yv.ravel()]))
        strides.append(np.full(n * n, s, np.float32))
    return (np.concatenate(pts, 1)[None].astype(np.float32),       # [1, 2, 2100] grid units
            np.concatenate(strides)[None, None].astype(np.float32))  # [1, 1, 2100]


def yolov8_like(nms: bool = False, dynamic: bool = False):
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    rng = np.random.default_rng(8)
    nc = len(COCO)
    inits, nodes = [], []

    def const(name, arr):
        inits.append(numpy_helper.from_array(np.asarray(arr), name))
        return name

    def conv(x, cin, cout, k, s, name, act=True):
        w = const(name + ".w", rng.normal(0, (2.0 / (cin * k * k)) ** 0.5,
                                          (cout, cin, k, k)).astype(np.float32))
        b = const(name + ".b", np.zeros(cout, np.float32))
        nodes.append(helper.make_node("Conv", [x, w, b], [name], kernel_shape=[k, k],
                                      strides=[s, s], pads=[k // 2] * 4, name=name + "_conv"))
        if not act:
            return name
        nodes.append(helper.make_node("Sigmoid", [name], [name + ".sig"]))
        nodes.append(helper.make_node("Mul", [name, name + ".sig"], [name + ".silu"]))  # SiLU
        return name + ".silu"

    x = conv("images", 3, 8, 3, 2, "b0")        # /2
    x = conv(x, 8, 8, 3, 2, "b1")               # /4
    p3 = conv(x, 8, 16, 3, 2, "b2")             # /8
    p4 = conv(p3, 16, 16, 3, 2, "b3")           # /16
    p5 = conv(p4, 16, 16, 3, 2, "b4")           # /32
    levels = []
    shape = const("flat_shape", np.array([0, 4 + nc, -1], np.int64))
    for i, p in enumerate((p3, p4, p5)):
        cin = 16
        box = conv(p, cin, 4, 1, 1, f"h{i}.box", act=False)
        cls_w = rng.normal(0, 0.4, (nc, cin, 1, 1)).astype(np.float32)
        cls_b = np.full(nc, -2.5, np.float32)
        nodes.append(helper.make_node("Conv", [p, const(f"h{i}.cls.w", cls_w),
                                               const(f"h{i}.cls.b", cls_b)], [f"h{i}.cls"]))
        nodes.append(helper.make_node("Concat", [box, f"h{i}.cls"], [f"h{i}.cat"], axis=1))
        nodes.append(helper.make_node("Reshape", [f"h{i}.cat", shape], [f"h{i}.flat"]))
        levels.append(f"h{i}.flat")
    nodes.append(helper.make_node("Concat", levels, ["raw"], axis=2))          # [b, 84, 2100]
    split = const("split", np.array([4, nc], np.int64))
    nodes.append(helper.make_node("Split", ["raw", split], ["dist", "logits"], axis=1))
    nodes.append(helper.make_node("Softplus", ["dist"], ["ltrb"]))            # distances >= 0
    anchors, strides = _anchors()
    two = const("two_split", np.array([2, 2], np.int64))
    nodes.append(helper.make_node("Split", ["ltrb", two], ["lt", "rb"], axis=1))
    nodes += [helper.make_node("Sub", [const("anchors", anchors), "lt"], ["x1y1"]),
              helper.make_node("Add", ["anchors", "rb"], ["x2y2"]),
              helper.make_node("Add", ["x1y1", "x2y2"], ["c2"]),
              helper.make_node("Mul", ["c2", const("half", np.float32(0.5))], ["cxy"]),
              helper.make_node("Sub", ["x2y2", "x1y1"], ["wh"]),
              helper.make_node("Concat", ["cxy", "wh"], ["box_g"], axis=1),
              helper.make_node("Mul", ["box_g", const("strides", strides)], ["box_px"]),
              helper.make_node("Sigmoid", ["logits"], ["scores"])]
    head_out = "output0" if not nms else "dets"
    nodes.append(helper.make_node("Concat", ["box_px", "scores"], [head_out], axis=1))
    batch = "batch" if dynamic else 1
    if dynamic:
        in_shape = ["batch", 3, "height", "width"]
    else:
        in_shape = [1, 3, SIZE, SIZE]
    if nms:
        # [1, 84, N] -> [1, 300, 6]: top-300 by best class score (Ultralytics: NMS then pad)
        nodes += [helper.make_node("Transpose", [head_out], ["rows"], perm=[0, 2, 1]),
                  helper.make_node("ReduceMax", ["scores"], ["best"], axes=[1], keepdims=0),
                  helper.make_node("ArgMax", ["scores"], ["cls_i"], axis=1, keepdims=0),
                  helper.make_node("TopK", ["best", const("k", np.array([300], np.int64))],
                                   ["top_s", "top_i"], axis=1),
                  helper.make_node("Squeeze", ["top_i", const("ax0", np.array([0], np.int64))],
                                   ["idx"]),
                  helper.make_node("Squeeze", ["box_px", "ax0"], ["bx"]),
                  helper.make_node("Gather", ["bx", "idx"], ["bsel"], axis=1),      # [4, 300]
                  helper.make_node("Split", ["bsel", two], ["sel_c", "sel_wh"], axis=0),
                  helper.make_node("Mul", ["sel_wh", "half"], ["sel_hw"]),
                  helper.make_node("Sub", ["sel_c", "sel_hw"], ["sel_x1"]),
                  helper.make_node("Add", ["sel_c", "sel_hw"], ["sel_x2"]),
                  helper.make_node("Squeeze", ["cls_i", "ax0"], ["cls_v"]),
                  helper.make_node("Gather", ["cls_v", "idx"], ["cls_sel"], axis=0),
                  helper.make_node("Cast", ["cls_sel"], ["cls_f"], to=TensorProto.FLOAT),
                  helper.make_node("Unsqueeze", ["cls_f", "ax0"], ["cls_r"]),
                  helper.make_node("Concat", ["sel_x1", "sel_x2", "top_s", "cls_r"], ["t6"],
                                   axis=0),                                        # [6, 300]
                  helper.make_node("Transpose", ["t6"], ["t6t"], perm=[1, 0]),
                  helper.make_node("Unsqueeze", ["t6t", "ax0"], ["output0"])]
        out_shape = [batch, 300, 6]
    else:
        out_shape = [batch, 4 + nc, "anchors" if dynamic else 2100]
    graph = helper.make_graph(
        nodes, "main_graph",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, in_shape)],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, out_shape)],
        initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)],
                              producer_name="pytorch", producer_version="2.13.0")
    model.ir_version = 8
    for k, v in ultralytics_metadata(nms, dynamic).items():
        model.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(model)
    return model


def depth_like(metric: bool):
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    rng = np.random.default_rng(14)
    inits = [numpy_helper.from_array(rng.normal(0, 0.3, (4, 3, 3, 3)).astype(np.float32), "w1"),
             numpy_helper.from_array(np.zeros(4, np.float32), "b1"),
             numpy_helper.from_array(rng.normal(0, 0.3, (1, 4, 1, 1)).astype(np.float32), "w2"),
             numpy_helper.from_array(np.array([0.5], np.float32), "b2"),
             numpy_helper.from_array(np.array([1, 1, 2, 2], np.float32), "scales"),
             numpy_helper.from_array(np.array([1], np.int64), "ax1"),
             numpy_helper.from_array(np.float32(20.0), "max_depth")]
    nodes = [helper.make_node("Conv", ["pixel_values", "w1", "b1"], ["c1"], kernel_shape=[3, 3],
                              strides=[2, 2], pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["c1"], ["r1"]),
             helper.make_node("Conv", ["r1", "w2", "b2"], ["c2"]),
             helper.make_node("Resize", ["c2", "", "scales"], ["up"], mode="linear"),
             helper.make_node("Squeeze", ["up", "ax1"], ["sq"])]
    if metric:
        nodes += [helper.make_node("Sigmoid", ["sq"], ["sg"]),
                  helper.make_node("Mul", ["sg", "max_depth"], ["predicted_depth"])]
    else:
        nodes += [helper.make_node("Relu", ["sq"], ["predicted_depth"])]
    graph = helper.make_graph(
        nodes, "main_graph",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT,
                                       ["batch_size", 3, "height", "width"])],
        [helper.make_tensor_value_info("predicted_depth", TensorProto.FLOAT,
                                       ["batch_size", "height", "width"])],
        initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)],
                              producer_name="pytorch", producer_version="2.13.0")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def build_committed(out: Path) -> list[Path]:
    import onnx
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, model in [("yolov8n_320.onnx", yolov8_like()),
                        ("yolov8n_320_nms.onnx", yolov8_like(nms=True)),
                        ("yolov8n_320_dynamic.onnx", yolov8_like(dynamic=True)),
                        ("depth_relative.onnx", depth_like(False)),
                        ("depth_metric.onnx", depth_like(True))]:
        onnx.save_model(model, str(out / name))
        written.append(out / name)
    ext = out / "yolov8n_320_ext.onnx"
    data = ext.name + ".data"
    (out / data).unlink(missing_ok=True)
    onnx.save_model(yolov8_like(), str(ext), save_as_external_data=True,
                    all_tensors_to_one_file=True, location=data, size_threshold=1024)
    written += [ext, out / data]
    return written


def build_ultralytics(out: Path) -> list[Path]:
    import onnx
    import torch
    from ultralytics import YOLO
    torch.set_num_threads(1)
    torch.manual_seed(0)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for tag, kw in [("", {}), ("_dynamic", {"dynamic": True}), ("_nms", {"nms": True})]:
        model = YOLO("yolov8n.yaml")                      # random init, no weights downloaded
        model.model.names = {i: n for i, n in enumerate(COCO)}
        try:
            path = Path(model.export(format="onnx", opset=17, imgsz=SIZE, simplify=False, **kw))
        except Exception as exc:                          # e.g. torchvision ops for nms=True
            print(f"ultralytics export{tag or ' (plain)'} failed: {exc}", file=sys.stderr)
            continue
        dest = out / f"yolov8n_{SIZE}{tag}.onnx"
        path.replace(dest)
        written.append(dest)
    plain = out / f"yolov8n_{SIZE}.onnx"
    if plain.exists():
        ext = out / f"yolov8n_{SIZE}_ext.onnx"
        (out / (ext.name + ".data")).unlink(missing_ok=True)
        onnx.save_model(onnx.load(str(plain)), str(ext), save_as_external_data=True,
                        all_tensors_to_one_file=True, location=ext.name + ".data",
                        size_threshold=1024)
        written += [ext, out / (ext.name + ".data")]
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=str(OUT), help=f"output folder (default {OUT})")
    p.add_argument("--ultralytics", metavar="OUT",
                   help="real Ultralytics exports into OUT instead (needs ultralytics + torch)")
    args = p.parse_args(argv)
    files = (build_ultralytics(Path(args.ultralytics)) if args.ultralytics
             else build_committed(Path(args.out)))
    for f in files:
        print(f"{f}  {f.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
