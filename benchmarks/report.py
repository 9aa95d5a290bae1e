"""Render RESULTS.md's tables from the JSON the benchmark scripts write, so a table cannot drift
from the run it shows.

Every region of RESULTS.md between ``<!-- generated:STEM -->`` and ``<!-- /generated -->`` is
rewritten from ``results/STEM.json`` by the renderer named in its ``benchmark`` field; the
hand-written interpretation around the regions is left alone. A region whose JSON does not exist
yet is kept as it is (and reported as skipped), so a benchmark too long to re-run keeps its old
text until its next run.

    python benchmarks/report.py            # rewrite RESULTS.md
    python benchmarks/report.py --check    # exit 1 if RESULTS.md differs from what the JSON gives

Standard library only: the check runs in the fast test suite.
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import sys
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
REGION = re.compile(r"<!-- generated:(?P<stem>[A-Za-z0-9_.-]+) -->\n(?P<body>.*?)<!-- /generated -->", re.DOTALL)
MARKER = re.compile(r"<!-- (generated:[^ ]*|/generated) -->")

RENDERERS = {}


class ReportError(Exception):
    """RESULTS.md or a results file is malformed."""


def renders(name: str):
    def register(fn):
        RENDERERS[name] = fn
        return fn

    return register


# ------------------------------------------------------------------ formatting helpers
def num(x: float, digits: int = 0) -> str:
    """Thousands separators, fixed decimals; '—' for a missing value."""
    return "—" if x is None else f"{x:,.{digits}f}"


def verdict(value: float, target: float, at_least: bool = True) -> str:
    ok = value >= target if at_least else value <= target
    return "met" if ok else "not met"


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return out + ["| " + " | ".join(r) + " |" for r in rows]


def provenance(rec: dict, source: str, libs: tuple[str, ...]) -> str:
    """One line saying exactly how, when and where the numbers were produced."""
    m, v, g = rec["machine"], rec["versions"], rec.get("git") or {}
    load = m.get("load_avg_start"), m.get("load_avg_end")
    load_txt = f"1-min load average {load[0][0]:.2f} → {load[1][0]:.2f}" if all(load) else "load not recorded"
    usable = f", {m['cpus_usable']} used" if m.get("cpus_usable") not in (None, m.get("cpus")) else ""
    libs_txt = ", ".join([f"Python {v['python']}"] + [f"{lib} {v[lib]}" for lib in libs if lib in v])
    commit = g.get("commit")
    code = "commit unknown" if not commit else f"commit {commit[:7]}" + (" + uncommitted changes" if g.get("dirty") else "")
    return (
        f"_Run `{rec['command']}` on {rec['date'][:10]} ({num(rec['wall_s'])} s wall): {m['cpu']}, "
        f"{m['cpus']} CPUs{usable}, {load_txt}; {libs_txt}; {code}. "
        f"Source: `{source}`._"
    )


# ------------------------------------------------------------------ one renderer per benchmark
@renders("sim_speed")
def _sim_speed(r: dict, args: dict) -> list[str]:
    out = table(
        ["loop", "× real time", "µs per control step"],
        [
            ["physics only (`mj_step` replaying the same targets)", f"{r['physics_rt']:.1f}×", num(r["physics_us_per_step"])],
            ["sim + teacher + depth", f"{r['full_rt']:.1f}×", num(r["full_us_per_step"])],
        ]
        + (
            [[f"sim + `{r['baseline_id']}` + depth (the baseline)", f"{r['baseline_rt']:.1f}×", num(r["baseline_us_per_step"])]]
            if "baseline_rt" in r
            else []
        ),
    )
    versus = (
        f"; the teacher's loop takes {r['full_us_per_step'] / r['baseline_us_per_step']:.2f}× the baseline's time a step "
        "(each scene run by both in turn)"
        if "baseline_rt" in r
        else ""
    )
    return out + [
        "",
        f"{r['scenes']} scenes ({args['episodes_per_family']} per family), {num(r['control_steps'])} control steps "
        f"({num(r['simulated_s'])} s simulated); time ratio full / physics {r['ratio_full_physics']:.2f}{versus}.",
        f"Target ≥ {r['target_full_rt']:g}× real time on one core: "
        f"**{verdict(r['full_rt'], r['target_full_rt'])} ({r['full_rt']:.1f}×)**.",
    ]


@renders("bar_search_cost")
def _bar_search_cost(r: dict, args: dict) -> list[str]:
    rows = [
        [
            name,
            f"{x['wall_s']:.1f} s",
            f"{x['speedup_vs_replan']:.2f}×" if x["speedup_vs_replan"] else "—",
            f"{x['real_time']:.1f}×",
            f"**{x['clean_success']:.2f}**",
            *[num(x[k]) for k in ("searches", "futures", "cut")],
            f"{x['simulated'] / x['steps']:.1f}",
            num(x["followed"]),
        ]
        for name, x in r["rows"].items()
    ]
    head = ["search", "wall time", "vs replan", "× real time", "clean success", "searches", "futures", "cut"]
    n = next(iter(r["rows"].values()))["episodes"]
    changed = ", ".join(args.get("set") or []) or "default settings"
    # the default horizon changed (300 before c8de97d); runs that did not record their settings ran at 300
    changed += f" (futures of up to {r.get('search', {}).get('horizon', 300)} steps)"
    fams = [
        f"{name}: " + ", ".join(f"{f} {c}/{args['episodes']}" for f, c in x["clean_by_family"].items())
        for name, x in r["rows"].items()
        if "clean_by_family" in x  # absent in runs before it was recorded
    ]
    return table([*head, "simulated steps per step", "steps followed"], rows) + [
        "",
        f"{n} {args['split']} scenes of {args['families']} ({args['episodes']} a family, `{r['policy']}` at {changed}, "
        "depth off, one "
        "core), every scene crossed by each configuration in turn: the ratios hold, × real time is the machine's load "
        "of the provenance line. Futures cut: stopped at their first contact (gone on with only where none was clean "
        "and the bound could still win). Steps followed: carried out past a search's `replan` steps because the world "
        "was still exactly on the clean future.",
        *([""] + [f"Clean crossings per family, {f}." for f in fams] if fams else []),
    ]


@renders("teacher_eval")
def _teacher_eval(r: dict, args: dict) -> list[str]:
    rows, default = [], []
    for x in r["rows"]:
        diff = "0 (default)" if x["what"] == "default" else f"{x['difficulty']:.1f} ({x['what']})"
        rows.append(
            [x["family"], x["split"], diff, str(x["episodes"]), f"**{x['clean_success']:.2f}**"]
            + [f"{x[k]:.2f}" for k in ("success", "contact", "fall", "timeout")]
            + [touched(x.get("contacts"), x["episodes"])]
        )
        if x["what"] == "default":
            default.append(x)
    head = [
        "family",
        "split",
        "difficulty",
        "episodes",
        "clean success",
        "success (contacts allowed)",
        "contact",
        "fall",
        "timeout",
    ]
    out = table([*head, "who touched what (episodes)"], rows)
    low = min(x["clean_success"] for x in default)
    lowest = ", ".join(f"{x['family']} {x['split']}" for x in default if x["clean_success"] == low)
    changed = f" with {', '.join(f'`{x}`' for x in args['set'])}" if args.get("set") else ""
    who = [f"Teacher: `{r['policy_id']}`{changed}."] if r.get("policy_id") else []
    return out + [
        "",
        *who,
        f"Target ≥ {r['target_success']:g} clean success on every family at the default difficulty, seen and unseen: "
        f"**{verdict(low, r['target_success'])}** (lowest: {low:.2f}, {lowest}).",
    ]


def touched(contacts: list[dict] | None, episodes: int, top: int = 3) -> str:
    """The most frequent (obstacle, robot body) contacts of a row, e.g. ``bar: left_ankle_roll_link 20/20``."""
    if contacts is None:
        return "not recorded"
    if not contacts:
        return "none"
    return "; ".join(f"{c['obstacle']}: {c['body']} {c['episodes']}/{episodes}" for c in contacts[:top])


@renders("collect_speed")
def _collect_speed(r: dict, args: dict) -> list[str]:
    rows = [[w, num(x["sim_fps"]), num(x["collect_fps"]), f"{x['writer_busy']:.2f}"] for w, x in r["workers"].items()]
    out = table(["workers", "sim only (frames/s)", "dwmp collect (frames/s)", "writer busy (fraction of wall time)"], rows)
    r1, r2 = r["collect_over_sim_1"], r["collect_2_over_1"]
    t1, t2 = r["target_collect_over_sim_1"], r["target_collect_2_over_1"]
    return out + [
        "",
        f"Plan: {r['episodes']} episodes of {r['scenes']}, {num(r['frames'])} frames.",
        f"- collect / sim only, one worker: **{r1:.2f} — {verdict(r1, t1)}** (target ≥ {t1:g})",
        f"- collect with two workers / one worker: **{r2:.2f} — {verdict(r2, t2)}** (target ≥ {t2:g})",
    ]


@renders("sampler_speed")
def _sampler_speed(r: dict, args: dict) -> list[str]:
    out = table(
        [f"loader ({r['seq_len']}-step windows with depth, batch {r['batch']})", "windows/s"],
        [
            ["dwmp `WindowSampler`", num(r["sampler_windows_per_s"])],
            ["stock `LeRobotDataset(delta_timestamps=...)`", num(r["stock_windows_per_s"], 1)],
        ],
    )
    built = "" if r["dataset_build_s"] is None else f" built in {num(r['dataset_build_s'])} s;"
    return out + [
        "",
        f"Dataset {num(r['frames'])} frames, {num(r['episodes'])} episodes;{built} frame cache ready in "
        f"{r['frame_cache_s']:.1f} s; stock dataset opened in {r['stock_open_s']:.1f} s; anonymous RSS "
        f"{num(r['rss_anon_mb'])} MB → peak {num(r['rss_anon_peak_mb'])} MB while sampling.",
        f"Ratio **{num(r['ratio'])}× — {verdict(r['ratio'], r['target_ratio'])}** (target ≥ {r['target_ratio']:g}×).",
    ]


@renders("world_model_speed")
def _world_model_speed(r: dict, args: dict) -> list[str]:
    base = r.get("baseline_ms")  # absent in results written before issue 11
    rows = []
    for latent, x in r["inference"].items():
        paper = r["paper_ms"][latent]
        ratio = x["dwmp onnx"] / x["dreamer onnx"]
        diff = max(x["onnx_max_abs_diff"].values())
        row = [
            latent,
            f"{paper:g} ms",
            f"{paper / 10:.3f} ms",
            f"**{x['dwmp onnx']:.3f} ms** ({verdict(x['dwmp onnx'], paper / 10, at_least=False)})",
            f"{x['dreamer onnx']:.3f} ms",
            f"{ratio:.2f}",
        ]
        if base:
            rel = x.get("dwmp_onnx_vs_baseline_per_dreamer")
            row.append(
                f"{x['dwmp_onnx_vs_baseline']:.2f}"
                + ("" if rel is None else f" ({rel:.2f})")
                + (" **regressed**" if x["regressed"] else "")
            )
        rows.append([*row, f"{x['dwmp eager']:.3f} ms", f"{x['dreamer eager']:.3f} ms", f"{diff:.0e}"])
    header = ["latent", "paper (Table IV)", "target (≤ 1/10)", "dwmp ONNX", "Dreamer ONNX", "dwmp / Dreamer ONNX"]
    if base:
        header.append("dwmp ONNX / baseline (per Dreamer)")
    out = table([*header, "dwmp eager", "Dreamer eager", "ONNX vs torch max abs diff"], rows)
    out += [
        "",
        f"Inference: batch 1, one thread, best of 10 interleaved blocks ({num(args['calls'])} calls per "
        "candidate in all; the blocks of the four candidates alternate, so a noisy neighbour slows them alike); "
        "random weights, default sizes.",
    ]
    if base:
        worst = max(x["dwmp_onnx_vs_baseline"] for x in r["inference"].values())
        limit = r["max_regression"]
        then = " / ".join(f"{v:g}" for v in base.values())
        out.append(
            f"Baseline: dwmp ONNX {then} ms at latent {' / '.join(base)} ({r['baseline_source']}); in brackets the ratio "
            "with each run's dwmp step in units of its own Dreamer step, which a loaded machine does not move. "
            f"No regression beyond {limit:g}×: **{verdict(worst, limit, at_least=False)}** (worst {worst:.2f}×)."
        )
    if r.get("trained"):
        out += ["", *_table_iv(r["trained"], args)]
    if r["training"]:
        out += [
            "",
            *table(["model", "training window-steps/s"], [[k, num(v)] for k, v in r["training"].items()]),
            "",
            f"Training: batch {args['batch']} × seq {args['seq_len']} on windows of `{args['dataset']}`, "
            f"{args['train_steps']} timed steps, {r['training_threads']} threads.",
        ]
    return out


def _table_iv(t: dict, args: dict) -> list[str]:
    """The paper's Table IV beside the trained checkpoints of a world_model_compare --latents sweep."""

    def ms(v):
        return "—" if v is None else f"{v:g} ms"

    rows = [
        [
            f"{x['paper_name']} ({x['latent']}) / {x['kind']}",
            ms(x["paper_ms"]),
            f"**{x['onnx_ms']:.3f} ms**",
            f"{x['eager_ms']:.3f} ms",
            "—" if x["paper_max_mse"] is None else f"{x['paper_max_mse']:g}",
            f"**{pm(x['depth_mse_max_unseen'], 4)}**",
            pm(x["depth_mse_max_seen"], 4),
            pm(x["depth_mse_unseen"], 4),
            f"{x['onnx_max_abs_diff']:.0e}",
        ]
        for x in t["rows"]
    ]
    out = table(
        [
            "paper model (latent) / ours",
            "paper: inf. time",
            "ours: ONNX step",
            "ours: eager step",
            "paper: max recon. MSE",
            "ours: worst-episode depth MSE unseen",
            "… seen",
            "ours: depth MSE unseen",
            "ONNX vs torch",
        ],
        rows,
    )
    seeds = sorted({x["seeds"] for x in t["rows"]})
    return out + [
        "",
        f"Table IV: the checkpoints of `{t['source']}` ({t['steps']} steps each, seed {t['rows'][0]['seed'] if t['rows'] else '—'}; "
        f"MSEs over {', '.join(map(str, seeds))} seed(s), {t['windows']} windows per dataset), timed as above; "
        f"MSEs {t['mse_from']}. Worst-episode = the largest per-episode mean depth MSE (valid pixels, far clip = 1); "
        'the paper\'s dreamer row is its "DreamerV4", ours the DreamerV3-style baseline.',
    ]


def pm(s: dict | None, digits: int = 5) -> str:
    """``mean ± std`` of a summary record (world_model_compare.summarize); the mean alone for one value."""
    if not s or s.get("mean") is None:
        return "—"
    return f"{s['mean']:.{digits}f}" + ("" if s.get("std") is None else f" ± {s['std']:.{digits}f}")


@renders("world_model_compare")
def _world_model_compare(r: dict, args: dict) -> list[str]:
    models = r["models"]
    if models and "stats" not in next(iter(models.values())):
        return _world_model_compare_one_seed(r, args)
    st = {m: x["stats"] for m, x in models.items()}
    seeds = ", ".join(map(str, r["seeds"]))

    def train_s(x):
        t = [v["train_s"] for v in x["runs"].values() if v.get("train_s") is not None]
        if not t:
            return "— (reused runs)"
        return num(sum(t) / len(t)) + ("" if len(t) == len(x["runs"]) else f" ({len(t)} of {len(x['runs'])} trained here)")

    rows = [
        [
            m,
            str(len(x["runs"])),
            train_s(x),
            *(pm(st[m][split].get(key)) for key in ("depth_mse", "depth_mse_max") for split in ("seen", "unseen")),
        ]
        for m, x in models.items()
    ]
    out = table(
        [
            "model",
            "seeds",
            "training s (mean)",
            "depth MSE seen",
            "depth MSE unseen",
            "worst-episode depth MSE seen",
            "worst-episode depth MSE unseen",
        ],
        rows,
    )
    temporal = [m for m in st if "openloop_mse@8" in st[m]["seen"]]
    ol = [[m, *(pm(st[m][split].get(f"openloop_mse@{k}")) for k in (8, 16) for split in ("seen", "unseen"))] for m in temporal]
    if temporal:
        ref = st[temporal[0]]
        ol.append(
            [
                "copy last context frame",
                *(pm(ref[split].get(f"copy_last_mse@{k}")) for k in (8, 16) for split in ("seen", "unseen")),
            ]
        )
        out += ["", *table(["open-loop depth MSE", "@8 seen", "@8 unseen", "@16 seen", "@16 unseen"], ol)]
    if r.get("pairs"):
        cells: dict[tuple, dict] = {}
        for p in r["pairs"]:
            cells.setdefault((p["a"], p["b"], p["metric"]), {})[p["split"]] = p
        prow = []
        for (a, b, metric), by in cells.items():
            prow.append([f"{a} − {b}", metric, *(_welch_cell(by.get(split)) for split in ("seen", "unseen"))])
        out += ["", *table(["pair", "metric", "seen: Δ mean (rel.), Welch p", "unseen: Δ mean (rel.), Welch p"], prow)]
    po = r.get("paper_order")
    if po and po.get("steps"):
        steps = "; ".join(
            f"{s['better']} < {s['worse']}: {'yes' if s['holds'] else 'no'}" + ("" if s["p"] is None else f" (p = {s['p']:.3f})")
            for s in po["steps"]
        )
        order = "; ".join(f"{split}: {' < '.join(ms)}" for split, ms in po["mean_order"].items())
        out += [
            "",
            f"The paper's Fig. 5 ordering on {po['split']} layouts ({po['metric']}, {' < '.join(po['order'])}): "
            f"**{_yes(po['holds_in_mean'])} in the means, "
            + (
                "not testable beyond the noise (one seed)"
                if po["holds_beyond_noise"] is None
                else f"{_yes(po['holds_beyond_noise'])} beyond the noise"
            )
            + f"** (beyond the noise: every step at p < 0.05). {steps}. Order of the means, {order}.",
        ]
    koop = _koopman_rows(st)
    if koop:
        out += ["", *table(["k", "Koopman (dwmp) seen / unseen", "DMD", "DMDc", "copy last state"], koop)]
    if r.get("latents"):
        lrow = []
        for m, per in r["latents"].items():
            for latent, x in per.items():
                s = x["stats"]
                lrow.append(
                    [
                        m,
                        str(latent),
                        str(len(x["runs"])),
                        *(pm(s[split].get(key)) for key in ("depth_mse", "depth_mse_max") for split in ("seen", "unseen")),
                    ]
                )
        out += [
            "",
            *table(
                [
                    "latent sweep (Table IV)",
                    "latent",
                    "seeds",
                    "depth MSE seen",
                    "depth MSE unseen",
                    "worst-episode seen",
                    "worst-episode unseen",
                ],
                lrow,
            ),
        ]
    a, ds = r["settings"], r["datasets"]
    out += [
        "",
        f"{a['steps']} Adam steps, batch {a['batch']} × {a['seq_len']}, latent {a['latent_dim']}, trained on seen layouts only; "
        f"seeds {seeds} per model; cells are the mean ± {r['std']}; pairs by {r['test']} "
        "(**bold**: beyond the noise). Metrics on "
        f"{a['windows']} windows per dataset. Seen: `{ds['seen']['path']}` ({num(ds['seen']['frames'])} frames, held-out "
        f"episodes); unseen: `{ds['unseen']['path']}` ({num(ds['unseen']['frames'])} frames, every episode). Depth in units "
        "of the far clip; worst-episode = the largest per-episode mean depth MSE; Koopman and baseline errors in "
        "normalised proprioception units.",
    ]
    if r.get("png"):
        png = r["png"]
        shown = png.removeprefix("benchmarks/")
        out += ["", f"![Fig. 5 with seeds]({shown})" if shown != png else f"Figure: `{png}`."]
    return out


def _yes(x) -> str:
    return "—" if x is None else ("holds" if x else "does not hold")


def _welch_cell(p: dict | None) -> str:
    if p is None:
        return "—"
    rel = "" if p.get("rel") is None else f" ({p['rel'] * 100:+.1f} %)"
    txt = f"{p['diff']:+.5f}{rel}"
    if p["p"] is None:
        return txt + ", one seed: no test"
    txt += f", p = {p['p']:.3f}"
    return f"**{txt}**" if p["distinct"] else txt


def _koopman_rows(st: dict) -> list[list[str]]:
    """k-step proprioception errors: the Koopman model against the linear and copy-last baselines (seen / unseen)."""
    src = next((x for x in st.values() if any(k.startswith("koopman_mse@") for k in x["seen"])), None)
    if src is None:
        return []
    ks = sorted(int(k.split("@")[1]) for k in src["seen"] if k.startswith("koopman_mse@"))

    def both(key, digits=3):
        s, u = src["seen"].get(key), src["unseen"].get(key)
        return "—" if s is None else f"{pm(s, digits)} / {pm(u, digits)}"

    return [[str(k), *(both(f"{name}_mse@{k}") for name in ("koopman", "dmd", "dmdc", "copy_last_prop"))] for k in ks]


def _world_model_compare_one_seed(r: dict, args: dict) -> list[str]:
    """Results written before issue 11: one seed, the metrics directly under each model."""
    models = r["models"]

    def pair(m, key):
        s, u = models[m]["seen"].get(key), models[m]["unseen"].get(key)
        return "—" if s is None else f"{s:.5f} / {u:.5f}"

    rows = [
        [
            m,
            num(x["train_s"]),
            f"{x['seen']['depth_mse']:.5f}",
            f"{x['unseen']['depth_mse']:.5f}",
            pair(m, "openloop_mse@8"),
            pair(m, "openloop_mse@16"),
        ]
        for m, x in models.items()
    ]
    temporal = [m for m in models if "copy_last_mse@8" in models[m]["seen"]]
    if temporal:
        rows.append(
            ["copy last context frame", "", "", "", pair(temporal[0], "copy_last_mse@8"), pair(temporal[0], "copy_last_mse@16")]
        )
    out = table(
        [
            "model",
            "training s",
            "depth MSE seen",
            "depth MSE unseen",
            "open-loop @8 seen / unseen",
            "open-loop @16 seen / unseen",
        ],
        rows,
    )
    ds = r["datasets"]
    out += [
        "",
        f"{args['steps']} Adam steps, batch {args['batch']} × {args['seq_len']}, latent {args['latent_dim']}; metrics on "
        f"{args['windows']} windows. Seen: `{ds['seen']['path']}` ({num(ds['seen']['frames'])} frames, held-out episodes); "
        f"unseen: `{ds['unseen']['path']}` ({num(ds['unseen']['frames'])} frames). Depth in units of the far clip.",
    ]
    koop = {m: {k: v for k, v in x["seen"].items() if k.startswith("koopman_mse@")} for m, x in models.items()}
    for m, ks in koop.items():
        if ks:
            out.append(
                f"Koopman k-step error ({m}, seen, normalised proprioception): "
                + ", ".join(f"{v:.2f} at k = {k.split('@')[1]}" for k, v in ks.items())
                + "."
            )
    return out


@renders("koopman_compare")
def _koopman_compare(r: dict, args: dict) -> list[str]:
    """Koopman k-step MSE per variant (mean ± sample std over seeds) beside copy-last / DMD / DMDc, one table per split."""
    base, variants = r["baselines"], r["variants"]
    out: list[str] = []
    for split, preds in base.items():
        ks = sorted(int(k) for k in next(iter(preds.values())))
        rows = [[name, "—", "—"] + [f"{d[str(k)]:.3f}" for k in ks] for name, d in preds.items()]
        for name, v in variants.items():
            runs = v["runs"]
            cells = []
            for k in ks:
                xs = [run["eval"][split][str(k)] for run in runs]
                mean = sum(xs) / len(xs)
                sd = (sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)) ** 0.5 if len(xs) > 1 else None
                cells.append(f"{mean:.3f}" + (f" ± {sd:.3f}" if sd is not None else ""))
            rho = max(run["spectral_radius"] for run in runs)
            rows.append([f"Koopman {name}", str(len(runs)), f"{rho:.4f}"] + cells)
        out += [f"**{split}**", "", *table(["predictor", "seeds", "max ρ(K)"] + [f"k={k}" for k in ks], rows), ""]
    out.append(
        f"{args['steps']} Adam steps per run, batch 32 × 32; MSE of the k-step prediction in normalised units over "
        f"{args['windows']} evenly spaced windows per split (seen: held-out episodes of `{args['dataset']}`; unseen: "
        f"`{args.get('unseen')}`, every episode); ± is the sample std over seeds."
    )
    return out


@renders("inspect_speed")
def _inspect_speed(r: dict, args: dict) -> list[str]:
    rows = [
        [
            k,
            f"{x['wall_s']:.2f}",
            f"{x['inner_s']:.2f}" if x["inner_s"] is not None else "—",
            ", ".join(f"{w:.2f}" for w in x.get("walls_s", [x["wall_s"]])),
        ]
        for k, x in r["runs"].items()
    ]
    head = [
        "frame cache",
        f"s wall (process start to exit, best of {r.get('repeat', 1)})",
        "s inside the command",
        "every run (s)",
    ]
    out = table(head, rows)
    cold = r["runs"]["cold"]["wall_s"]
    return out + [
        "",
        f"Episode: {num(r['steps'])} steps, `{r['collect_command']}`; pretrained {args['pretrain_steps']} steps; "
        f"`{r['inspect_command']}`; recording {r['recording_mb']:.1f} MB, `rerun rrd verify` "
        f"{'ok' if r['rrd_verify_ok'] else 'FAILED'}.",
        f"Target ≤ {r['target_s']:g} s (cold cache, wall): **{verdict(cold, r['target_s'], at_least=False)} ({cold:.1f} s)**.",
    ]


@renders("mcap_import_speed")
def _mcap_import_speed(r: dict, args: dict) -> list[str]:
    out = table(
        ["stage", "s", "× real time"],
        [
            ["convert only (decode + resample)", f"{r['convert_s']:.2f}", f"{r['convert_rt']:.1f}×"],
            ["import end to end (+ LeRobot writer)", f"{r['import_s']:.2f}", f"{r['import_rt']:.1f}×"],
        ],
    )
    msgs = ", ".join(f"{k} {r['rates_hz'][k]} Hz ({num(n)} msgs)" for k, n in r["messages"].items())
    w, h = r["depth_size"]
    return out + [
        "",
        f"Log: {r['log_s']:g} s, {msgs}, depth {w}×{h} 16UC1; {r['log_mb']:.1f} MB, written in {r['log_write_s']:.1f} s. "
        f"Imported {r['episodes']} episode(s), {num(r['frames'])} frames at 50 Hz. Importing lerobot "
        f"({r['lerobot_import_s']:.2f} s, once per process) is not counted.",
        f"Target ≥ {r['target_import_rt']:g}× real time end to end: "
        f"**{verdict(r['import_rt'], r['target_import_rt'])} ({r['import_rt']:.1f}×)**.",
    ]


@renders("student_rollout_speed")
def _student_rollout_speed(r: dict, args: dict) -> list[str]:
    rt = r["rates"]
    out = table(
        ["loop", "env-steps/s", "/ sim only"],
        [
            ["sim only (the student's joint targets replayed, no network)", num(rt["sim_only"]), "1.00"],
            *(
                [["student in the loop, torch eager", num(rt["student_torch"]), f"{rt['student_torch'] / rt['sim_only']:.2f}"]]
                if "student_torch" in rt
                else []
            ),
            [
                "student in the loop (encoders + policy, one batched call per step"
                + (", onnxruntime)" if "student_torch" in rt else ")"),
                num(rt["student"]),
                f"{r['ratio']:.2f}",
            ],
            [
                "student + teacher labels (DAgger, as finetune-student rolls out)",
                num(rt["student_labelled"]),
                f"{r['ratio_labelled']:.2f}",
            ],
        ],
    )
    return out + [
        "",
        f"{r['episodes']} episodes, {num(r['env_steps'])} env-steps, {r['envs']} lockstep envs on {r['threads']} threads; "
        f"student: {r['representation']}, {r['student']}."
        + (
            f" Exporting its step for onnxruntime: {r['onnx_export_s']:.1f} s (once per iteration)."
            if "onnx_export_s" in r
            else ""
        ),
        f"Target ≥ {r['target_ratio']:g}× the sim-only loop: **{verdict(r['ratio'], r['target_ratio'])} ({r['ratio']:.2f})**.",
    ]


@renders("train_step_speed")
def _train_step_speed(r: dict, args: dict) -> list[str]:
    vs = r["variants"]
    rows = []
    for kind, x in r["rows"].items():
        for what, label in (("train_step", "training step"), ("features", "policy-pool features (no gradients)")):
            t = x[what]
            rows.append([kind, label, *[f"{t[v]:.3f}" for v in vs], f"{t[vs[0]] / t[vs[-1]]:.2f}"])
    return table(["model", "what", *[f"{v} (s)" for v in vs], "speed-up"], rows) + [
        "",
        f"Seconds per call, best of interleaved blocks, one CPU thread, batch {r['batch']} × seq {r['seq_len']} windows of "
        f"`{r['dataset']}` ({r['repeat_share']:.0%} of their frames repeat the step before); random weights, default sizes. "
        f"Each column adds one change to the one before; speed-up: {vs[0]} / {vs[-1]}.",
    ]


@renders("student_update_speed")
def _student_update_speed(r: dict, args: dict) -> list[str]:
    vs = r["variants"]
    rows = [[name, *[f"{t[v] * 1e3:.1f}" for v in vs], f"{t[vs[0]] / t[vs[1]]:.2f}"] for name, t in r["rows"].items()]
    d = r["detached"]
    wm = f"`{r['world_model']}`" if r["world_model"] else "random weights"
    return table(["student", *[f"{v} (ms)" for v in vs], "speed-up"], rows) + [
        "",
        f"Milliseconds per policy update (features, Gaussian NLL on the {r['seq_len'] - r['burn_in']} steps after the "
        f"burn-in of {r['burn_in']}, backward, Adam), best of interleaved blocks, one CPU thread, batch {r['batch']} × "
        f"seq {r['seq_len']} windows of `{r['dataset']}`, world model {wm}. The default detached dwmp row for "
        f"comparison: {d['pool encoding'] * 1e3:.1f} ms to encode a batch of windows for the pool (once per "
        f"iteration), {d['head step'] * 1e3:.2f} ms per head-only step.",
    ]


@renders("camera_reprojection")
def _camera_reprojection(r: dict, args: dict) -> list[str]:
    rows = [
        [
            f"{x['family']} ({x['seed']})",
            num(x["valid_px"]),
            str(x["max_mm"]),
            str(x.get("over_10mm", "—")),
            f"{x['p99_mm']:.1f}",
            f"{x['mean_mm']:.2f}",
            f"{x['kept']:.3f}" if "kept" in x else "—",
            f"{x['kept_noisy']:.3f}" if "kept_noisy" in x else "—",
        ]
        for x in r["rows"]
    ]
    head = ["family (seed)", "px compared", "max error (mm)", "px > 10 mm", "99th pct (mm)", "mean (mm)", "kept", "kept, noisy"]
    out = table(head, rows)
    ms = r["render_ms"]
    p99 = max(x["p99_mm"] for x in r["rows"])
    n, over = sum(x["valid_px"] for x in r["rows"]), sum(x.get("over_10mm", 0) for x in r["rows"])
    cam = r["source_camera"]
    frames = f"{args['frames']} frames {args['every']} steps apart" if "frames" in args else f"{args['steps']} steps in"
    out += [
        "",
        f"Source: {cam['width']}x{cam['height']} (fx {cam['fx']:.1f}, fy {cam['fy']:.1f}), the G1 standing in a seen scene "
        f"({frames}), noise off; compared where both images are valid and short of the far clip. "
        "Kept: share of the 64x64 pixels inside the D435's view that come out valid.",
        f"Render per camera frame: dataset 64x64 {ms['dataset_64x64']:.3f} ms, D435 {ms['d435_106x60']:.3f} ms "
        f"({ms['d435_106x60'] / ms['dataset_64x64']:.2f}x; best of 5 x 300)"
        + (f"; reprojection {r['reproject_ms']:.2f} ms per frame." if "reproject_ms" in r else "."),
        *(
            [
                f"The D435's 87 x 58 degrees at 64x64 instead: render {ms['d435_fov_64x64']:.3f} ms "
                f"({ms['d435_fov_64x64'] / ms['dataset_64x64']:.2f}x), {r['d435_fov_64x64']['inside']:.0%} of its pixels inside the "
                f"D435's view, {r['d435_fov_64x64']['kept']:.0%} kept after reprojection (last frame)."
            ]
            if "d435_fov_64x64" in r
            else []
        ),
        f"Target ≤ {r['target_mm']} mm: **{verdict(p99, r['target_mm'], at_least=False)} at the 99th percentile ({p99:.1f} mm)**; "
        f"{over} of {num(n)} pixels ({over / n:.3%}) over it, max {max(x['max_mm'] for x in r['rows'])} mm.",
    ]
    return out


@renders("student_eval")
def _student_eval(r: dict, args: dict) -> list[str]:
    fams = r["families"]
    rows = []
    for name, t in r["rows"].items():
        for split in ("seen", "unseen"):
            cells = [f"**{t[split][f]['clean_success']:.2f}** / {t[split][f]['success']:.2f}" for f in fams]
            rows.append([name, split, *cells])
    for name, vals in r["paper"].items():
        rows.append([f"paper: {name}", "—", *[f"{v:.2f}" for v in vals]])
    out = table(["policy", "split", *fams], rows)
    who = "; ".join(f"{k}: {v}" for k, v in r["policies"].items())
    out += [
        "",
        f"Cells: **clean success** (no obstacle contact: the paper's metric) / success with contacts allowed; "
        f"{r['episodes']} episodes per family and split, the same scenes for every policy. Policies: {who}.",
    ]
    return out + (_student_endings(r) if "contacts" in r else [])


def _student_endings(r: dict) -> list[str]:
    """How each policy's episodes end per family (seen / unseen) and which bodies touched what."""
    rows = []
    for name, t in r["rows"].items():
        for f in r["families"]:
            s, u = t["seen"][f], t["unseen"][f]
            rows.append(
                [name, f, *[f"{s[k]:.2f} / {u[k]:.2f}" for k in ("contact", "fall", "timeout")]]
                + [touched(r["contacts"][name].get(f, []), s["episodes"] + u["episodes"])]
            )
    return [
        "",
        *table(["policy", "family", "contact", "fall", "timeout", "who touched what (episodes, both splits)"], rows),
        "",
        "Rates seen / unseen: contact = touched an obstacle at any time (the episode went on), fall and timeout = how "
        "it ended short of the target.",
    ]


@renders("student_table")
def _student_table(r: dict, args: dict) -> list[str]:
    fams = r["families"]
    rows = []
    for split in ("seen", "unseen"):
        t = r["teacher"][split]
        rows.append(["teacher", split, *[f"**{t[f]['clean_success']:.2f}** / {t[f]['success']:.2f}" for f in fams]])
    for name, row in r["rows"].items():
        label = f"{name} ({row['n']} seed{'s' if row['n'] > 1 else ''})"
        for split in ("seen", "unseen"):
            m, rg = row["mean"][split], row["range"][split]
            cells = [
                f"**{m[f]['clean_success']:.2f}** / {m[f]['success']:.2f}"
                + (f" ({rg[f][0]:.2f}–{rg[f][1]:.2f})" if row["n"] > 1 else "")
                for f in fams
            ]
            rows.append([label, split, *cells])
    for name, vals in r["paper"].items():
        rows.append([f"paper: {name}", "—", *[f"{v:.2f}" for v in vals]])
    who = "; ".join(f"{name}: " + ", ".join(x["policy"] for x in row["runs"]) for name, row in r["rows"].items())
    src = "; ".join(f"`{x['file']}` ({x['date'][:10]}, commit {(x['commit'] or '?')[:7]})" for x in r["sources"])
    return table(["policy", "split", *fams], rows) + [
        "",
        f"Cells: **clean success** (no obstacle contact: the paper's metric) / success with contacts allowed, the mean "
        f"over seeds (range of clean success in brackets); {r['episodes']} episodes per family and split, the same scenes "
        f"for every policy (the teacher's row is identical in every evaluation merged). Runs: {who}. Merged from {src}.",
    ]


@renders("student_select")
def _student_select(r: dict, args: dict) -> list[str]:
    rows = []
    for it, x in r["iterations"].items():
        t = x["table"]
        cells = [f"{t[s][f]['clean_success']:.2f}" for f in ("ceil", "narrow") for s in ("seen", "unseen")]
        mark = ["chosen"] if int(it) == r["chosen"] else []
        mark += ["best.pt"] if int(it) == r["best_pt_iteration"] else []
        train = x["training_clean_success"]
        rows.append(
            [
                it,
                f"**{x['clean_success']:.3f}** / {x['success']:.3f}",
                *cells,
                "—" if train is None else f"{train:.3f}",
                ", ".join(mark),
            ]
        )
    head = ["iteration", "validation: clean / with contacts", "ceil seen", "ceil unseen", "narrow seen", "narrow unseen"]
    rest = sorted({f for x in r["iterations"].values() for s in x["table"].values() for f in s} - {"ceil", "narrow"})
    top = max((x["table"][s][f]["clean_success"] for x in r["iterations"].values() for s in x["table"] for f in rest), default=0)
    others = f"clean success of {', '.join(rest)}: at most {top:.2f} in any cell" if rest else "no other family"
    return table([*head, "training evaluation (clean)", ""], rows) + [
        "",
        f"`{r['run']}`: every kept checkpoint on {r['episodes']} validation scenes per family and split (seeds from "
        f"{args.get('seed', 1_000_000):,}; the test scenes start at 2,000,000); clean success the mean over every family and "
        f"split, ceil and narrow shown ({others}). Chosen by finetune-student's "
        f"rule: iteration {r['chosen']} (best.pt, from the training evaluations: iteration {r['best_pt_iteration']}), "
        f"copied to `{r['out']}`.",
    ]


@renders("student_lateral")
def _student_lateral(r: dict, args: dict) -> list[str]:
    def cell(s: dict) -> str:
        if not s["episodes"]:
            return "—"
        return f"{s['rms_v_lateral']:.3f} m/s · {s['lateral_range']:.3f} m ({s['episodes']})"

    rows = [[name, f"{t['success']:.2f}", *[cell(t[k]) for k in ("seen", "unseen", "all")]] for name, t in r["rows"].items()]
    out = table(["policy", "Bar success", "seen", "unseen", "all"], rows)
    who = "; ".join(f"{k}: {v}" for k, v in r["policies"].items())
    return out + [
        "",
        f"Cells: RMS lateral velocity of the base · mean lateral range, within {r['window_m']:g} m of the bar (episodes "
        f"that reached it); {r['episodes']} Bar scenes per split, the same for every policy (success with contacts "
        f"allowed). Policies: {who}. Curves: `{r['png']}`.",
    ]


@renders("student_slit")
def _student_slit(r: dict, args: dict) -> list[str]:
    def cell(s: dict) -> str:
        head = f"**{s['clean_success']:.2f}** / {s['success']:.2f}"
        if "sideways" not in s:
            return f"{head} · never at the wall"
        turned = s.get("median_turned_m", "absent")  # absent: results from before it was measured
        at = "" if turned == "absent" else " · never turned" if turned is None else f" · turned {turned:.2f} m before"
        return (
            f"{head} · {s['sideways']:.2f} sideways · {s['median_turn_error_deg']:.0f}° · {100 * s['mean_offset_m']:.1f} cm{at}"
        )

    turned = any("median_turned_m" in t[k] for t in r["rows"].values() for k in ("seen", "unseen"))
    return _per_split(
        r,
        cell,
        "share of episodes crossing the wall's centre plane turned sideways (within "
        f"{r['sideways_deg']:g}° of the teacher's 90° turn) · median turn error there · mean offset from the slit's centre "
        "there"
        + (
            f" · median distance before the wall's centre plane at which the heading first came within {r['sideways_deg']:g}° "
            "of sideways"
            if turned
            else ""
        )
        + f"; {r['episodes']} Narrow scenes per split",
    )


def _per_split(r: dict, cell, what: str) -> list[str]:
    """A crossing benchmark's table: a row per policy, a ``cell`` per split, and its caption."""
    rows = [[name, *[cell(t[k]) for k in ("seen", "unseen")]] for name, t in r["rows"].items()]
    who = "; ".join(f"{k}: {v}" for k, v in r["policies"].items())
    return table(["policy", "seen", "unseen"], rows) + [
        "",
        f"Cells: **clean success** / success with contacts allowed · {what}, the same for every policy. "
        f"Policies: {who}. Curves: `{r['png']}`.",
    ]


@renders("student_ceil")
def _student_ceil(r: dict, args: dict) -> list[str]:
    def cell(s: dict) -> str:
        head = f"**{s['clean_success']:.2f}** / {s['success']:.2f}"
        if "median_min_clearance_m" not in s:
            return f"{head} · never under the ceiling"
        out = (
            f"{head} · {100 * s['median_min_clearance_m']:.1f} cm · {s['touched']:.2f} touched · "
            f"pelvis {s['mean_pelvis_z_under']:.3f} m"
        )
        if "median_in_view_m" in s:  # recorded since 2026-12-23
            out += f" · in view {s['median_in_view_m']:.2f} m · down {s['median_down_m']:.2f} m"
        return out

    timing = (
        " · median distance before the ceiling's near face at which it first fills 0.5 % of the (clean) depth "
        "image · the same where the pelvis first gets below 0.68 m (crouched; < 0: past the face)"
        if any("median_in_view_m" in t[k] for t in r["rows"].values() for k in ("seen", "unseen"))
        else ""
    )
    return _per_split(
        r,
        cell,
        "median over episodes of the smallest clearance between robot and ceiling · share of the episodes that "
        f"got under it and touched it · mean pelvis height under it{timing}; {r['episodes']} Ceil scenes per split",
    )


@renders("label_noise")
def _label_noise(r: dict, args: dict) -> list[str]:
    names = {"0": "0 (expert)", "1": "1 (mild)", "2": "2 (medium)", "3": "3 (novice)"}
    rows = [
        [names.get(lv, lv), num(t["episodes"]), num(t["frames"]), f"{t['mse']:.3g}", f"{t['max_abs_rad']:.3f}"]
        for lv, t in r["levels"].items()
    ]
    rows.append(["all", num(sum(t["episodes"] for t in r["levels"].values())), num(r["frames"]), f"**{r['mse_all']:.3g}**", "—"])
    out = table(["exploration level", "episodes", "frames", "executed vs label, normalised MSE", "largest gap (rad)"], rows)
    return out + [
        "",
        f"`{r['dataset']}`: the executed joint targets against the exploration-free teacher's labels of the same "
        "states (`action.teacher`), squared, in z-scores of the executed actions (the units of the student's "
        "`bc_teacher_mse`). A student cloning the executed actions must fit this noise or keep it in its error.",
    ]


@renders("student_onnx_speed")
def _student_onnx_speed(r: dict, args: dict) -> list[str]:
    target = r["target_ms"]
    rows = []
    for name, t in r["rows"].items():
        ms = t["ms"]
        wm = ms.get("world-model step onnx")
        rows.append(
            [
                f"{name} ({t['representation']}, iteration {t['iteration']})",
                f"{ms['student onnx']:.3f}",
                f"{wm:.3f}" if wm is not None else "—",
                f"{ms['student eager']:.3f}",
                f"{t['max_abs_diff']:.1e} over {t['steps_compared']} steps",
                f"**{verdict(ms['student onnx'], target, at_least=False)}**",
            ]
        )
    out = table(
        [
            "student",
            "ONNX step (ms)",
            "world-model step alone, ONNX (ms)",
            "torch eager (ms)",
            "ONNX vs torch",
            f"≤ {target:g} ms",
        ],
        rows,
    )
    return out + [
        "",
        "Best per-call time over interleaved blocks, batch 1, one CPU thread (ONNX Runtime and torch alike); the "
        "carried state each step returns is the next step's input (a real student episode's inputs).",
    ]


#: Libraries named in each benchmark's provenance line (all recorded ones stay in the JSON).
LIBS = {
    "sim_speed": ("mujoco", "onnxruntime"),
    "teacher_eval": ("mujoco", "onnxruntime"),
    "bar_search_cost": ("mujoco", "onnxruntime"),
    "collect_speed": ("mujoco", "onnxruntime", "lerobot", "datasets"),
    "sampler_speed": ("lerobot", "datasets", "numpy"),
    "world_model_speed": ("torch", "onnxruntime"),
    "world_model_compare": ("torch",),
    "koopman_compare": ("torch",),
    "inspect_speed": ("torch", "rerun-sdk", "lerobot"),
    "mcap_import_speed": ("mcap", "mcap-ros2-support", "lerobot"),
    "student_rollout_speed": ("mujoco", "torch", "onnxruntime"),
    "student_eval": ("mujoco", "torch", "onnxruntime"),
    "student_lateral": ("mujoco", "torch", "onnxruntime"),
    "student_slit": ("mujoco", "torch", "onnxruntime"),
    "student_ceil": ("mujoco", "torch", "onnxruntime"),
    "student_table": (),
    "student_select": ("mujoco", "torch", "onnxruntime"),
    "student_onnx_speed": ("torch", "onnxruntime"),
    "train_step_speed": ("torch",),
    "student_update_speed": ("torch",),
}


# ------------------------------------------------------------------ regions
def render(rec: dict, stem: str, source: str | None = None) -> str:
    """The text of one generated region for one results record (``source``: where it was read)."""
    source = source or f"benchmarks/results/{stem}.json"
    name = rec.get("benchmark")
    if name not in RENDERERS:
        raise ReportError(f"results/{stem}.json: no renderer for benchmark {name!r} (known: {', '.join(RENDERERS)})")
    try:
        lines = RENDERERS[name](rec["results"], rec.get("args", {}))
        return "\n".join([*lines, "", provenance(rec, source, LIBS.get(name, ()))])
    except (KeyError, TypeError, ValueError) as e:
        raise ReportError(f"results/{stem}.json does not have what the {name} renderer reads: {e!r}") from e


def check_markers(text: str) -> None:
    """Markers must pair up, one region per stem, none nested."""
    open_stem, seen = None, set()
    for m in MARKER.finditer(text):
        tag = m.group(1)
        if tag == "/generated":
            if open_stem is None:
                raise ReportError(f"'<!-- /generated -->' without an opening marker at offset {m.start()}")
            open_stem = None
        else:
            if open_stem is not None:
                raise ReportError(f"region {open_stem!r} is not closed before {tag!r}")
            open_stem = tag.split(":", 1)[1]
            if open_stem in seen:
                raise ReportError(f"two regions named {open_stem!r}")
            seen.add(open_stem)
    if open_stem is not None:
        raise ReportError(f"region {open_stem!r} is not closed")


def _shown(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(BENCH_DIR.parent))
    except ValueError:
        return str(path)


def regenerate(text: str, results_dir: Path) -> tuple[str, list[str], list[str]]:
    """(new text, stems rendered, stems skipped for want of JSON)."""
    check_markers(text)
    done, skipped = [], []

    def sub(m: re.Match) -> str:
        stem = m.group("stem")
        path = results_dir / f"{stem}.json"
        if not path.exists():
            skipped.append(stem)
            return m.group(0)
        try:
            rec = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ReportError(f"{path}: not valid JSON ({e})") from e
        done.append(stem)
        return f"<!-- generated:{stem} -->\n{render(rec, stem, _shown(path))}\n<!-- /generated -->"

    new = REGION.sub(sub, text)
    orphans = sorted(p.stem for p in results_dir.glob("*.json") if p.stem not in done)
    if orphans:
        raise ReportError(
            f"results without a region in the report: {', '.join(orphans)} "
            "(add '<!-- generated:STEM -->' ... '<!-- /generated -->' where it belongs)"
        )
    return new, done, skipped


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if the report is out of date")
    ap.add_argument("--report", type=Path, default=BENCH_DIR / "RESULTS.md")
    ap.add_argument("--results-dir", type=Path, default=BENCH_DIR / "results")
    args = ap.parse_args(argv)
    text = args.report.read_text()
    try:
        new, done, skipped = regenerate(text, args.results_dir)
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for stem in skipped:
        print(f"skipped {stem}: no {args.results_dir.name}/{stem}.json yet (its region is kept as written)")
    if new == text:
        print(f"{args.report.name} is up to date ({len(done)} generated region(s))")
        return 0
    if args.check:
        diff = difflib.unified_diff(text.splitlines(), new.splitlines(), str(args.report), "generated", lineterm="")
        print("\n".join(diff))
        print(f"error: {args.report.name} differs from its results; run: python benchmarks/report.py", file=sys.stderr)
        return 1
    args.report.write_text(new)
    print(f"rewrote {len(done)} region(s) of {args.report.name}: {', '.join(done)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
