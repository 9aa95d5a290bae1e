"""Exploration levels that make the privileged teacher behave like a policy still in training.

The paper's Phase 1 collects data *during* teacher training: imperfect, exploratory behaviour
that widens the state distribution the world models see. A level perturbs the teacher with
Gaussian command noise, Gaussian joint-target noise and bursts of random velocity commands.
The level is drawn per episode from the episode seed and recorded with the episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dwmp_data.errors import UsageError
from dwmp_data.spec import CONTROL_HZ


@dataclass(frozen=True)
class ExplorationLevel:
    level: int
    name: str
    command_noise: float = 0.0  # std of additive noise on (vx, vy, wz)
    action_noise: float = 0.0  # std (rad) of additive noise on the 29 joint targets
    burst_rate: float = 0.0  # random-command bursts per second
    burst_s: float = 0.0  # burst duration


LEVELS = (
    ExplorationLevel(0, "expert"),
    ExplorationLevel(1, "mild", command_noise=0.05, action_noise=0.01),
    ExplorationLevel(2, "medium", command_noise=0.1, action_noise=0.02, burst_rate=0.1, burst_s=0.6),
    ExplorationLevel(3, "novice", command_noise=0.2, action_noise=0.04, burst_rate=0.25, burst_s=1.0),
)


def parse_levels(text: str) -> tuple[int, ...]:
    """``"0"``, ``"0,1,2"`` or ``"all"`` -> level numbers to draw from uniformly."""
    if text.strip() == "all":
        return tuple(lv.level for lv in LEVELS)
    try:
        levels = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        levels = ()
    if not levels or any(lv not in range(len(LEVELS)) for lv in levels):
        raise UsageError(f"exploration levels must be 'all' or a comma list of 0..{len(LEVELS) - 1}, got {text!r}")
    return levels


class Explorer:
    """Per-episode perturbation process; the same seed gives the same perturbations."""

    def __init__(self, level: ExplorationLevel, seed: int):
        self.level = level
        self.rng = np.random.default_rng([seed, 7919])
        self._burst_left = 0
        self._burst_cmd = np.zeros(3)

    def command(self, cmd: np.ndarray) -> np.ndarray:
        lv = self.level
        if lv.burst_rate and self._burst_left == 0 and self.rng.random() < lv.burst_rate / CONTROL_HZ:
            self._burst_left = int(lv.burst_s * CONTROL_HZ)
            self._burst_cmd = self.rng.uniform([-0.3, -0.5, -0.8], [0.8, 0.5, 0.8])
        if self._burst_left:
            self._burst_left -= 1
            cmd = self._burst_cmd.copy()
        if lv.command_noise:
            cmd = cmd + self.rng.normal(0.0, lv.command_noise, 3)
        return cmd

    def action(self, action: np.ndarray) -> np.ndarray:
        if not self.level.action_noise:
            return action
        return action + self.rng.normal(0.0, self.level.action_noise, action.shape)
