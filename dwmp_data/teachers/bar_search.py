"""Search over the bar residual's actions with the simulator as the model (issue 12).

The PPO residual (:mod:`bar_residual`) crosses a bar cleanly in about half the scenes: its mean
action is close to a crossing, not at one, and what follows the bar (a slit, a ceiling) it meets at
speed. The privileged teacher also knows the world exactly, so near a bar it can *try*: every
``replan`` control steps it puts a planning copy of the world in the state the observation
describes (:meth:`G1ObstacleEnv.restore`), simulates ``candidates`` futures of up to ``horizon``
steps (the rest of the plan it is carrying out, the residual's mean, then the mean plus Gaussian
noise of the residual's training spread, white or held for ``hold`` steps) through the bar and
``tail`` metres past the residual's hand-back, and carries out the first ``replan`` steps of the
best: the first that gets past the bar's hand-back without an obstacle contact or a fall, else the
best scored (a fall costs most, then a contact, the less the later it comes; progress counts).
The planning copy is restored from the simulator's exact state (``Observation.sim``), so a clean
future is what will happen: while the world stays on it bit for bit (``follow``), it is carried out
to its end without searching again; where the world leaves it (another policy acting, as in DAgger
labelling, or exploration noise), the search runs every ``replan`` steps. A future stops at its first
contact (``cut``): it is no longer a clean crossing, and its score is bounded; only if no future is
clean are the cut ones finished, best bound first, while a bound can still beat the best score.
Sampling-based model-predictive control over the residual's own exploration, as its training
rollouts explored; it acts from any state (a DAgger label included).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from dwmp_data.settings import check_settings, setting
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv, Observation
from dwmp_data.sim.scenes import Component, SceneRecord
from dwmp_data.spec import PRIVILEGED
from dwmp_data.teachers import bar_residual as br


@dataclass(frozen=True)
class BarSearchConfig:
    candidates: int = setting(
        16,
        "futures simulated per search at most (the first: the rest of the plan being carried out, or the residual's mean).",
        min=1,
    )
    #: 450 (was 300): a future then reaches the slit after mceilbar's ceiling, which is where the
    #: searching teacher failed (40 scenes a split, with the planner's slit centring at 0.1 m: clean
    #: 0.95 / 0.95 against 0.88 / 0.95 at 300, for ~1.4x the time; benchmarks/RESULTS.md).
    horizon: int = setting(450, "control steps a future is simulated for at most.", min=1)
    replan: int = setting(20, "control steps of the chosen future carried out before the next search.", min=1)
    sigma: float = setting(0.25, "std of the noise on the residual's action in the other futures (its training noise).", min=0)
    tail: float = setting(
        3.5, "m past the residual's hand-back a future is simulated to (what follows the bar counts: a ceiling, a slit).", min=0
    )
    seed: int = setting(0, "seeds the futures' noise (with the episode's seed).", min=0)
    hold: int = setting(
        1, "control steps each noise sample is held for (1: white noise; the horizon: one offset a future).", min=1
    )
    keep: bool = setting(True, "try the rest of the plan being carried out first, then the residual's mean (MPC warm start).")
    follow: bool = setting(
        True, "carry a clean future out to its end while the world stays on it exactly (else search every `replan` steps)."
    )
    cut: bool = setting(
        True, "stop a future at its first contact; finish one only if no future is clean and its bound can win (the same choice)."
    )

    def __post_init__(self):
        check_settings(self)


#: A future's score: a fall costs most, then a contact (less the later it comes), then progress counts.
FALL_COST, CONTACT_COST, LATE_CONTACT, PROGRESS = 100.0, 50.0, 0.1, 2.0


class _Replay:
    """The planning teacher's stand-in for a search: one future's noise, step by step."""

    def __init__(self, noise: np.ndarray, k: int = 0):
        self.noise, self.k = noise, k

    def offset(self, obs, teacher, bar) -> np.ndarray:
        self.k += 1
        return self.noise[self.k - 1]

    def drop(self) -> None:
        pass  # the future ends where it ends


@dataclass
class _Future:
    """One future in the planning world: its noise, and where it goes on from (the start, or where
    it was cut: the planning world's observation, the planning teacher's controller state, steps
    simulated and noise used so far) with what it has met."""

    noise: np.ndarray
    obs: Observation
    controller: dict
    k: int = 0
    used: int = 0
    first_contact: int | None = None
    states: list = dataclasses.field(default_factory=list)
    priv: list = dataclasses.field(default_factory=list)


class BarSearch:
    """Near a bar, the noise to add to the residual's action this step (see the module docstring)."""

    def __init__(self, teacher_cfg, cfg: BarSearchConfig = BarSearchConfig()):
        from dwmp_data.teachers.teacher import PrivilegedTeacher

        self.cfg = cfg
        env_cfg = EnvConfig(render_depth=False, contact_terminates=False, walking_policy=teacher_cfg.walking_policy)
        self.world = G1ObstacleEnv(env_cfg)
        self.model = PrivilegedTeacher(dataclasses.replace(teacher_cfg, bar_search=None))
        self.searches = 0
        self.futures = 0
        self.followed = 0  # steps carried out past `replan` on a clean future the world stayed on
        self.cut = 0  # futures stopped at their first contact (branch and bound)
        self.simulated = 0  # control steps simulated in futures
        self.plan: np.ndarray | None = None

    def reset(self, scene: SceneRecord, seed: int) -> None:
        self.world.reset(scene, seed)
        self.model.reset(scene, seed)
        self.rng = np.random.default_rng([seed, self.cfg.seed, 6007])
        self.plan, self.used, self.bar, self.track = None, 0, None, None

    def drop(self) -> None:
        """Out of every bar's zone: the next zone starts with a fresh search."""
        self.plan = None

    def offset(self, obs: Observation, teacher, bar: Component) -> np.ndarray:
        """The noise on the residual's action for this step; ``teacher`` (the one acting, its
        controller state is copied into the futures) is at ``obs``, in ``bar``'s zone."""
        due = self.plan is None or self.used >= min(self.cfg.replan, len(self.plan)) or bar is not self.bar
        if due and self.plan is not None and bar is self.bar and self._on_track(obs):
            due, self.followed = False, self.followed + 1
        if due:
            rest = self.plan[self.used :] if self.plan is not None and bar is self.bar and self.cfg.keep else None
            (self.plan, self.track), self.used, self.bar = self._search(obs, teacher, bar, rest), 0, bar
        e = self.plan[self.used]
        self.used += 1
        return e

    def _on_track(self, obs: Observation) -> bool:
        """Whether the world is exactly where the clean future being carried out said it would be."""
        k = self.used - 1  # the future's observation after the plan's last step carried out
        if not self.cfg.follow or self.track is None or not 0 <= k < len(self.track[0]) - 1:
            return False
        return np.array_equal(obs.state, self.track[0][k]) and np.array_equal(obs.privileged, self.track[1][k])

    def _search(self, obs: Observation, teacher, bar: Component, rest: np.ndarray | None = None):
        """(noise, track) of the future to carry out; track: its observations' (states, privileged) if it
        is clean, else None. ``rest``: what is left of the plan being carried out, tried first (it was
        clean from a state close to this one), then the residual's mean."""
        c = self.cfg
        state = teacher.controller_state()
        firsts = [np.zeros((c.horizon, br.ACTION.size))]
        if rest is not None and len(rest):
            firsts.insert(0, np.concatenate([rest, firsts[0][len(rest) :]]))
        self.searches += 1
        best, bounded = None, []  # best: (score, noise) of the futures simulated to their end
        for k in range(c.candidates):
            noise = firsts[k] if k < len(firsts) else self._noise()
            score, clean, track, future = self._simulate(obs, state, noise, bar, c.cut)
            self.futures += 1
            if clean:
                return noise, track  # the first clean crossing: the least change from the plan and the residual
            if future is not None:
                bounded.append((score, k, future))
            elif best is None or score > best[0]:
                best = (score, noise)
        # none clean: the best scored. A future cut at its first contact scores at most its bound; go on
        # with the cut ones, best bound first, while a bound can still beat the best (branch and bound)
        for bound, _, future in sorted(bounded, key=lambda b: (-b[0], b[1])):
            if best is not None and bound <= best[0]:
                break
            score = self._finish(future, bar)
            if best is None or score > best[0]:
                best = (score, future.noise)
        return best[1], None

    def _noise(self) -> np.ndarray:
        c = self.cfg
        held = self.rng.normal(0.0, c.sigma, (-(-c.horizon // c.hold), br.ACTION.size))
        return np.repeat(held, c.hold, axis=0)[: c.horizon]

    def _simulate(self, obs: Observation, state: dict, noise: np.ndarray, bar: Component, cut: bool = False):
        """(score, clean, (states, privileged) after each step, future) of one future: the residual's
        mean plus ``noise`` while a bar is near, from ``obs`` and the acting teacher's controller
        ``state``. ``cut``: stop at the first contact (no longer a clean crossing) and give, as its
        score, the most it could still score; ``future`` is then where to go on from
        (:meth:`_finish`), else None."""
        return self._run(_Future(noise, obs, state), bar, cut)

    def _finish(self, future: _Future, bar: Component) -> float:
        """The score of a future cut at its first contact, simulated on from there to its end."""
        return self._run(future, bar, False)[0]

    def _run(self, f: _Future, bar: Component, cut: bool):
        w, m = self.world, self.model
        sim = w.restore(f.obs)
        m.load_controller_state(f.controller)
        m.search = replay = _Replay(f.noise, f.used)
        fell, s = False, br.bar_frame(bar, PRIVILEGED.get(f.obs.privileged, "base_pos_w"))[0]
        end, arrived, n = m.cfg.residual.after + self.cfg.tail, False, len(f.noise)
        try:
            for k in range(f.k, n):
                sim, _, _, _, info = w.step(m.act(sim), m.gait_phase)
                self.simulated += 1
                f.states.append(sim.state)
                f.priv.append(sim.privileged)
                if info.contact and f.first_contact is None:
                    f.first_contact = k
                    if cut:  # at most: no fall and one step past the end, the contact's cost fixed
                        self.cut += 1
                        f.obs, f.controller, f.k, f.used = sim, m.controller_state(), k + 1, replay.k
                        bound = PROGRESS * (end + 0.05) - CONTACT_COST - LATE_CONTACT * (n - k)
                        return bound, False, (f.states, f.priv), f
                if info.outcome == "fall":
                    fell = True
                    break
                s = br.bar_frame(bar, PRIVILEGED.get(sim.privileged, "base_pos_w"))[0]
                arrived = info.outcome == "success"
                if arrived or s > end:
                    break
        finally:
            m.search = None
        score = PROGRESS * s
        if fell:
            score -= FALL_COST
        if f.first_contact is not None:
            score -= CONTACT_COST + LATE_CONTACT * (n - f.first_contact)
        # clean only once across: a future that stalls before the bar touches nothing either
        crossed = arrived or s > m.cfg.residual.after
        return score, f.first_contact is None and not fell and crossed, (f.states, f.priv), None
