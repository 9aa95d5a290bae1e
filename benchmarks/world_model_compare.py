"""Fig. 5 of the paper: depth reconstruction on seen vs unseen obstacle layouts, dwmp vs the
DreamerV3-style RSSM vs a per-frame VAE, trained on the same teacher data with the same budget,
over several seeds; optionally Table IV's latent sweep (``--latents``).

Trains each model with `dwmp pretrain`'s loop on the seen dataset only (``--splits seen``), once per
``--seeds`` seed, under ``OUT/<model>/seed<N>``, then evaluates every run on the seen dataset's
held-out episodes and on a dataset of unseen layouts (collected with ``--split unseen``). A run
whose checkpoint already reached ``--steps`` is reused (``train_s`` null) and one stopped part-way
(a killed benchmark) is resumed, so the whole benchmark can be re-run after a kill.

Per model and split it records every seed's metrics and their mean and *sample* standard deviation
(ddof = 1) over seeds: depth MSE (all windows, and ``depth_mse_max``, the worst episode's), open-loop
imagination vs copying the last frame, Koopman k-step errors and the proprioception baselines
(DMD, DMDc, copy-last), whichever ``evaluate`` reports. Each pair of models is compared with
Welch's two-sided t-test over seeds (difference "beyond the noise" when p < 0.05), and the paper's
ordering on unseen layouts (dwmp < dreamer < vae) is checked against it. A PNG (``--png``) shows
the bars with ±std and every seed as a dot, and open-loop error vs horizon.

``--latents 2,8,16`` also trains ``--latent-models`` (dwmp, dreamer) at each stochastic size
(``--latent-seeds``, seed 0 by default) under ``OUT/<model>-l<N>/seed<S>`` (a size equal to
``--latent-dim`` reuses the main run of that seed) and evaluates them the same way;
``benchmarks/world_model_speed.py --runs OUT`` then times those checkpoints beside their worst-episode
MSE and the paper's Table IV.

Writes OUT/compare.json and benchmarks/results/world_model_compare.json (the source of RESULTS.md's
table; pass ``--results benchmarks/results/world_model_compare_<tag>.json`` for other settings).

    .venv/bin/python benchmarks/world_model_compare.py --seen datasets/local/wm_seen \\
        --unseen datasets/local/wm_unseen --steps 600 --seeds 0,1,2 --latents 2,8,16 --out runs/compare
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import statistics
import time
from pathlib import Path

import _record

MODELS = ("dwmp", "dreamer", "vae")  # dwmp_models.config.MODEL_KINDS (not imported: it loads the project)
#: Metrics of one evaluation that are not errors to average over seeds.
NOT_STATS = frozenset({"windows", "depth_mse_max_episode"})
#: Metrics compared pairwise between models (those a pair has in common).
PAIR_KEYS = ("depth_mse", "depth_mse_max", "openloop_mse@8", "openloop_mse@16")
#: The paper's Fig. 5 claim: on unseen layouts dwmp reconstructs best, both RSSMs beat the VAE.
PAPER_ORDER = {"split": "unseen", "metric": "depth_mse", "order": ("dwmp", "dreamer", "vae")}
ALPHA = 0.05
SPLITS = ("seen", "unseen")


# ------------------------------------------------------------------ statistics (standard library)
def summarize(values: list) -> dict:
    """Mean and sample standard deviation (ddof = 1; None with fewer than two values) of the finite values."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return {
        "mean": statistics.fmean(v) if v else None,
        "std": statistics.stdev(v) if len(v) > 1 else None,
        "n": len(v),
        "values": v,
    }


def aggregate(runs: dict) -> dict:
    """``runs``: seed -> {"seen": metrics, "unseen": metrics}; -> split -> metric -> :func:`summarize`."""
    out = {}
    for split in SPLITS:
        keys = sorted(
            {k for r in runs.values() for k, v in r[split].items() if k not in NOT_STATS and isinstance(v, (int, float))}
        )
        out[split] = {k: summarize([r[split].get(k) for r in runs.values()]) for k in keys}
    return out


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz; Numerical Recipes 6.4)."""
    tiny, qab, qap, qam = 1e-300, a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 300):
        m2 = 2 * m
        for aa in (m * (b - m) * x / ((qam + m2) * (a + m2)), -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + aa / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-14:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_two_sided_p(t: float, df: float) -> float:
    """P(|T| >= |t|) for Student's t with ``df`` degrees of freedom (scipy's when it is installed)."""
    try:
        from scipy import stats

        return float(2 * stats.t.sf(abs(t), df))
    except ImportError:
        return betainc(df / 2.0, 0.5, df / (df + t * t))


def welch(a: dict, b: dict) -> dict:
    """Welch's two-sided t-test between two :func:`summarize` records: Δ = mean_a - mean_b, t, df, p,
    ``distinct`` (p < ALPHA) and ``beyond_2se`` (|Δ| > 2 sqrt(s_a²/n_a + s_b²/n_b)); p None with < 2 seeds."""
    diff = a["mean"] - b["mean"]
    out = {"diff": diff, "rel": diff / b["mean"] if b["mean"] else None, "t": None, "df": None, "p": None}
    if a["n"] < 2 or b["n"] < 2:
        return {**out, "distinct": None, "beyond_2se": None}
    va, vb = a["std"] ** 2 / a["n"], b["std"] ** 2 / b["n"]
    se = math.sqrt(va + vb)
    if se == 0.0:  # no spread at all (e.g. a baseline that does not depend on the seed)
        p = 0.0 if diff else 1.0
        return {**out, "p": p, "distinct": p < ALPHA, "beyond_2se": bool(diff)}
    df = (va + vb) ** 2 / (va**2 / (a["n"] - 1) + vb**2 / (b["n"] - 1))
    t = diff / se
    p = t_two_sided_p(t, df)
    return {**out, "t": t, "df": df, "p": p, "distinct": p < ALPHA, "beyond_2se": abs(diff) > 2 * se}


def compare_pairs(stats: dict, keys: tuple[str, ...] = PAIR_KEYS) -> list[dict]:
    """Welch's test for every pair of models (in ``stats``' order), split and metric both have."""
    out = []
    for a, b in itertools.combinations(stats, 2):
        for key in keys:
            for split in SPLITS:
                sa, sb = stats[a][split].get(key), stats[b][split].get(key)
                if sa and sb and sa["n"] and sb["n"]:
                    out.append({"a": a, "b": b, "metric": key, "split": split, **welch(sa, sb)})
    return out


def paper_order(stats: dict, pairs: list[dict], claim: dict = PAPER_ORDER) -> dict:
    """Does ``claim`` (lower is better, in order) hold in the means, and is every step of it beyond the noise?"""
    order = [m for m in claim["order"] if m in stats and claim["metric"] in stats[m][claim["split"]]]
    steps = []
    for better, worse in itertools.combinations(order, 2):
        p = next(
            (
                x
                for x in pairs
                if {x["a"], x["b"]} == {better, worse} and x["metric"] == claim["metric"] and x["split"] == claim["split"]
            ),
            None,
        )
        if p is None:
            continue
        sign = 1.0 if p["a"] == better else -1.0  # p["diff"] * sign = mean(better) - mean(worse)
        holds = p["diff"] * sign < 0
        steps.append(
            {
                "better": better,
                "worse": worse,
                "holds": holds,
                "p": p["p"],
                "beyond_noise": None if p["distinct"] is None else bool(holds and p["distinct"]),  # None: one seed
            }
        )
    means = {
        split: sorted(
            (m for m in stats if claim["metric"] in stats[m][split]), key=lambda m: stats[m][split][claim["metric"]]["mean"]
        )
        for split in SPLITS
    }
    return {
        **claim,
        "order": order,
        "steps": steps,
        "holds_in_mean": all(s["holds"] for s in steps) if len(order) > 1 else None,
        "holds_beyond_noise": None
        if len(order) < 2 or any(s["beyond_noise"] is None for s in steps)
        else all(s["beyond_noise"] for s in steps),
        "mean_order": means,
    }


def assemble(settings: dict, runs: dict, latents: dict | None = None) -> dict:
    """The results record: ``runs`` model -> seed -> {"seen": metrics, "unseen": metrics, "train_s", "run", ...}
    and ``latents`` model -> latent -> seed -> the same, with their summaries, the pairwise tests and the
    paper's ordering. (The tests build their synthetic record with it too.)"""
    seeds = sorted({seed for per in runs.values() for seed in per})
    res: dict = {
        "settings": settings,
        "seeds": seeds,
        "std": "sample standard deviation over seeds (ddof = 1)",
        "test": f"Welch's two-sided t-test over seeds, distinct when p < {ALPHA}",
        "models": {m: {"runs": per, "stats": aggregate(per)} for m, per in runs.items()},
    }
    stats = {m: x["stats"] for m, x in res["models"].items()}
    res["pairs"] = compare_pairs(stats)
    res["paper_order"] = paper_order(stats, res["pairs"])
    if latents:
        res["latents"] = {
            m: {latent: {"runs": per, "stats": aggregate(per)} for latent, per in by.items()} for m, by in latents.items()
        }
    return res


# ------------------------------------------------------------------ figure
def plot(res: dict, path: Path) -> None:
    """Fig. 5 with error bars: depth MSE and worst-episode depth MSE per model (bars: mean ± sample std over
    seeds, dots: seeds), seen and unseen; open-loop depth MSE vs horizon (mean ± std) against copy-last."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stats = {m: x["stats"] for m, x in res["models"].items()}
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    width = 0.8 / max(1, len(stats))
    colors = {m: f"C{i}" for i, m in enumerate(stats)}
    for ax, key, title in zip(axes[:2], ("depth_mse", "depth_mse_max"), ("depth MSE", "worst-episode depth MSE")):
        for i, (m, st) in enumerate(stats.items()):
            for j, split in enumerate(SPLITS):
                s = st[split].get(key)
                if not s or s["mean"] is None:
                    continue
                x = j + (i - (len(stats) - 1) / 2) * width
                ax.bar(
                    x,
                    s["mean"],
                    width * 0.9,
                    yerr=s["std"] or 0.0,
                    capsize=4,
                    color=colors[m],
                    alpha=0.75,
                    label=m if j == 0 else None,
                )
                jitter = [(k - (s["n"] - 1) / 2) * width * 0.15 for k in range(s["n"])]
                ax.scatter([x + d for d in jitter], s["values"], s=14, color="black", zorder=3)
        ax.set_xticks(range(len(SPLITS)), [f"{s} layouts" for s in SPLITS])
        ax.set_ylabel(f"{title} (far clip = 1)")
        ax.set_title(f"{title}: mean ± std over seeds, dots = seeds")
        ax.set_ylim(0, ax.get_ylim()[1] * 1.2)  # room for the legend above the bars
        ax.legend(loc="upper center", ncols=len(stats))
    ax = axes[2]
    for m, st in stats.items():
        for split, style in zip(SPLITS, ("-", "--")):
            ks = sorted(int(k.split("@")[1]) for k in st[split] if k.startswith("openloop_mse@"))
            if ks:
                mean = [st[split][f"openloop_mse@{k}"]["mean"] for k in ks]
                std = [st[split][f"openloop_mse@{k}"]["std"] or 0.0 for k in ks]
                ax.errorbar(ks, mean, yerr=std, fmt=style + "o", color=colors[m], capsize=3, ms=3, label=f"{m} {split}")
    ref = next((st for st in stats.values() if any(k.startswith("copy_last_mse@") for k in st["seen"])), None)
    if ref:
        for split, style in zip(SPLITS, ("-", "--")):
            ks = sorted(int(k.split("@")[1]) for k in ref[split] if k.startswith("copy_last_mse@"))
            ax.plot(
                ks, [ref[split][f"copy_last_mse@{k}"]["mean"] for k in ks], style, color="gray", label=f"copy last frame {split}"
            )
    ax.set_xscale("log", base=2)
    ax.set_xlabel("open-loop horizon k (steps after the context)")
    ax.set_ylabel("depth MSE k steps ahead")
    ax.set_title("open-loop imagination (solid: seen, dashed: unseen)")
    ax.legend(fontsize=7)
    a = res.get("settings", {})
    fig.suptitle(
        f"Depth reconstruction, trained on seen layouts only: {a.get('steps')} steps, batch {a.get('batch')} × "
        f"{a.get('seq_len')}, latent {a.get('latent_dim')}, seeds {', '.join(map(str, res.get('seeds', [])))}"
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------ training and evaluation
def run_dir(out: Path, kind: str, seed: int, latent: int | None = None) -> Path:
    return out / (kind if latent is None else f"{kind}-l{latent}") / f"seed{seed}"


def train_or_reuse(args, run: Path, kind: str, latent: int, seed: int, log=print) -> dict:
    """Train ``run`` (or resume it if a killed benchmark left it part-way, or reuse it if it reached
    ``--steps``); -> {"run", "train_s" (None unless trained here from scratch), "resumed_from"}."""
    from dwmp_models.checkpoint import CheckpointError, load_checkpoint
    from dwmp_models.config import EvalConfig, PretrainConfig, WorldModelConfig
    from dwmp_models.pretrain import pretrain

    cfg = PretrainConfig(
        steps=args.steps,
        batch=args.batch,
        seq_len=args.seq_len,
        seed=seed,
        splits=("seen",),
        val_every=args.steps,
        ckpt_every=max(1, args.steps // 4),
    )
    mcfg = WorldModelConfig(kind=kind, latent_dim=latent)
    done = None
    if (run / "last.pt").exists():
        ck = load_checkpoint(run)
        done = int(ck["step"])
        old = ck["train_config"]
        if done > args.steps or any(old.get(k) != getattr(cfg, k) for k in ("batch", "seq_len", "seed", "lr")):
            raise CheckpointError(
                f"{run} holds a run of other settings (step {done}, batch {old.get('batch')}, seq {old.get('seq_len')}, "
                f"seed {old.get('seed')}); choose another --out or delete it"
            )
        if done == args.steps:
            log(f"{run}: reusing its checkpoint (step {done})")
            return {"run": str(run), "train_s": None, "resumed_from": None}
        log(f"{run}: resuming at step {done} of {args.steps}")
        # pretrain's resume check compares the checkpoint's stored splits (a JSON-style list) with the
        # config's tuple, which never match; a list compares equal (the window filter only tests membership).
        cfg = dataclasses.replace(cfg, splits=list(cfg.splits))
    # The in-training validation is for the run's own logs only: a few windows keep it cheap.
    val = EvalConfig(windows=min(args.windows, 16), val_fraction=cfg.val_fraction)
    t0 = time.perf_counter()
    pretrain(args.seen, run, mcfg, cfg, val, resume=done is not None, log=log)
    train_s = time.perf_counter() - t0
    return {"run": str(run), "train_s": None if done is not None else train_s, "resumed_from": done}


class Evaluator:
    """Scores a checkpoint on the seen dataset's held-out episodes of split ``seen`` (the training filter) and
    on every episode of split ``unseen`` of the unseen dataset; the proprioception baselines (DMD / DMDc)
    are fitted once per normaliser on the seen dataset's training episodes (never on unseen data)."""

    def __init__(self, args):
        from dwmp_data.sampler import FrameStore

        self.seen, self.unseen = FrameStore.open(args.seen), FrameStore.open(args.unseen)
        self.windows = args.windows
        self._baselines: dict[str, dict] = {}

    def _all(self, model, store, norm, cfg, baselines, split: str) -> dict:
        from dwmp_data.sampler import WindowFilter
        from dwmp_models.evaluate import evaluate_sampler, fixed_windows

        s = fixed_windows(store, cfg, WindowFilter(splits=(split,)))
        if s is None:
            raise SystemExit(f"{store.path}: no windows of {cfg.seq_len} steps in its {cfg.part} episodes of split {split!r}")
        kw = {"baselines": baselines} if baselines is not None else {}
        return evaluate_sampler(model, s, norm, cfg, **kw)

    def __call__(self, run: str) -> dict:
        from dwmp_models.checkpoint import load_world_model
        from dwmp_models.config import EvalConfig

        model, norm, ck = load_world_model(run)
        vf = float(ck.get("train_config", {}).get("val_fraction", EvalConfig.val_fraction))
        seen_cfg = EvalConfig(windows=self.windows, val_fraction=vf)
        key = json.dumps(norm.to_dict())
        if key not in self._baselines:
            try:
                from dwmp_models.evaluate import default_baselines
            except ImportError:  # an evaluate() without the proprioception baselines
                self._baselines[key] = None
            else:
                self._baselines[key] = default_baselines(self.seen, norm, seen_cfg)
        bl = self._baselines[key]
        return {
            "seen": self._all(model, self.seen, norm, seen_cfg, bl, "seen"),
            "unseen": self._all(model, self.unseen, norm, EvalConfig(windows=self.windows, part="all"), bl, "unseen"),
        }


def _line(kind: str, tag: str, m: dict) -> str:
    s, u = m["seen"], m["unseen"]
    txt = f"{kind:8s} {tag:7s} depth MSE seen {s['depth_mse']:.5f} unseen {u['depth_mse']:.5f}"
    if "depth_mse_max" in s:
        txt += f"  worst episode {s['depth_mse_max']:.5f} / {u.get('depth_mse_max', float('nan')):.5f}"
    if "openloop_mse@16" in s:
        txt += f"  open-loop@16 {s['openloop_mse@16']:.5f} / {u['openloop_mse@16']:.5f} (copy-last {s['copy_last_mse@16']:.5f} / {u['copy_last_mse@16']:.5f})"
    return txt


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seen", type=Path, required=True, help="dataset of seen layouts (trained on, held-out episodes scored)")
    ap.add_argument("--unseen", type=Path, required=True, help="dataset of unseen layouts (every episode scored)")
    ap.add_argument("--out", type=Path, default=Path("runs/compare"))
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seq-len", type=int, default=32)
    ap.add_argument("--latent-dim", type=int, default=16)
    ap.add_argument("--windows", type=int, default=128, help="evaluation windows per dataset")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--seeds", default="0,1,2", help="training seeds per model (mean and sample std over them)")
    ap.add_argument("--latents", default="", help="Table IV: also train --latent-models at these latent sizes, e.g. 2,8,16")
    ap.add_argument("--latent-models", default="dwmp,dreamer")
    ap.add_argument("--latent-seeds", default="0")
    ap.add_argument("--png", type=Path, default=_record.BENCH_DIR / "fig5_depth_recon.png")
    _record.add_results_arg(ap, "world_model_compare")
    args = ap.parse_args()
    clock = _record.start()
    models, seeds = args.models.split(","), _ints(args.seeds)
    unknown = sorted(set(models + args.latent_models.split(",")) - set(MODELS))
    if unknown or not seeds:
        ap.error(f"unknown model(s) {unknown}" if unknown else "--seeds: at least one seed")
    evaluate = Evaluator(args)
    done: dict[tuple[str, int, int], dict] = {}  # (kind, latent, seed) -> run record

    def one(kind: str, latent: int, seed: int, run: Path, tag: str) -> dict:
        if (kind, latent, seed) in done:  # a latent of the sweep equal to --latent-dim: the main run
            return {**done[(kind, latent, seed)], "train_s": None, "shared": True}
        rec = train_or_reuse(args, run, kind, latent, seed)
        rec.update(evaluate(rec["run"]))
        done[(kind, latent, seed)] = rec
        print(_line(kind, tag, rec))
        return rec

    runs = {
        kind: {seed: one(kind, args.latent_dim, seed, run_dir(args.out, kind, seed), f"seed {seed}") for seed in seeds}
        for kind in models
    }
    sweep = {
        kind: {
            latent: {
                seed: one(kind, latent, seed, run_dir(args.out, kind, seed, latent), f"l{latent} s{seed}")
                for seed in _ints(args.latent_seeds)
            }
            for latent in _ints(args.latents)
        }
        for kind in (args.latent_models.split(",") if args.latents else ())
    }
    settings = {k: getattr(args, k) for k in ("steps", "batch", "seq_len", "latent_dim", "windows")}
    res = assemble(settings, runs, sweep)

    for p in res["pairs"]:
        if p["metric"] in ("depth_mse", "depth_mse_max"):
            verdict = "one seed: no test" if p["p"] is None else ("beyond the noise" if p["distinct"] else "within the noise")
            print(
                f"{p['a']} - {p['b']} {p['metric']} {p['split']}: {p['diff']:+.5f}"
                + ("" if p["p"] is None else f" (Welch t {p['t'] if p['t'] is not None else float('inf'):+.2f}, p {p['p']:.3f})")
                + f": {verdict}"
            )
    po = res["paper_order"]
    print(
        f"paper's order on {po['split']} layouts ({' < '.join(po['order'])}): holds in the means: {po['holds_in_mean']}, "
        f"beyond the noise: {po['holds_beyond_noise']}"
    )
    plot(res, args.png)
    res["png"] = _record._rel(str(args.png))
    print(f"figure written to {res['png']}")
    res["datasets"] = {
        k: {"path": str(v), "frames": int(st.episodes[-1]["to"]), "episodes": len(st.episodes)}
        for k, st, v in (("seen", evaluate.seen, args.seen), ("unseen", evaluate.unseen, args.unseen))
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "compare.json").write_text(json.dumps(_record._clean(res), indent=2))
    print(f"written {args.out / 'compare.json'}")
    _record.write(args.results, "world_model_compare", args, res, clock)


if __name__ == "__main__":
    main()
