"""The one interface through which anything acts in the world: teacher, student, replayed log.

``dwmp_data`` never imports ``dwmp_models``; a trained student reaches the collector and the
evaluator by implementing this protocol.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from dwmp_data.sim.env import Observation
from dwmp_data.sim.scenes import SceneRecord


@runtime_checkable
class Policy(Protocol):
    #: A short, stable id recorded with every episode (e.g. ``teacher/fastsac``).
    policy_id: str

    def reset(self, scene: SceneRecord, seed: int) -> None:
        """Start an episode in ``scene``; ``seed`` drives any randomness of the policy."""

    def act(self, obs: Observation) -> np.ndarray:
        """29 absolute joint targets (``spec.ACTION``) for this step."""

    @property
    def gait_phase(self) -> np.ndarray | None:
        """The gait clock of the controller in the loop (left, right), or None for the env's own."""
