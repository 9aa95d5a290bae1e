"""Run a policy through episodes and summarise outcomes (``dwmp eval``)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from dwmp_data.policy import Policy
from dwmp_data.sim.contacts import ContactEvent, contact_breakdown, events_from_json
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import SceneRecord, make_scene


def is_clean_success(outcome: str | None, contact_steps: int | None) -> bool:
    """Reached the target without touching an obstacle: success as the paper counts it (its Phase 1
    resets an episode at the first collision)."""
    return outcome == "success" and contact_steps == 0


@dataclass(frozen=True)
class EpisodeResult:
    family: str
    split: str
    seed: int
    outcome: str  # one of OUTCOMES
    steps: int
    contact_steps: int
    episode_return: float
    exploration: int | None
    contacts: tuple[ContactEvent, ...] = ()  # which robot body touched which obstacle, when

    @property
    def touched(self) -> bool:
        return self.contact_steps > 0

    @property
    def clean_success(self) -> bool:
        return is_clean_success(self.outcome, self.contact_steps)

    @classmethod
    def of(cls, meta) -> EpisodeResult:
        """The result recorded in an episode's :class:`~dwmp_data.episodes.EpisodeMeta`."""
        level = None if meta.exploration < 0 else meta.exploration
        return cls(
            meta.family,
            meta.split,
            meta.seed,
            meta.outcome,
            meta.length,
            meta.contact_steps,
            meta.episode_return,
            level,
            events_from_json(meta.contacts),
        )


def run_episode(env: G1ObstacleEnv, policy: Policy, scene: SceneRecord, seed: int, on_step=None) -> EpisodeResult:
    obs = env.reset(scene, seed=seed)
    policy.reset(scene, seed)
    total = 0.0
    while True:
        action = policy.act(obs)
        nxt, reward, terminated, truncated, info = env.step(action, policy.gait_phase)
        total += reward
        if on_step is not None:
            on_step(obs, action, reward, info)
        obs = nxt
        if terminated or truncated:
            break
    return EpisodeResult(
        scene.family,
        scene.split,
        scene.seed,
        info.outcome,
        env.step_count,
        info.contact_steps,
        float(total),
        getattr(policy, "exploration", None),
        env.contact_events(),
    )


def episode_seeds(base_seed: int, episodes: int) -> list[int]:
    return [base_seed + i for i in range(episodes)]


def summarise(results: list[EpisodeResult]) -> dict:
    """Rates per family: clean success (no obstacle touch, the paper's), success with contacts
    allowed, contact (any obstacle touch), fall, timeout, plus mean length."""
    out = {}
    for fam in dict.fromkeys(r.family for r in results):
        rs = [r for r in results if r.family == fam]
        n = len(rs)
        counts = Counter(r.outcome for r in rs)
        out[fam] = {
            "episodes": n,
            "success": counts["success"] / n,
            "contact": sum(r.touched for r in rs) / n,
            "fall": counts["fall"] / n,
            "timeout": counts["timeout"] / n,
            "contact_terminated": counts["contact"] / n,
            "clean_success": sum(r.clean_success for r in rs) / n,
            "mean_steps": float(np.mean([r.steps for r in rs])),
        }
    return out


def contact_summary(results: list[EpisodeResult]) -> dict[str, list[dict]]:
    """Per family, which robot bodies touched which obstacles in how many episodes
    (:func:`~dwmp_data.sim.contacts.contact_breakdown`); families without contact map to []."""
    families = dict.fromkeys(r.family for r in results)
    return {f: contact_breakdown(r.contacts for r in results if r.family == f) for f in families}


def evaluate(
    policy: Policy,
    families: list[str],
    split: str,
    episodes: int,
    seed: int,
    difficulty: float = 0.0,
    env_cfg: EnvConfig = EnvConfig(),
    progress=None,
) -> list[EpisodeResult]:
    env = G1ObstacleEnv(env_cfg, seed=seed)
    results = []
    for fam in families:
        for s in episode_seeds(seed, episodes):
            results.append(run_episode(env, policy, make_scene(fam, split, s, difficulty), s))
            if progress is not None:
                progress(results[-1])
    return results
