"""D_student: the replay buffer of Algorithm 1 (line 4), the student's most recent episodes in memory.

Windows are drawn as the dataset sampler draws them (:class:`dwmp_data.sampler.WindowSampler`
with padding): an anchor frame uniformly over every stored frame, ``seq_len`` frames from it,
frames past the episode's end repeating its last one and flagged in ``is_pad``. Besides the model
inputs each window carries the teacher's label of every step (``action.teacher``) and the discounted
return from that step to the episode's end (``return``, for the reward term's critic).

The buffer holds at most ``capacity`` frames; the oldest episodes leave first. Every episode in
it is also in the run's LeRobot dataset, so ``--resume`` rebuilds it from there.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from dwmp_data.episodes import EpisodeData
from dwmp_data.features import FEATURE, MODEL_KEYS, TEACHER_ACTION_KEY

#: What a window holds: the world models' inputs and the DAgger label.
WINDOW_KEYS = (*MODEL_KEYS, TEACHER_ACTION_KEY)


class ReplayBuffer:
    def __init__(self, capacity: int, seq_len: int, seed: int = 0, gamma: float = 0.99):
        assert capacity >= 1 and seq_len >= 1 and 0.0 <= gamma <= 1.0
        self.capacity, self.seq_len, self.gamma = capacity, seq_len, gamma
        self.episodes: deque[EpisodeData] = deque()
        self.returns: deque[np.ndarray] = deque()
        self.frames = 0
        self.rng = np.random.default_rng([seed, 7919])

    def __len__(self) -> int:
        return len(self.episodes)

    def add(self, ep: EpisodeData) -> None:
        assert ep.teacher_action is not None, "student episodes carry the teacher's labels (action.teacher)"
        self.episodes.append(ep)
        self.returns.append(discounted_returns(ep.reward, self.gamma))
        self.frames += len(ep)
        while self.frames > self.capacity and len(self.episodes) > 1:
            self.frames -= len(self.episodes.popleft())
            self.returns.popleft()

    def sample(self, n: int) -> dict[str, np.ndarray]:
        """``n`` windows (n, seq_len, ...) of :data:`WINDOW_KEYS` plus ``return`` and ``is_pad`` (n, seq_len)."""
        assert self.episodes, "the replay buffer is empty"
        lengths = np.fromiter((len(e) for e in self.episodes), int, len(self.episodes))
        anchors = self.rng.integers(0, self.frames, n)
        ends = np.cumsum(lengths)
        ep_of = np.searchsorted(ends, anchors, side="right")
        starts = anchors - (ends - lengths)[ep_of]
        offsets = np.arange(self.seq_len)
        out = {k: [] for k in WINDOW_KEYS}
        pads, rets = [], []
        for e, s in zip(ep_of, starts):
            ep = self.episodes[e]
            raw = s + offsets
            pads.append(raw >= len(ep))
            idx = np.minimum(raw, len(ep) - 1)
            for k in WINDOW_KEYS:
                out[k].append(getattr(ep, FEATURE[k].field)[idx])
            rets.append(self.returns[e][idx])
        w = {k: np.stack(v) for k, v in out.items()}
        w["return"] = np.stack(rets)
        w["is_pad"] = np.stack(pads)
        return w


def discounted_returns(reward: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + gamma * G_{t+1} to the episode's end (no bootstrap: a time limit counts as an end)."""
    out = np.empty(len(reward), np.float32)
    g = 0.0
    for t in range(len(reward) - 1, -1, -1):
        g = float(reward[t]) + gamma * g
        out[t] = g
    return out
