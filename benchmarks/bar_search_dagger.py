"""DAgger rounds distilling the bar search into the residual (issue 12; RESULTS "DAgger rounds").

The acting residual runs alone (the search acting in a BETA share of the episodes) on seen bar,
mbar and mceilbar scenes; every bar-zone step is labelled by the search around it, with held
offsets tried smallest first (the least change that crosses cleanly). ``train`` regresses the
residual's network (from INIT) on the labels of searches that found a clean future, with a
validation split by episode; ``eval`` runs the residual alone on teacher_eval's scenes. A research
script: its measurement (nothing transferable was learned) is why it is not a command.

    python benchmarks/bar_search_dagger.py collect ONNX OUT.npz SEED0 N BETA [SIGMA]
    python benchmarks/bar_search_dagger.py train INIT.onnx OUT.onnx data*.npz
    python benchmarks/bar_search_dagger.py eval ONNX FAMILY[,FAMILY] SPLIT[,SPLIT] N
"""

import dataclasses
import sys
import time

import numpy as np

from cli.policies import teacher_config_of
from dwmp_data.rollout import evaluate, run_episode, summarise
from dwmp_data.sim.env import EnvConfig, G1ObstacleEnv
from dwmp_data.sim.scenes import make_scene
from dwmp_data.teachers import bar_residual as br
from dwmp_data.teachers.bar_search import BarSearch
from dwmp_data.teachers.teacher import PrivilegedTeacher

FAMS = ("bar", "mbar", "mceilbar")


class NormSearch(BarSearch):
    """First clean future among: the rest of the plan, the mean, then held offsets smallest first."""

    def _search(self, obs, teacher, bar, rest=None):
        c = self.cfg
        state = teacher.controller_state()
        cands = [np.zeros((c.horizon, br.ACTION.size))]
        if rest is not None and len(rest):
            cands.insert(0, np.concatenate([rest, cands[0][len(rest) :]]))
        draws = [self._noise() for _ in range(c.candidates - len(cands))]
        draws.sort(key=lambda n: float(np.abs(n).sum()))
        best, self.clean = None, False
        for noise in cands + draws:
            score, clean = self._simulate(obs, state, noise, bar)
            self.futures += 1
            if best is None or score > best[0]:
                best = (score, noise)
            if clean:
                self.clean = True
                break
        self.searches += 1
        return best[1]


def collect(onnx, out, seed0, n, beta, sigma=0.25):
    cfg = teacher_config_of(f"teacher+{onnx}+search")
    cfg = dataclasses.replace(cfg, bar_search=dataclasses.replace(cfg.bar_search, hold=300, sigma=sigma))
    t = PrivilegedTeacher(cfg)
    t.search = NormSearch(cfg, cfg.bar_search)
    env = G1ObstacleEnv(EnvConfig(render_depth=False))
    rng = np.random.default_rng([seed0, 77])
    rows, last = [], {}
    pol = t.residual

    def residual(x):
        m = pol(x)
        last["x"], last["m"] = x.copy(), m
        return m

    t.residual = residual
    search_offset = t.search.offset
    expert = [False]

    def offset(obs, teacher, bar):
        d = search_offset(obs, teacher, bar)
        rows.append((last["x"], np.clip(last["m"] + d, -1, 1), last["m"], t.search.clean, expert[0]))
        return d if expert[0] else np.zeros_like(d)

    t.search.offset = offset
    X, Y, M, C, E, EP, OK, FAM = [], [], [], [], [], [], [], []
    t0 = time.time()
    for k in range(n):
        fam = FAMS[k % 3]
        seed = seed0 + k
        expert[0] = bool(rng.random() < beta)
        rows.clear()
        r = run_episode(env, t, make_scene(fam, "seen", seed), seed)
        for x, y, m, c, e in rows:
            X.append(x), Y.append(y), M.append(m), C.append(c), E.append(e), EP.append(k), OK.append(r.clean_success)
            FAM.append(k % 3)
        print(
            k,
            fam,
            "expert" if expert[0] else "student",
            r.outcome,
            r.clean_success,
            len(rows),
            f"{time.time() - t0:.0f}s",
            flush=True,
        )
    np.savez(
        out,
        X=np.array(X),
        Y=np.array(Y),
        M=np.array(M),
        C=np.array(C),
        E=np.array(E),
        EP=np.array(EP),
        OK=np.array(OK),
        FAM=np.array(FAM),
    )


def actor_of(path):
    import onnx
    import torch
    from onnx import numpy_helper
    from torch import nn

    w = {i.name: torch.tensor(numpy_helper.to_array(i).copy()) for i in onnx.load(path).graph.initializer}

    class Actor(nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("mean", w.get("obs_normalizer._mean", w.get("mean")))
            self.register_buffer("den", w.get("add", w.get("den")))
            layers = []
            for k in (0, 2, 4, 6):
                lin = nn.Linear(w[f"mlp.{k}.weight"].shape[1], w[f"mlp.{k}.weight"].shape[0])
                lin.weight.data.copy_(w[f"mlp.{k}.weight"])
                lin.bias.data.copy_(w[f"mlp.{k}.bias"])
                layers += [lin, nn.ELU()]
            self.mlp = nn.Sequential(*layers[:-1])

        def forward(self, obs):
            return self.mlp((obs - self.mean) / self.den)

    return Actor()


def train(init, out, files, steps=4000, lr=3e-4):
    import torch

    torch.manual_seed(0)
    d = [np.load(f) for f in files]
    key = np.concatenate([np.full(len(a["EP"]), i) * 100000 + a["EP"] for i, a in enumerate(d)])
    X = np.concatenate([a["X"] for a in d]).astype(np.float32)
    Y = np.concatenate([a["Y"] for a in d]).astype(np.float32)
    C = np.concatenate([a["C"] for a in d]).astype(bool)
    eps = np.unique(key)
    rng = np.random.default_rng(0)
    val_eps = set(rng.choice(eps, max(1, len(eps) // 10), replace=False).tolist())
    va = np.array([k in val_eps for k in key]) & C
    tr = ~np.array([k in val_eps for k in key]) & C
    print(f"samples {len(X)}, clean-plan {C.mean():.2f}, train {tr.sum()}, val {va.sum()} ({len(val_eps)} episodes)")
    net = actor_of(init)
    x, y = torch.tensor(X), torch.tensor(Y)
    xt, yt, xv, yv = x[tr], y[tr], x[va], y[va]
    opt = torch.optim.Adam(net.mlp.parameters(), lr)

    def val():
        with torch.no_grad():
            return float(((net(xv).clamp(-1, 1) - yv) ** 2).mean())

    print("val before", val(), flush=True)
    for s in range(steps):
        b = torch.randint(len(xt), (512,))
        loss = ((net(xt[b]).clamp(-1, 1) - yt[b]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if s % 1000 == 999:
            print(s + 1, "train", float(loss), "val", val(), flush=True)
    torch.onnx.export(net, (torch.zeros(1, br.OBS.size),), out, input_names=["obs"], output_names=["actions"], dynamo=False)
    print("wrote", out)


def eval_(onnx, fam, split, n):
    t = PrivilegedTeacher(teacher_config_of(f"teacher+{onnx}"))
    t0 = time.time()
    for f in fam.split(","):
        for sp in split.split(","):
            s = summarise(evaluate(t, [f], sp, n, 0, 0.0, EnvConfig(render_depth=False)))[f]
            print(
                f"{onnx} {f} {sp}: clean {s['clean_success']:.2f} success {s['success']:.2f} fall {s['fall']:.2f} "
                f"({time.time() - t0:.0f}s)",
                flush=True,
            )


if __name__ == "__main__":
    cmd, *a = sys.argv[1:]
    if cmd == "collect":
        collect(a[0], a[1], int(a[2]), int(a[3]), float(a[4]), *(float(v) for v in a[5:]))
    elif cmd == "train":
        train(a[0], a[1], a[2:])
    else:
        eval_(a[0], a[1], a[2], int(a[3]))
