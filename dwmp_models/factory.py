"""Build a world model from its config: the one place that knows every model class."""

from __future__ import annotations

from dwmp_models.baselines import DreamerRSSM, FrameVAE
from dwmp_models.config import WorldModelConfig
from dwmp_models.dual import DualWorldModel

MODELS = {"dwmp": DualWorldModel, "dreamer": DreamerRSSM, "vae": FrameVAE}


def build_world_model(cfg: WorldModelConfig):
    return MODELS[cfg.kind](cfg)
