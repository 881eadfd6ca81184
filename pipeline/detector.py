"""The detection stage: an ONNX detector described by its manifest -> boxes in frame pixels.

Pre-processing, output decoding and NMS all follow the manifest (pipeline/manifest.py), so
Ultralytics YOLOv8/11, YOLOX (decoded or raw grid) and NMS-included exports plug in without code.
At load the manifest is checked against the model's real inputs and outputs, and a mismatch is
refused with a message naming both; a wrong class list would otherwise silently mislabel cranes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import cv2
import numpy as np

from .manifest import NMS_COLUMNS_6, NMS_COLUMNS_7, DetectorManifest
from .onnx_session import (ImageTransform, ModelError, TensorInfo,
                           check_model_input, check_output_type, find_tensor, inputs_of,
                           make_session, outputs_of, preprocess, run_session)

__all__ = ["DETECTIONS_CAPPED", "Detection", "Detector", "decode", "decode_counted", "preprocess"]

MIN_BOX_PX = 0.5          # boxes narrower or lower than this (frame px, after clipping) are dropped
MAX_CANDIDATES = 1024     # highest-scoring candidates that enter NMS
DETECTIONS_CAPPED = "DETECTIONS_CAPPED"   # the fault perception reports when max_objects bit


@dataclass(frozen=True)
class Detection:
    """One object: box (x1, y1, x2, y2) in frame pixels, clipped to the frame; the class from the
    manifest; and, from a height head, the object's 3D height in metres with ln sigma (metres)."""

    box: tuple[float, float, float, float]
    score: float
    class_id: int
    class_name: str
    hazard: str
    height_m: float | None = None
    height_log_sigma: float | None = None


class Detector:
    """Runs a manifest-described ONNX detector on BGR frames.

    ``score_threshold`` overrides the manifest's (the unit config's ``models.score_threshold``).
    ``max_objects`` (the unit config's ``models.max_objects``) bounds the detections of one frame,
    best score first, so the per-object stages stay in budget whatever the model does; after each
    ``detect`` ``capped`` holds how many detections the bound (or the manifest's
    ``max_detections``) dropped, 0 when none.
    Raises ModelError at construction if the model cannot be loaded or does not match the manifest.
    """

    def __init__(self, manifest: DetectorManifest, model_bytes: bytes, intra_op_threads: int = 2,
                 *, score_threshold: float | None = None, max_objects: int | None = None):
        if manifest.kind != "detector":
            raise ModelError([f"kind: expected a detector manifest, got {manifest.kind!r}"],
                             manifest.source)
        self.manifest = manifest
        self.source = manifest.model_path
        self.score_threshold = (manifest.score_threshold if score_threshold is None
                                else float(score_threshold))
        if not 0.0 < self.score_threshold <= 1.0:
            raise ModelError([f"score_threshold: expected a number in (0, 1], got "
                              f"{score_threshold!r}"], manifest.source)
        if max_objects is not None and (isinstance(max_objects, bool)
                                        or not isinstance(max_objects, int) or max_objects < 1):
            raise ModelError([f"max_objects: expected an integer >= 1, got {max_objects!r}"],
                             manifest.source)
        self.max_objects = max_objects
        self.capped = 0
        self.session = make_session(model_bytes, intra_op_threads, self.source)
        self.input_dtype = check_detector_model(manifest, inputs_of(self.session),
                                                outputs_of(self.session),
                                                f"{self.source} (manifest {manifest.source})")
        self._outputs = [manifest.output.name] + (
            [manifest.height_head.output] if manifest.height_head else [])

    def detect(self, image_bgr: np.ndarray) -> list[Detection]:
        """Detections in the frame, best score first, at most ``max_detections`` and
        ``max_objects``; ``capped`` says how many more there were."""
        tensor, transform = preprocess(image_bgr, self.manifest.input, self.input_dtype)
        outputs = run_session(self.session, {self.manifest.input.name: tensor}, self._outputs,
                              self.source)
        found, self.capped = decode_counted(outputs, self.manifest, transform,
                                            self.score_threshold, self.max_objects)
        return found


def check_detector_model(manifest: DetectorManifest, inputs: list[TensorInfo],
                         outputs: list[TensorInfo], source: str) -> type:
    """Refuse (ModelError) a model whose inputs/outputs disagree with the manifest; returns the
    numpy dtype the image input takes."""
    problems, dtype = check_model_input(inputs, manifest.input)
    out = manifest.output
    n_main: int | str | None = None
    main = find_tensor(outputs, out.name, "output.name", "output")
    if isinstance(main, str):
        problems.append(main)
    else:
        problems += check_output_type(main, "output.name")
        shape_problems, n_main = _check_main_shape(main, manifest)
        problems += shape_problems
    head = manifest.height_head
    if head is not None:
        h = find_tensor(outputs, head.output, "height_head.output", "output")
        if isinstance(h, str):
            problems.append(h)
        else:
            problems += check_output_type(h, "height_head.output")
            problems += _check_head_shape(h, head.layout, n_main)
    if problems:
        raise ModelError(problems, source)
    return dtype


def _check_main_shape(t: TensorInfo, m: DetectorManifest) -> tuple[list[str], int | str | None]:
    out, nc = m.output, len(m.classes)
    shape = t.shape
    if out.decoder == "nms":
        if len(shape) not in (2, 3) or (len(shape) == 3 and isinstance(shape[0], int)
                                         and shape[0] != 1):
            return [f"output.decoder: 'nms' expects output {out.name!r} [1, N, 6|7] or [N, 6|7]; "
                    f"the model's is {t.describe()}"], None
        k = shape[-1]
        cols = out.nms_columns
        if isinstance(k, int) and k not in (6, 7):
            return [f"output.decoder: 'nms' expects output {out.name!r} to have 6 or 7 columns "
                    f"(x1, y1, x2, y2, score, class[, batch]); the model's {t.describe()} has {k}"
                    ], None
        if cols is not None and isinstance(k, int) and len(cols) != k:
            return [f"output.nms_columns: manifest names {len(cols)} columns but model output "
                    f"{t.describe()} has {k}"], None
        return [], shape[-2]
    if len(shape) != 3 or (isinstance(shape[0], int) and shape[0] != 1):
        want = "[1, 4+nc, N]" if out.decoder == "yolov8" else "[1, N, 5+nc]"
        return [f"output.decoder: {out.decoder!r} expects output {out.name!r} {want}; the model's "
                f"is {t.describe()}"], None
    if out.decoder == "yolov8":
        c, n = shape[1], shape[2]
        if isinstance(c, int) and c != 4 + nc:
            hint = ""
            if n == 4 + nc:
                hint = " (its last dim is 4+nc: a [1, N, C] layout; is it a YOLOX-style output?)"
            elif n in (6, 7):
                hint = (f" (its last dim is {n}: one row per kept box, x1, y1, x2, y2, score, "
                        f"class; an NMS-included export, e.g. Ultralytics nms=True: use "
                        f"\"decoder\": \"nms\")")
            return [f"classes: manifest has {nc} class names, so decoder 'yolov8' expects output "
                    f"{out.name!r} [1, 4+{nc}={4 + nc}, N]; the model's {t.describe()} has "
                    f"{c} channels = 4+{c - 4}, i.e. {c - 4} classes{hint}"], n
        return [], n
    # yolox
    n, c = shape[1], shape[2]
    problems = []
    if isinstance(c, int) and c != 5 + nc:
        problems.append(f"classes: manifest has {nc} class names, so decoder 'yolox' expects "
                        f"output {out.name!r} [1, N, 5+{nc}={5 + nc}]; the model's "
                        f"{t.describe()} has {c} = 5+{c - 5}, i.e. {c - 5} classes")
    if not out.yolox_decoded:
        w, h = m.input.width, m.input.height
        bad = [s for s in out.yolox_strides if w % s or h % s]
        if bad:
            problems.append(f"output.yolox_strides: input {w}x{h} is not a multiple of stride(s) "
                            f"{bad}")
        else:
            expect = sum((w // s) * (h // s) for s in out.yolox_strides)
            if isinstance(n, int) and n != expect:
                problems.append(f"output.yolox_strides: strides {list(out.yolox_strides)} on a "
                                f"{w}x{h} input give {expect} grid cells, but model output "
                                f"{t.describe()} has N = {n}")
    return problems, n


def _check_head_shape(t: TensorInfo, layout: str, n_main: int | str | None) -> list[str]:
    want = "[1, 2, N]" if layout == "channels_first" else "[1, N, 2]"
    shape = t.shape
    if len(shape) != 3 or (isinstance(shape[0], int) and shape[0] != 1):
        return [f"height_head.layout: {layout!r} expects {want}; the model's height output is "
                f"{t.describe()}"]
    c, n = (shape[1], shape[2]) if layout == "channels_first" else (shape[2], shape[1])
    problems = []
    if isinstance(c, int) and c != 2:
        problems.append(f"height_head.layout: {layout!r} expects {want} (height, uncertainty); "
                        f"the model's height output {t.describe()} has {c} there")
    if isinstance(n, int) and isinstance(n_main, int) and n != n_main:
        problems.append(f"height_head.output: the model's height output {t.describe()} has N = "
                        f"{n} but the detections output has N = {n_main}")
    return problems


def decode(outputs: Mapping[str, np.ndarray], manifest: DetectorManifest,
           transform: ImageTransform, score_threshold: float | None = None,
           max_objects: int | None = None) -> list[Detection]:
    """Raw model outputs -> detections in frame pixels: decode per ``output.decoder``, threshold,
    map back through the letterbox, clip to the frame, drop degenerate boxes and "ignore" classes,
    class-wise NMS (not for decoder "nms"), then class-agnostic NMS where the manifest gives
    ``agnostic_nms_iou``, best score first, at most ``max_detections`` and ``max_objects``."""
    return decode_counted(outputs, manifest, transform, score_threshold, max_objects)[0]


def decode_counted(outputs: Mapping[str, np.ndarray], manifest: DetectorManifest,
                   transform: ImageTransform, score_threshold: float | None = None,
                   max_objects: int | None = None) -> tuple[list[Detection], int]:
    """``decode``, and how many detections past NMS the bound (``max_detections``, then
    ``max_objects``) dropped."""
    thr = manifest.score_threshold if score_threshold is None else score_threshold
    source = manifest.model_path
    out = manifest.output
    nc = len(manifest.classes)
    if out.name not in outputs:
        raise ModelError([f"output.name: no output {out.name!r} among {sorted(outputs)}"], source)
    raw = np.asarray(outputs[out.name], dtype=np.float32)
    boxes, scores, class_ids, index = _candidates(raw, manifest, nc, thr, source)  # input px
    n_rows = raw.shape[-2] if out.decoder in ("nms", "yolox") else raw.shape[-1]

    heights = None
    if manifest.height_head is not None:
        heights = _height_values(outputs, manifest, n_rows, source)

    keep = np.isfinite(boxes).all(axis=1) & (class_ids >= 0) & (class_ids < nc)
    if not keep.any():
        return [], 0
    boxes, scores, class_ids, index = boxes[keep], scores[keep], class_ids[keep], index[keep]
    hazards = np.array([c.hazard for c in manifest.classes])
    wanted = hazards[class_ids] != "ignore"
    boxes, scores = boxes[wanted], scores[wanted]
    class_ids, index = class_ids[wanted], index[wanted]
    if len(scores) > MAX_CANDIDATES:
        top = np.argsort(-scores, kind="stable")[:MAX_CANDIDATES]
        boxes, scores, class_ids, index = boxes[top], scores[top], class_ids[top], index[top]

    b = transform.boxes_to_image(boxes)
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0.0, transform.image_width)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0.0, transform.image_height)
    ok = ((b[:, 2] - b[:, 0]) >= MIN_BOX_PX) & ((b[:, 3] - b[:, 1]) >= MIN_BOX_PX)
    b, scores, class_ids, index = b[ok], scores[ok], class_ids[ok], index[ok]
    if len(scores) == 0:
        return [], 0

    if out.decoder == "nms":
        order = np.argsort(-scores, kind="stable")
    else:
        xywh = np.column_stack([b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]])
        kept = cv2.dnn.NMSBoxesBatched(xywh, scores.astype(np.float32),
                                       class_ids.astype(np.int32), 0.0,   # thresholded above
                                       float(manifest.nms_iou))
        kept = np.asarray(kept, dtype=np.int64).reshape(-1)
        order = kept[np.argsort(-scores[kept], kind="stable")]
    if manifest.agnostic_nms_iou is not None and len(order) > 1:
        sub = b[order]
        xywh = np.column_stack([sub[:, 0], sub[:, 1], sub[:, 2] - sub[:, 0], sub[:, 3] - sub[:, 1]])
        again = np.asarray(cv2.dnn.NMSBoxes(xywh, scores[order].astype(np.float32), 0.0,
                                            float(manifest.agnostic_nms_iou)), np.int64).reshape(-1)
        order = order[np.sort(again)]
    limit = manifest.max_detections if max_objects is None else min(manifest.max_detections,
                                                                    max_objects)
    dropped = max(0, len(order) - limit)
    order = order[:limit]                # order is best score first: the cap keeps the best

    result = []
    for i in order:
        cls = manifest.classes[int(class_ids[i])]
        h_m = h_ls = None
        if heights is not None:
            hv, sv = heights[index[i]]
            h_m = float(hv) if np.isfinite(hv) else None
            h_ls = float(sv) if np.isfinite(sv) and h_m is not None else None
        x1, y1, x2, y2 = (float(v) for v in b[i])
        result.append(Detection((x1, y1, x2, y2), float(scores[i]), int(class_ids[i]), cls.name,
                                cls.hazard, h_m, h_ls))
    return result, dropped


def _candidates(raw: np.ndarray, m: DetectorManifest, nc: int, thr: float, source: str
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(boxes xyxy in model-input pixels, scores, class ids, row index) of the output rows
    scoring at least ``thr``."""
    out = m.output
    name = out.name
    if out.decoder == "nms":
        rows = raw[0] if raw.ndim == 3 and raw.shape[0] == 1 else raw
        if rows.ndim != 2 or rows.shape[1] not in (6, 7):
            raise ModelError([f"output.decoder: 'nms' expects output {name!r} [1, N, 6|7]; got "
                              f"shape {list(raw.shape)}"], source)
        cols = out.nms_columns or (NMS_COLUMNS_6 if rows.shape[1] == 6 else NMS_COLUMNS_7)
        if len(cols) != rows.shape[1]:
            raise ModelError([f"output.nms_columns: manifest names {len(cols)} columns but output "
                              f"{name!r} has {rows.shape[1]}"], source)
        col = {c: i for i, c in enumerate(cols)}
        boxes = rows[:, [col["x1"], col["y1"], col["x2"], col["y2"]]].astype(np.float64)
        scores = rows[:, col["score"]].astype(np.float64)
        cls_f = rows[:, col["class"]]
        class_ids = np.full(len(rows), -1, dtype=np.int64)
        valid = np.isfinite(cls_f) & (cls_f > -0.5) & (cls_f < nc - 0.5)
        class_ids[valid] = np.rint(cls_f[valid])
        if "batch" in col:
            scores = np.where(rows[:, col["batch"]] == 0, scores, -np.inf)
        index = _passing(scores, thr)
        return boxes[index], scores[index], class_ids[index], index

    if raw.ndim != 3 or raw.shape[0] != 1:
        raise ModelError([f"output.decoder: {out.decoder!r} expects output {name!r} with batch 1; "
                          f"got shape {list(raw.shape)}"], source)
    if out.decoder == "yolov8":
        if raw.shape[1] != 4 + nc:
            hint = ""
            if raw.shape[2] in (6, 7):
                hint = (f" (its last dim is {raw.shape[2]}: one row per kept box; an "
                        f"NMS-included export, e.g. Ultralytics nms=True: use \"decoder\": \"nms\")")
            raise ModelError([f"classes: manifest has {nc} class names, so output {name!r} should "
                              f"be [1, {4 + nc}, N]; got {list(raw.shape)}{hint}"], source)
        cls_scores = raw[0, 4:]                          # (nc, N), contiguous: reduce over axis 0
        scores = cls_scores.max(axis=0) if raw.shape[2] else np.zeros(0, np.float32)
        index = _passing(scores, thr)
        class_ids = np.argmax(cls_scores[:, index], axis=0)
        cxcywh = raw[0, :4][:, index].T.astype(np.float64)
    else:
        if raw.shape[2] != 5 + nc:
            raise ModelError([f"classes: manifest has {nc} class names, so output {name!r} should "
                              f"be [1, N, {5 + nc}]; got {list(raw.shape)}"], source)
        a = raw[0]                                       # (N, 5+nc)
        best = a[:, 5:].max(axis=1) if len(a) else np.zeros(0, np.float32)
        scores = best * a[:, 4]
        index = _passing(scores, thr)
        class_ids = np.argmax(a[index, 5:], axis=1)
        cxcywh = a[index, :4].astype(np.float64)
        if not out.yolox_decoded:
            cxcywh = _yolox_grid_decode(cxcywh, index, len(a), m, name, source)
    half = cxcywh[:, 2:4] / 2
    boxes = np.column_stack([cxcywh[:, :2] - half, cxcywh[:, :2] + half])
    return boxes, scores[index].astype(np.float64), class_ids.astype(np.int64), index


def _passing(scores: np.ndarray, thr: float) -> np.ndarray:
    """Indices of finite scores >= thr (NaN compares false)."""
    with np.errstate(invalid="ignore"):
        return np.flatnonzero((scores >= thr) & np.isfinite(scores))


def _yolox_grid_decode(p: np.ndarray, index: np.ndarray, n: int, m: DetectorManifest, name: str,
                       source: str) -> np.ndarray:
    """YOLOX raw head -> cx, cy, w, h in input pixels: (p + grid) * stride, exp(p) * stride."""
    grids, strides = [], []
    for s in m.output.yolox_strides:
        gh, gw = m.input.height // s, m.input.width // s
        yv, xv = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
        grids.append(np.stack([xv, yv], axis=-1).reshape(-1, 2))
        strides.append(np.full((gh * gw, 1), s, dtype=np.float64))
    grid = np.concatenate(grids).astype(np.float64)
    stride = np.concatenate(strides)
    if len(grid) != n:
        raise ModelError([f"output.yolox_strides: strides {list(m.output.yolox_strides)} give "
                          f"{len(grid)} grid cells but output {name!r} has N = {n}"], source)
    grid, stride = grid[index], stride[index]
    with np.errstate(over="ignore", invalid="ignore"):
        xy = (p[:, :2] + grid) * stride
        wh = np.exp(np.clip(p[:, 2:4], -50.0, 50.0)) * stride
    return np.column_stack([xy, wh])


def _height_values(outputs: Mapping[str, np.ndarray], m: DetectorManifest, n_rows: int,
                   source: str) -> np.ndarray:
    """(n_rows, 2): height in metres and ln sigma (metres), row-aligned with the detections."""
    head = m.height_head
    assert head is not None
    if head.output not in outputs:
        raise ModelError([f"height_head.output: no output {head.output!r} among "
                          f"{sorted(outputs)}"], source)
    raw = np.asarray(outputs[head.output], dtype=np.float64)
    if raw.ndim != 3 or raw.shape[0] != 1:
        raise ModelError([f"height_head.layout: expected a 3-dim output {head.output!r}, got "
                          f"shape {list(raw.shape)}"], source)
    hv = raw[0].T if head.layout == "channels_first" else raw[0]
    if hv.shape != (n_rows, 2):
        raise ModelError([f"height_head.output: {head.layout!r} output {head.output!r} of shape "
                          f"{list(raw.shape)} does not give 2 values for each of the {n_rows} "
                          f"rows of output {m.output.name!r}"], source)
    hv = hv.copy()
    if head.uncertainty == "log_variance":
        hv[:, 1] = hv[:, 1] / 2.0                     # ln sigma = ln(sigma^2) / 2
    return hv
