"""A policy as an ONNX model, to act outside Python (onnxruntime, C++, the browser).

The graph is built with onnx's own helpers (``onnx.helper``): the actor is a few matrix
products, so a converter from a deep-learning framework would add a dependency for nothing.
One float32 input ``obs`` of shape (n, obs_dim), n dynamic; one output ``action`` of shape
(n, act_dim): tanh of the MLP (with a LayerNormalization node before each Relu if the actor
has the norm), scaled onto the action bounds and clipped to them, as ``Policy``
computes it. The policy's metadata rides along as the model's metadata properties.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from td3walker.errors import ARG, TD3WalkerError, install_extra
from td3walker.files import write_atomic
from td3walker.policy import LAYER_NORM_EPS, Policy

OPSET = 17


def onnx_model(policy: Policy):
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        raise TD3WalkerError(f"exporting to ONNX needs onnx: {install_extra('onnx')}") from None
    scale = (policy.action_high - policy.action_low) / 2
    offset = (policy.action_high + policy.action_low) / 2
    constants = {"scale": scale, "offset": offset, "low": policy.action_low, "high": policy.action_high}
    nodes, x = [], "obs"
    for i, layer in enumerate(policy.layers):
        constants[f"w{i}"], constants[f"b{i}"] = layer["w"], layer["b"]
        nodes += [helper.make_node("MatMul", [x, f"w{i}"], [f"h{i}_matmul"]),
                  helper.make_node("Add", [f"h{i}_matmul", f"b{i}"], [f"h{i}"])]
        x = f"h{i}"
        if i < len(policy.layers) - 1:
            if policy.layer_norm:  # no learned scale or shift: a scale of ones and a bias of zeros
                width = layer["b"].shape[0]
                constants[f"ones{i}"], constants[f"zeros{i}"] = np.ones(width), np.zeros(width)
                nodes.append(helper.make_node("LayerNormalization", [x, f"ones{i}", f"zeros{i}"], [f"h{i}_norm"],
                                              axis=-1, epsilon=LAYER_NORM_EPS))
                x = f"h{i}_norm"
            nodes.append(helper.make_node("Relu", [x], [f"h{i}_relu"]))
            x = f"h{i}_relu"
    nodes += [helper.make_node("Tanh", [x], ["squashed"]),
              helper.make_node("Mul", ["squashed", "scale"], ["scaled"]),
              helper.make_node("Add", ["scaled", "offset"], ["unclipped"]),
              helper.make_node("Max", ["unclipped", "low"], ["above_low"]),
              helper.make_node("Min", ["above_low", "high"], ["action"])]
    graph = helper.make_graph(
        nodes, "td3walker_policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["n", policy.obs_dim])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["n", policy.act_dim])],
        [numpy_helper.from_array(np.asarray(value, np.float32), name) for name, value in constants.items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="td3walker", doc_string="deterministic TD3 actor: obs -> action")
    model.ir_version = 8  # what onnxruntimes of the last years read
    helper.set_model_props(model, {key: json.dumps(value) for key, value in policy.metadata.items()})
    onnx.checker.check_model(model, full_check=True)
    return model


def export_onnx(policy: Policy, path: str | Path) -> Path:
    """Write ``policy`` as an ONNX model to ``path`` (atomically)."""
    path = Path(path)
    if path.suffix != ".onnx":
        raise TD3WalkerError(f"{ARG} must be a .onnx file, got '{path.name}'", argument="onnx")
    if not path.parent.is_dir():
        raise TD3WalkerError(f"{ARG} {path}: no folder {path.parent}", argument="onnx")
    data = onnx_model(policy).SerializeToString()
    return write_atomic(path, lambda f: f.write(data))
