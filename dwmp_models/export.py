"""The fused per-control-step encoder as ONNX, for deployment (and the inference benchmark).

One graph takes the carried recurrent state and this step's observations and returns the policy
input x_t plus the new state, so a robot runs both world models in a single onnxruntime call
(torch's per-op overhead at batch 1 is ~10x the arithmetic of these small networks).
Inputs: ``h`` (1, deter), ``s`` (1, stoch), ``z_prev`` (1, d_k; dwmp), ``prop`` (1, P) normalised,
``depth`` (1, H, W) in [0, 1], ``prev_action`` (1, A) normalised (dreamer). Outputs: ``x``, ``h``,
``s`` (and ``z_prev`` for dwmp). The per-frame VAE carries no state: its graph takes ``prop`` and
``depth`` only (inputs a model does not use are left out of the graph; feed by the returned names).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from dwmp_models.batch import ACTION_DIM, PROP_DIM
from dwmp_models.world_model import WorldModel


class _Step(nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model
        self.state_keys = list(model.initial_state(1))

    def forward(self, prop, depth, prev_action, *state):
        x, new = self.model.encode_step(dict(zip(self.state_keys, state)), prop, depth, prev_action)
        return (x, *[new[k] for k in self.state_keys])


def example_inputs(model: WorldModel) -> dict[str, torch.Tensor]:
    h, w = model.depth_shape
    ins = {"prop": torch.zeros(1, PROP_DIM), "depth": torch.zeros(1, h, w), "prev_action": torch.zeros(1, ACTION_DIM)}
    ins.update(model.initial_state(1))
    return ins


def export_step_onnx(model: WorldModel, path: Path | str) -> list[str]:
    """Write the fused encode step of ``model`` to ``path``; returns the graph's input names."""
    model = model.eval()
    step = _Step(model)
    ins = example_inputs(model)
    names = ["prop", "depth", "prev_action", *step.state_keys]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        step,
        tuple(ins[n] for n in names),
        str(path),
        input_names=names,
        output_names=["x", *[f"{k}_next" for k in step.state_keys]],
        opset_version=17,
        dynamo=False,
    )
    import onnx

    return [i.name for i in onnx.load(str(path)).graph.input]


def onnx_session(path: Path | str, threads: int = 1):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = so.inter_op_num_threads = threads
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
