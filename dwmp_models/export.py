"""The fused per-control-step encoder as ONNX, for deployment (and the inference benchmark).

One graph takes the carried recurrent state and this step's observations and returns the policy
input x_t plus the new state, so a robot runs both world models in a single onnxruntime call
(torch's per-op overhead at batch 1 is ~10x the arithmetic of these small networks).
Inputs: ``h`` (1, deter), ``s`` (1, stoch; dreamer: its categoricals' probabilities flattened,
latent_dim * classes), ``z_prev`` (1, d_k; dwmp), ``prop`` (1, P) normalised,
``depth`` (1, H, W) in [0, 1], ``prev_action`` (1, A) normalised (dreamer). Outputs: ``x``, ``h``,
``s`` (and ``z_prev`` for dwmp). The per-frame VAE carries no state: its graph takes ``prop`` and
``depth`` only (inputs a model does not use are left out of the graph; feed by the returned names).

The student's graph (:func:`export_student_onnx`) is the same step with the policy head after it:
its first output is ``joint_targets`` (1, 29), the absolute PD targets of the policy's mean.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import nn

from dwmp_data.spec import wire_signature
from dwmp_models.batch import ACTION_DIM, NORM_CLIP, PROP_DIM, Normalizer
from dwmp_models.world_model import WorldModel


class _Step(nn.Module):
    """One control step of a world model: (prop, depth, prev_action, *state) -> (x, *new state)."""

    def __init__(self, model: WorldModel):
        super().__init__()
        self.model = model
        self.state_keys = list(model.initial_state(1))

    def forward(self, prop, depth, prev_action, *state):
        x, new = self.model.encode_step(dict(zip(self.state_keys, state)), prop, depth, prev_action)
        return (x, *[new[k] for k in self.state_keys])


class _StudentStep(nn.Module):
    """One control step of the student: (prop, depth, prev_action, *state) -> (joint targets, *new state);
    the policy's mean, de-normalised inside the graph (clipped as :func:`student.to_joint_targets` does)."""

    def __init__(self, student, norm: Normalizer):
        super().__init__()
        self.student = student
        self.state_keys = list(student.representation.initial_state(1))
        self.register_buffer("a_mean", torch.as_tensor(norm.action_mean, dtype=torch.float32))
        self.register_buffer("a_std", torch.as_tensor(norm.action_std, dtype=torch.float32))

    def forward(self, prop, depth, prev_action, *state):
        x, new = self.student.representation.step(dict(zip(self.state_keys, state)), prop, depth, prev_action)
        mean, _ = self.student.policy(x)
        return (mean.clamp(-NORM_CLIP, NORM_CLIP) * self.a_std + self.a_mean, *[new[k] for k in self.state_keys])


class _RolloutEmbedding(nn.Module):
    """depth -> the representation's embedding of it (rollouts: once per camera frame)."""

    def __init__(self, student):
        super().__init__()
        self.representation = student.representation

    def forward(self, depth):
        return self.representation.embedding(depth)


class _RolloutStep(nn.Module):
    """(prop, embedding, prev_action, *state) -> (the policy's *normalised* mean, *new state):
    rollouts add their exploration noise, then clip and de-normalise, as the torch path does."""

    def __init__(self, student):
        super().__init__()
        self.student = student
        self.state_keys = list(student.representation.initial_state(1))

    def forward(self, prop, embedding, prev_action, *state):
        x, new = self.student.representation.step_embedded(dict(zip(self.state_keys, state)), prop, embedding, prev_action)
        return (self.student.policy(x)[0], *[new[k] for k in self.state_keys])


def example_inputs(model: WorldModel) -> dict[str, torch.Tensor]:
    return _inputs(model.depth_shape, model.initial_state(1))


def _inputs(depth_shape, state: dict) -> dict[str, torch.Tensor]:
    h, w = depth_shape
    ins = {"prop": torch.zeros(1, PROP_DIM), "depth": torch.zeros(1, h, w), "prev_action": torch.zeros(1, ACTION_DIM)}
    ins.update(state)
    return ins


def _export(step: nn.Module, ins: dict, out_name: str, path: Path | str, metadata: dict | None = None) -> list[str]:
    names = ["prop", "depth", "prev_action", *step.state_keys]
    _trace(step, {n: ins[n] for n in names}, [out_name, *[f"{k}_next" for k in step.state_keys]], path)
    import onnx

    graph = onnx.load(str(path))
    if metadata:
        for k, v in metadata.items():
            graph.metadata_props.add(key=k, value=v)
        onnx.save(graph, str(path))
    return [i.name for i in graph.graph.input]


def _trace(
    module: nn.Module, ins: dict[str, torch.Tensor], outs: list[str], path: Path | str, dynamic_batch: bool = False
) -> None:
    """``module(*ins.values())`` traced to ONNX at ``path``, inputs and outputs named (batch axis
    dynamic on request: traced at batch 2, so that no size-1 dimension is taken for the batch's)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if dynamic_batch:
        ins = {k: v.repeat(2, *([1] * (v.dim() - 1))) for k, v in ins.items()}
    with warnings.catch_warnings():
        # the modules' shape asserts read tensor shapes, constant for a traced graph by design
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter's notice: chosen here
        torch.onnx.export(
            module,
            tuple(ins.values()),
            str(path),
            input_names=list(ins),
            output_names=outs,
            opset_version=17,
            dynamo=False,
            dynamic_axes={n: {0: "batch"} for n in [*ins, *outs]} if dynamic_batch else None,
        )


def export_step_onnx(model: WorldModel, path: Path | str) -> list[str]:
    """Write the fused encode step of ``model`` to ``path``; returns the graph's input names."""
    model = model.eval()
    return _export(_Step(model), example_inputs(model), "x", path)


def export_student_onnx(student, norm: Normalizer, path: Path | str) -> list[str]:
    """Write the student's step (encoders + policy) to ``path``; the normaliser the robot applies to
    its inputs travels in the graph's metadata (``prop_mean``, ``prop_std``, ``action_mean``, ``action_std``
    as JSON lists). Returns the graph's input names."""
    import json

    student = student.eval()
    step = _StudentStep(student, norm)
    ins = _inputs(student.depth_shape, student.representation.initial_state(1))
    meta = {k: json.dumps(v) for k, v in norm.to_dict().items()}
    meta.update(representation=student.cfg.representation, wire=wire_signature(tuple(student.depth_shape)))
    return _export(step, ins, "joint_targets", path, meta)


def student_rollout_sessions(student, threads: int = 1):
    """(embedding session, step session): the student's step split where the image enters, as
    onnxruntime sessions over any batch of env slots. Lockstep rollouts run the image's part once
    per camera frame and the rest every step (:class:`student.StudentBatchPolicy`, ``engine="onnx"``);
    exported afresh from the current weights (~2 s), equal to torch within 1e-5."""
    import copy
    import tempfile

    if next(student.parameters()).device.type != "cpu":
        student = copy.deepcopy(student).cpu()
    student = student.eval()
    rep = student.representation
    ins = _inputs(student.depth_shape, rep.initial_state(1))  # prop, depth, prev_action, *state
    depth = ins.pop("depth")
    with torch.no_grad():
        emb = rep.embedding(depth)
    step = _RolloutStep(student)
    step_ins = {"prop": ins.pop("prop"), "embedding": emb, **ins}  # _RolloutStep's argument order
    with tempfile.TemporaryDirectory(prefix="dwmp-student-") as d:
        _trace(_RolloutEmbedding(student), {"depth": depth}, ["embedding"], Path(d) / "embedding.onnx", True)
        _trace(step, step_ins, ["mean", *[f"{k}_next" for k in step.state_keys]], Path(d) / "step.onnx", True)
        # the graphs are read into the sessions: the files may go
        return onnx_session(Path(d) / "embedding.onnx", threads), onnx_session(Path(d) / "step.onnx", threads)


def onnx_session(path: Path | str, threads: int = 1):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = so.inter_op_num_threads = threads
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
