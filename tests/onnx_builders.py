"""Tiny ONNX graphs for the model-runner tests, built with onnx.helper (no model files needed).

* ``constant_model``: ignores its image input and returns fixed tensors (known boxes, depth maps).
* ``channel_means_model``: returns the per-channel mean of its input, to check colour order and
  normalisation.
* ``grey_depth_model``: returns the mean over channels at every pixel, to check how a depth map
  is brought back to the frame.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 17
IR_VERSION = 8   # read by every onnxruntime >= 1.14


def _model(nodes, inputs, outputs) -> bytes:
    graph = helper.make_graph(nodes, "towerwatch_test", inputs, outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="towerwatch-tests")
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    return model.SerializeToString()


def _image_input(name: str, width: int, height: int, layout: str = "NCHW",
                 elem: int = TensorProto.FLOAT, dynamic: bool = False):
    if dynamic:
        shape: list = [1, 3, "h", "w"] if layout == "NCHW" else [1, "h", "w", 3]
    else:
        shape = [1, 3, height, width] if layout == "NCHW" else [1, height, width, 3]
    return helper.make_tensor_value_info(name, elem, shape)


def constant_model(outputs: Mapping[str, np.ndarray], *, input_name: str = "images",
                   width: int = 64, height: int = 64, layout: str = "NCHW",
                   input_type: int = TensorProto.FLOAT) -> bytes:
    """A model with one image input [1, 3, height, width] that returns ``outputs`` (float32)."""
    nodes, infos = [], []
    for name, value in outputs.items():
        arr = np.asarray(value, dtype=np.float32)
        nodes.append(helper.make_node("Constant", [], [name],
                                      value=numpy_helper.from_array(arr, name + "_value")))
        infos.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, list(arr.shape)))
    return _model(nodes, [_image_input(input_name, width, height, layout, input_type)], infos)


def channel_means_model(*, input_name: str = "images", output_name: str = "means",
                        width: int = 32, height: int = 32) -> bytes:
    """[1, 3, h, w] -> [1, 3, 1, 1]: the mean of each input channel."""
    node = helper.make_node("GlobalAveragePool", [input_name], [output_name])
    return _model([node], [_image_input(input_name, width, height)],
                  [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, [1, 3, 1, 1])])


def grey_depth_model(*, input_name: str = "image", output_name: str = "depth",
                     width: int = 32, height: int = 32, dynamic: bool = False,
                     half_resolution: bool = False) -> bytes:
    """[1, 3, h, w] -> [1, 1, h, w]: the mean over the channels at every pixel; with
    ``half_resolution`` then averaged over 2 x 2 blocks -> [1, 1, h/2, w/2]."""
    if not half_resolution:
        nodes = [helper.make_node("ReduceMean", [input_name], [output_name], axes=[1], keepdims=1)]
        out_shape: Sequence = [1, 1, "h", "w"] if dynamic else [1, 1, height, width]
    else:
        nodes = [helper.make_node("ReduceMean", [input_name], ["grey"], axes=[1], keepdims=1),
                 helper.make_node("AveragePool", ["grey"], [output_name], kernel_shape=[2, 2],
                                  strides=[2, 2])]
        out_shape = [1, 1, "h2", "w2"] if dynamic else [1, 1, height // 2, width // 2]
    return _model(nodes, [_image_input(input_name, width, height, dynamic=dynamic)],
                  [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, list(out_shape))])
