"""The fused encode step exported to ONNX computes what the torch model computes, step after step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dwmp_models.config import WorldModelConfig
from dwmp_models.export import example_inputs, export_step_onnx, onnx_session
from dwmp_models.factory import build_world_model


@pytest.mark.parametrize(
    "kind,depth_shape", [("dwmp", (64, 64)), ("dreamer", (64, 64)), ("dreamer", (32, 32)), ("vae", (32, 32))]
)
def test_onnx_step_matches_torch_over_several_steps(kind, depth_shape, tmp_path):
    torch.manual_seed(0)
    model = build_world_model(WorldModelConfig(kind=kind, latent_dim=4, depth_shape=depth_shape)).eval()
    names = export_step_onnx(model, tmp_path / "step.onnx")
    sess = onnx_session(tmp_path / "step.onnx")
    assert tuple(sess.get_inputs()[names.index("depth")].shape[1:]) == depth_shape  # the model's own depth size
    ins = example_inputs(model)
    state_keys = list(model.initial_state(1))
    assert set(names) == {"prop", "depth", *(["prev_action"] if kind == "dreamer" else []), *state_keys}
    state = model.initial_state(1)
    onnx_state = {k: v.numpy() for k, v in state.items()}
    for _t in range(3):
        obs = {
            "prop": torch.randn(1, ins["prop"].shape[1]),
            "depth": torch.rand(1, *ins["depth"].shape[1:]),
            "prev_action": torch.randn(1, ins["prev_action"].shape[1]),
        }
        with torch.no_grad():
            x, state = model.encode_step(state, obs["prop"], obs["depth"], obs["prev_action"])
        feed = {n: (obs[n].numpy() if n in obs else onnx_state[n]) for n in names}
        out = sess.run(None, feed)
        np.testing.assert_allclose(out[0], x.numpy(), atol=1e-5, rtol=1e-4)
        onnx_state = dict(zip(state_keys, out[1:]))
        for k in state_keys:
            np.testing.assert_allclose(onnx_state[k], state[k].numpy(), atol=1e-5, rtol=1e-4)
