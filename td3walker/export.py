"""A policy as an ONNX model, to act outside Python (onnxruntime, C++, the browser).

The graph is built with onnx's own helpers (``onnx.helper``): the actor is a few matrix
products, so a converter from a deep-learning framework would add a dependency for nothing.
One float32 input ``obs`` of shape (n, obs_dim), n dynamic; one output ``action`` of shape
(n, act_dim): tanh of the MLP, scaled onto the action bounds and clipped to them, as ``Policy``
computes it (an ``Ensemble``: each member's, then their mean). The policy's metadata rides along
as the model's metadata properties.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from td3walker.errors import ARG, TD3WalkerError, install_extra
from td3walker.files import write_atomic
from td3walker.policy import Ensemble, Policy

OPSET = 17


def onnx_model(policy: Policy | Ensemble):
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        raise TD3WalkerError(f"exporting to ONNX needs onnx: {install_extra('onnx')}") from None
    scale = (policy.action_high - policy.action_low) / 2
    offset = (policy.action_high + policy.action_low) / 2
    constants = {"scale": scale, "offset": offset, "low": policy.action_low, "high": policy.action_high}
    if isinstance(policy, Ensemble):  # each member's action, then their mean
        nodes = [node for k, member in enumerate(policy.members)
                 for node in actor_nodes(helper, member, f"m{k}_", constants, f"m{k}_action")]
        nodes.append(helper.make_node("Mean", [f"m{k}_action" for k in range(len(policy.members))], ["action"]))
    else:
        nodes = actor_nodes(helper, policy, "", constants, "action")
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


def actor_nodes(helper, policy: Policy, prefix: str, constants: dict, output: str) -> list:
    """The nodes from ``obs`` to ``output``, the actor's clipped action; its weights join ``constants``
    under names that start with ``prefix``."""
    nodes, x = [], "obs"
    for i, layer in enumerate(policy.layers):
        w, b, h = f"{prefix}w{i}", f"{prefix}b{i}", f"{prefix}h{i}"
        constants[w], constants[b] = layer["w"], layer["b"]
        nodes += [helper.make_node("MatMul", [x, w], [f"{h}_matmul"]), helper.make_node("Add", [f"{h}_matmul", b], [h])]
        x = h
        if i < len(policy.layers) - 1:
            nodes.append(helper.make_node("Relu", [x], [f"{h}_relu"]))
            x = f"{h}_relu"
    return nodes + [helper.make_node("Tanh", [x], [f"{prefix}squashed"]),
                    helper.make_node("Mul", [f"{prefix}squashed", "scale"], [f"{prefix}scaled"]),
                    helper.make_node("Add", [f"{prefix}scaled", "offset"], [f"{prefix}unclipped"]),
                    helper.make_node("Max", [f"{prefix}unclipped", "low"], [f"{prefix}above_low"]),
                    helper.make_node("Min", [f"{prefix}above_low", "high"], [output])]


def export_onnx(policy: Policy | Ensemble, path: str | Path) -> Path:
    """Write ``policy`` as an ONNX model to ``path`` (atomically)."""
    path = Path(path)
    if path.suffix != ".onnx":
        raise TD3WalkerError(f"{ARG} must be a .onnx file, got '{path.name}'", argument="onnx")
    if not path.parent.is_dir():
        raise TD3WalkerError(f"{ARG} {path}: no folder {path.parent}", argument="onnx")
    data = onnx_model(policy).SerializeToString()
    return write_atomic(path, lambda f: f.write(data))
