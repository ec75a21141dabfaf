"""Tiny ONNX Q-networks built with onnx.helper (no torch): q = obs_flat @ W + b."""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from edge.policy.actions import ActionTable
from edge.policy.encoder import make_encoder


def linear_q_model(path, profile, *, encoder="boundary", w=None, b=None, meta_over=None, in_shape=None,
                   n_actions=None, input_name="obs", output_name="q"):
    enc = make_encoder(encoder, profile)
    table = ActionTable.for_profile(profile)
    shape = list(in_shape or enc.shape)
    d = int(np.prod(shape))
    k = n_actions or len(table)
    rng = np.random.default_rng(0)
    w = rng.normal(0, 0.1, (d, k)).astype(np.float32) if w is None else np.asarray(w, np.float32)
    b = np.zeros(k, np.float32) if b is None else np.asarray(b, np.float32)
    nodes = [helper.make_node("Flatten", [input_name], ["flat"], axis=1),
             helper.make_node("MatMul", ["flat", "W"], ["qw"]),
             helper.make_node("Add", ["qw", "B"], [output_name])]
    graph = helper.make_graph(nodes, "q", [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["batch", *shape])],
                              [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, ["batch", k])],
                              [numpy_helper.from_array(w, "W"), numpy_helper.from_array(b, "B")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {"encoder": enc.name, "action_table": table.to_json(), "profile": profile.name}
    meta.update(meta_over or {})
    for key, v in meta.items():
        if v is not None:
            model.metadata_props.add(key=key, value=v)
    onnx.save(model, str(path))
    return path
