"""The G1 obstacle world: model building, scenes, depth camera and the environment step."""
