"""The fused encode step exported to ONNX computes what the torch model computes, step after step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dwmp_models.export import example_inputs, export_step_onnx, onnx_session
from dwmp_models.world_model import WorldModelConfig, build_world_model


@pytest.mark.parametrize("kind", ["dwmp", "dreamer"])
def test_onnx_step_matches_torch_over_several_steps(kind, tmp_path):
    torch.manual_seed(0)
    model = build_world_model(WorldModelConfig(kind=kind, latent_dim=4)).eval()
    names = export_step_onnx(model, tmp_path / "step.onnx")
    sess = onnx_session(tmp_path / "step.onnx")
    ins = example_inputs(model)
    state_keys = list(model.initial_state(1))
    state = model.initial_state(1)
    onnx_state = {k: v.numpy() for k, v in state.items()}
    for t in range(3):
        obs = {"prop": torch.randn(1, ins["prop"].shape[1]), "depth": torch.rand(1, *ins["depth"].shape[1:]),
               "prev_action": torch.randn(1, ins["prev_action"].shape[1])}  # fmt: skip
        with torch.no_grad():
            x, state = model.encode_step(state, obs["prop"], obs["depth"], obs["prev_action"])
        feed = {n: (obs[n].numpy() if n in obs else onnx_state[n]) for n in names}
        out = sess.run(None, feed)
        np.testing.assert_allclose(out[0], x.numpy(), atol=1e-5, rtol=1e-4)
        onnx_state = dict(zip(state_keys, out[1:]))
        for k in state_keys:
            np.testing.assert_allclose(onnx_state[k], state[k].numpy(), atol=1e-5, rtol=1e-4)


def test_vae_has_no_step_to_export(tmp_path):
    with pytest.raises(ValueError, match="no recurrent step"):
        export_step_onnx(build_world_model(WorldModelConfig(kind="vae")), tmp_path / "x.onnx")
