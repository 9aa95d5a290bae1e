"""The task reward, documented in one place.

    r_t = w_progress * (d_{t-1} - d_t)          progress: metres gained toward the target
        - w_contact  * [robot touches an obstacle this step]
        + w_success  * [target reached this step]
        + w_alive                                 every step the robot is up

``d_t`` is the planar distance from the pelvis to the target. A fall ends the episode and simply
stops the alive and progress terms.
"""

from __future__ import annotations

from dataclasses import dataclass

from dwmp_data.settings import setting


@dataclass(frozen=True)
class RewardConfig:
    w_progress: float = setting(10.0, "Reward per metre gained toward the target.", min=0.0)
    w_contact: float = setting(1.0, "Penalty per step in which the robot touches an obstacle.", min=0.0)
    w_success: float = setting(10.0, "Reward on the step the target is reached.", min=0.0)
    w_alive: float = setting(0.02, "Reward per step the robot is up.", min=0.0)


def task_reward(cfg: RewardConfig, prev_dist: float, dist: float, contact: bool, success: bool) -> float:
    return cfg.w_progress * (prev_dist - dist) - cfg.w_contact * float(contact) + cfg.w_success * float(success) + cfg.w_alive
