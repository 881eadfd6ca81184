"""What every image model runner shares: the onnxruntime session, the image-to-tensor step, and
the manifest-vs-model checks.

Every runner opens its session here, so all get the same options (the unit's 2–4 cores are shared
with capture and links) and the same error style: a model that cannot be loaded, or that does not
match its manifest, raises ModelError naming the file and both sides, never a raw onnxruntime
traceback. ``preprocess`` turns a BGR frame into the tensor the manifest's ``input`` describes and
returns the geometric transform that maps model-input pixels back to the frame.
Pure: takes the model bytes; the caller reads the file. A model whose weights sit in external
data files (torch's exporter writes ``MODEL.onnx.data`` beside large models) gets them resolved
against the model's own folder, never the working directory (under systemd that is the state
folder), so it loads wherever the unit runs.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Sequence

import cv2
import numpy as np
import onnxruntime as ort

from .schema import ConfigError

# onnxruntime element types a runner can feed or read, as numpy dtypes.
TENSOR_DTYPES = {
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(double)": np.float64,
    "tensor(uint8)": np.uint8,
}


class ModelError(ConfigError):
    """A model that cannot be loaded or run, or that does not match its manifest.

    A ConfigError, so ``towerwatch config check`` and the daemon's MODEL_FAILED fault report it
    like any other bad setting: ``models/det.json: classes: ...``.
    """


@dataclass(frozen=True)
class TensorInfo:
    """One model input or output: name, shape (int, or a text / None for a dynamic dim), type."""

    name: str
    shape: tuple[int | str | None, ...]
    type: str

    def describe(self) -> str:
        dims = ", ".join("?" if d is None else str(d) for d in self.shape)
        return f"{self.name!r} [{dims}] {self.type}"


def make_session(model_bytes: bytes, intra_op_threads: int, source: str,
                 external_data_dir: str | None = None) -> ort.InferenceSession:
    """An InferenceSession on the CPU provider: ``intra_op_threads`` (0 = onnxruntime's choice),
    one inter-op thread, sequential execution, no spin-waiting between runs, all graph
    optimisations. ``source`` (the model's path) names the model in every error.

    External data (weights in separate files) is read from ``external_data_dir``, by default the
    folder of ``source``: a model loaded from bytes otherwise resolves it against the working
    directory, and onnxruntime refuses it there."""
    if not isinstance(model_bytes, (bytes, bytearray, memoryview)):
        got = type(model_bytes).__name__
        raise ModelError([f"model: expected the ONNX file's bytes, got {got}"], source)
    if len(model_bytes) == 0:
        raise ModelError(["model: the ONNX file is empty"], source)
    if isinstance(intra_op_threads, bool) or not isinstance(intra_op_threads, int) \
            or intra_op_threads < 0:
        raise ModelError([f"intra_op_threads: expected an integer >= 0, got {intra_op_threads!r}"],
                         source)
    folder = external_data_dir if external_data_dir is not None else model_folder(source)
    so = ort.SessionOptions()
    so.intra_op_num_threads = intra_op_threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.add_session_config_entry(EXTERNAL_DATA_FOLDER_KEY, folder)
    so.log_severity_level = 3   # errors only: warnings about unused inputs etc. are not faults
    try:
        return ort.InferenceSession(bytes(model_bytes), so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own pybind classes; hide them behind one type
        text = _ort_message(exc)
        hint = ""
        if "external data" in text.lower() or "external_data" in text.lower():
            hint = (f"; the model keeps its weights in external data file(s), which must lie "
                    f"in {folder} (the model's folder) under the names the model gives")
        raise ModelError([f"model: cannot load the ONNX model ({text}){hint}"],
                         source) from None


# onnxruntime's session option for where a model loaded from bytes finds its external data
EXTERNAL_DATA_FOLDER_KEY = "session.model_external_initializers_file_folder_path"


def model_folder(source: str) -> str:
    """The absolute folder of a model path (``source`` may carry a "(manifest ...)" note)."""
    path = str(source).split(" (manifest ", 1)[0]
    return os.path.dirname(os.path.abspath(path)) or os.sep


def run_session(session: ort.InferenceSession, feeds: dict[str, np.ndarray],
                output_names: Sequence[str], source: str) -> dict[str, np.ndarray]:
    """Run and return the named outputs; an onnxruntime failure becomes a ModelError."""
    try:
        values = session.run(list(output_names), feeds)
    except Exception as exc:
        raise ModelError([f"model: inference failed ({_ort_message(exc)})"], source) from None
    return dict(zip(output_names, values))


def inputs_of(session: ort.InferenceSession) -> list[TensorInfo]:
    return [_info(a) for a in session.get_inputs()]


def outputs_of(session: ort.InferenceSession) -> list[TensorInfo]:
    return [_info(a) for a in session.get_outputs()]


def find_tensor(tensors: list[TensorInfo], name: str, key: str, what: str) -> TensorInfo | str:
    """The tensor named ``name``, or a problem text (``key: ...``) naming the manifest's value and
    every tensor the model has."""
    for t in tensors:
        if t.name == name:
            return t
    have = "; ".join(t.describe() for t in tensors) or "none"
    return (f"{key}: manifest names {what} {name!r}, but the model has no such {what}; "
            f"its {what}s: {have}")


def check_image_input(info: TensorInfo, spec: Any) -> list[str]:
    """Problems (``key: text``) where the model's image input disagrees with manifest ``input``:
    rank 4, batch 1, 3 channels, height and width; dynamic dims accept the manifest's value."""
    problems: list[str] = []
    if info.type not in ("tensor(float)", "tensor(float16)", "tensor(uint8)"):
        problems.append(f"input.name: model input {info.describe()} has type {info.type}; "
                        "supported: float, float16, uint8")
    if info.type == "tensor(uint8)" and (spec.scale != 1 or any(spec.mean) or
                                         any(s != 1 for s in spec.std)):
        problems.append(f"input.scale: model input {info.describe()} takes raw uint8 pixels, so "
                        f"scale must be 1, mean 0 and std 1 (manifest: scale {spec.scale:g}, "
                        f"mean {list(spec.mean)}, std {list(spec.std)})")
    if len(info.shape) != 4:
        problems.append(f"input.layout: manifest says {spec.layout} (4 dims) but model input "
                        f"{info.describe()} has {len(info.shape)} dims")
        return problems
    if spec.layout == "NCHW":
        n, c, h, w = info.shape
    else:
        n, h, w, c = info.shape
    if isinstance(n, int) and n != 1:
        problems.append(f"input.name: model input {info.describe()} has batch {n}; the runners "
                        "feed one image (batch 1 or dynamic)")
    if isinstance(c, int) and c != 3:
        problems.append(f"input.layout: manifest says {spec.layout}, so model input "
                        f"{info.describe()} should have 3 channels there, it has {c}")
    wrong = []
    if isinstance(h, int) and h != spec.height:
        wrong.append(f"input.height {spec.height} vs model {h}")
    if isinstance(w, int) and w != spec.width:
        wrong.append(f"input.width {spec.width} vs model {w}")
    if wrong:
        problems.append(f"input.width/height: manifest size {spec.width}x{spec.height} (w x h) but "
                        f"model input {info.describe()} ({spec.layout}) is "
                        f"{w if isinstance(w, int) else '?'}x{h if isinstance(h, int) else '?'}: "
                        + ", ".join(wrong))
    return problems


def check_model_input(inputs: list[TensorInfo], spec: Any) -> tuple[list[str], type]:
    """Problems with the model's image input against manifest ``input``, and the numpy dtype
    the input takes (float32 when it cannot be told)."""
    found = find_tensor(inputs, spec.name, "input.name", "input")
    if isinstance(found, str):
        return [found], np.float32
    return check_image_input(found, spec), TENSOR_DTYPES.get(found.type, np.float32)


def check_output_type(info: TensorInfo, key: str) -> list[str]:
    if info.type not in ("tensor(float)", "tensor(float16)", "tensor(double)"):
        return [f"{key}: model output {info.describe()} has type {info.type}; expected float"]
    return []


def _info(arg: Any) -> TensorInfo:
    shape = getattr(arg, "shape", None)
    dims = tuple(shape) if isinstance(shape, (list, tuple)) else ()
    return TensorInfo(arg.name, dims, arg.type)


def _ort_message(exc: Exception) -> str:
    text = " ".join(str(exc).split())
    if not text:
        text = type(exc).__name__
    return text if len(text) <= 300 else text[:297] + "..."


@dataclass(frozen=True)
class ImageTransform:
    """Frame pixels -> model-input pixels: ``x_in = x * scale_x + pad_x`` (likewise y).

    Coordinates are continuous (pixel i spans [i, i+1)), as cv2.resize maps them, so boxes and
    depth maps map back without a half-pixel shift.
    """

    image_width: int
    image_height: int
    input_width: int
    input_height: int
    scale_x: float
    scale_y: float
    pad_x: int
    pad_y: int

    def boxes_to_image(self, boxes: np.ndarray) -> np.ndarray:
        """(n, 4) x1, y1, x2, y2 in model-input pixels -> frame pixels (not clipped)."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4).copy()
        b[:, [0, 2]] = (b[:, [0, 2]] - self.pad_x) / self.scale_x
        b[:, [1, 3]] = (b[:, [1, 3]] - self.pad_y) / self.scale_y
        return b


def as_bgr(image: Any) -> np.ndarray:
    """A uint8 (H, W, 3) BGR view of a frame; grey (H, W) / (H, W, 1) and BGRA are converted.
    Anything else raises ValueError saying what it got."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image: expected a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"image: expected uint8 pixels, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.size else image
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"image: expected a (H, W, 3) BGR frame, got shape {image.shape}")
    return image


def preprocess(image_bgr: np.ndarray, spec: Any, dtype: Any = np.float32
               ) -> tuple[np.ndarray, ImageTransform]:
    """The model-input tensor for one frame, per manifest ``input`` (an InputSpec): resize
    (letterboxed or stretched), colour order, ``(pixel * scale - mean) / std``, layout, batch 1.
    For a uint8 ``dtype`` the raw pixels go in unnormalised."""
    img = as_bgr(image_bgr)
    h, w = img.shape[:2]
    in_w, in_h = spec.width, spec.height
    if spec.letterbox:
        r = min(in_w / w, in_h / h)
        new_w = min(in_w, max(1, int(round(w * r))))
        new_h = min(in_h, max(1, int(round(h * r))))
        if spec.pad_position == "centre":
            pad_x = int(round((in_w - new_w) / 2 - 0.1))
            pad_y = int(round((in_h - new_h) / 2 - 0.1))
        else:
            pad_x = pad_y = 0
    else:
        new_w, new_h, pad_x, pad_y = in_w, in_h, 0, 0
    resized = img if (new_w, new_h) == (w, h) else cv2.resize(
        img, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    if (new_w, new_h) != (in_w, in_h):
        pad = int(round(spec.pad_value))
        resized = cv2.copyMakeBorder(resized, pad_y, in_h - new_h - pad_y, pad_x,
                                     in_w - new_w - pad_x, cv2.BORDER_CONSTANT,
                                     value=(pad, pad, pad))
    if spec.colour == "rgb":
        resized = cv2.cvtColor(resized, cv2.COLOR_BGR2RGB)
    x = resized.transpose(2, 0, 1) if spec.layout == "NCHW" else resized   # uint8 view
    if np.dtype(dtype) == np.uint8:
        tensor = np.ascontiguousarray(x[None])
    else:
        # one fused pass from uint8 into the output (4x less memory traffic than float first)
        std = np.asarray(spec.std, dtype=np.float32)
        gain = (np.float32(spec.scale) / std).astype(np.float32)
        offset = (np.asarray(spec.mean, dtype=np.float32) / std).astype(np.float32)
        shape = (3, 1, 1) if spec.layout == "NCHW" else (1, 1, 3)
        out = np.empty((1,) + x.shape, dtype=np.float32)
        np.multiply(x, gain.reshape(shape), out=out[0])
        out[0] -= offset.reshape(shape)
        tensor = out if np.dtype(dtype) == np.float32 else out.astype(dtype)
    transform = ImageTransform(w, h, in_w, in_h, new_w / w, new_h / h, pad_x, pad_y)
    return tensor, transform
