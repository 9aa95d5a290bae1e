"""``dwmp dataset info`` and ``dwmp dataset validate``: what a dataset holds, and what is wrong with it.

Validation reads the parquet files directly (never the frame cache) so that it also works on a
dataset the sampler would refuse.
"""

from __future__ import annotations

import hashlib
import io
from collections import Counter, defaultdict
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from dwmp_data.episodes import PHASES, import_record
from dwmp_data.errors import DatasetError
from dwmp_data.features import DEPTH_KEY, DONE_KEY, FLOAT_KEYS, META_COLUMNS
from dwmp_data.lerobot_io import check_schema, column_numpy, data_files, episode_table, read_info
from dwmp_data.rollout import is_clean_success
from dwmp_data.sim.contacts import contact_breakdown, events_from_json
from dwmp_data.sim.env import OUTCOMES
from dwmp_data.sim.scenes import FAMILIES, SPLITS
from dwmp_data.spec import DEPTH_FAR


def disk_size(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def dataset_info(path: Path) -> dict:
    path = Path(path)
    info = read_info(path)
    eps = episode_table(path)
    fams: dict[str, dict] = defaultdict(lambda: {"episodes": 0, "frames": 0, "clean_success": 0, "success": 0, "contact": 0})
    for r in eps:
        f = fams[r.get("family") or "?"]
        f["episodes"] += 1
        f["frames"] += r["length"]
        f["clean_success"] += is_clean_success(r.get("outcome"), r.get("contact_steps"))
        f["success"] += r.get("outcome") == "success"
        f["contact"] += (r.get("contact_steps") or 0) > 0
    families = {
        k: {**v, **{f"{c}_rate": v[c] / v["episodes"] for c in ("clean_success", "success", "contact")}} for k, v in fams.items()
    }
    contacts = {
        k: contact_breakdown(events_from_json(r.get("contacts")) for r in eps if (r.get("family") or "?") == k) for k in fams
    }
    return {
        "path": str(path),
        "substitutions": substitution_summary(eps),
        "fps": info.get("fps"),
        "robot_type": info.get("robot_type"),
        "episodes": len(eps),
        "frames": sum(r["length"] for r in eps),
        "families": families,
        "contacts": contacts,  # per family: which robot bodies touched which obstacles, in how many episodes
        "phases": dict(Counter(r.get("phase") for r in eps)),
        "splits": dict(Counter(r.get("split") for r in eps)),
        "features": {k: {"dtype": v["dtype"], "shape": list(v["shape"])} for k, v in info["features"].items()},
        "size_bytes": disk_size(path),
    }


def substitution_summary(rows: list[dict]) -> dict[str, dict[str, int]]:
    """slot -> {what stood in for it: episodes}, over the imported episodes that record it."""
    out: dict[str, Counter] = defaultdict(Counter)
    for r in rows:
        for slot, source in ((import_record(r.get("settings")) or {}).get("substitutions") or {}).items():
            out[slot][source] += 1
    return {k: dict(v) for k, v in sorted(out.items())}


def episode_info(path: Path, episode: int) -> dict:
    """One episode's metadata row (:func:`~dwmp_data.lerobot_io.episode_table`), its contacts as a
    list of event dicts (None when the dataset predates them)."""
    rows = {r["episode_index"]: r for r in episode_table(Path(path))}
    if episode not in rows:
        held = f"episodes 0..{len(rows) - 1}" if rows else "no episodes"
        raise DatasetError(f"{path} has no episode {episode} (it holds {held})")
    row = dict(rows[episode])
    text = row.get("contacts")
    row["contacts"] = None if text is None else [asdict(e) for e in events_from_json(text)]
    row["import"] = import_record(row.get("settings"))
    return row


def content_hash(path: Path) -> str:
    """sha256 over every column's values in global frame order: equal data, equal hash, however the
    frames are split into files (a resumed collection equals an uninterrupted one)."""
    files = []
    for f in data_files(path):
        idx = pq.read_table(f, columns=["index"]).column("index").to_numpy()
        files.append((int(idx.min()) if len(idx) else 0, f))
    hashers: dict[str, hashlib._Hash] = {}
    for _, f in sorted(files):
        t = pq.read_table(f)
        t = t.take(np.argsort(t.column("index").to_numpy(), kind="stable"))
        for name in t.column_names:
            h = hashers.setdefault(name, hashlib.sha256())
            col = t.column(name).combine_chunks()
            if name == DEPTH_KEY:
                for b in col.field("bytes").to_pylist():
                    h.update(len(b).to_bytes(8, "little") + b)
            elif col.type == "string" or str(col.type) in ("string", "large_string"):
                for v in col.to_pylist():
                    e = (v or "").encode()
                    h.update(len(e).to_bytes(8, "little") + e)
            else:
                h.update(np.ascontiguousarray(column_numpy(col)).tobytes())
    total = hashlib.sha256()
    for name in sorted(hashers):
        total.update(name.encode() + hashers[name].digest())
    return total.hexdigest()


def _depth_max(col) -> tuple[int, int]:
    from PIL import Image

    mx, bad = 0, 0
    for b in col.combine_chunks().field("bytes").to_pylist():
        try:
            a = np.asarray(Image.open(io.BytesIO(b)))
        except Exception:
            bad += 1
            continue
        mx = max(mx, int(a.max()))
    return mx, bad


def validate(path: Path, max_problems: int = 50) -> list[str]:
    """A readable list of problems; empty when the dataset is sound."""
    path = Path(path)
    problems: list[str] = []

    def bad(msg: str) -> None:
        if len(problems) < max_problems:
            problems.append(msg)

    try:
        info = read_info(path)
        check_schema(path)
    except DatasetError as e:
        return [str(e)]
    fps = info["fps"]
    meta_columns = [c for c in META_COLUMNS if c in info["features"]]  # a dataset may predate LATER_META_COLUMNS
    try:
        files = data_files(path)
    except DatasetError as e:
        return [str(e)]
    ep_frames: dict[int, list[int]] = defaultdict(list)
    meta_values: dict[int, dict] = {}
    total = 0
    for f in files:
        try:
            t = pq.read_table(f)
        except Exception as e:
            bad(f"{f.relative_to(path)}: unreadable parquet ({type(e).__name__}: {str(e)[:120]})")
            continue
        total += t.num_rows
        for k in (k for k in FLOAT_KEYS if k in info["features"]):  # an optional column only where the schema has it
            vals = column_numpy(t.column(k))
            n_bad = int((~np.isfinite(vals)).sum())
            if n_bad:
                bad(f"{f.name}: {k} has {n_bad} NaN/inf value(s)")
        mx, undecodable = _depth_max(t.column(DEPTH_KEY))
        if undecodable:
            bad(f"{f.name}: {undecodable} depth image(s) cannot be decoded")
        if mx > round(DEPTH_FAR * 1000):
            bad(f"{f.name}: depth reaches {mx} mm, beyond the {DEPTH_FAR} m far clip")
        ep = t.column("episode_index").to_numpy()
        fi = t.column("frame_index").to_numpy()
        ts = t.column("timestamp").to_numpy()
        idx = t.column("index").to_numpy()
        off = np.abs(ts - fi / fps)
        if (off > 1e-4).any():
            bad(f"{f.name}: {int((off > 1e-4).sum())} timestamp(s) differ from frame_index/fps (worst {off.max():.4f} s)")
        done = t.column(DONE_KEY).to_numpy(zero_copy_only=False)
        metas = {c: t.column(c).to_pylist() for c in meta_columns}
        for i in range(len(ep)):
            e = int(ep[i])
            ep_frames[e].append((int(idx[i]), int(fi[i]), bool(done[i])))
            row = {c: metas[c][i] for c in meta_columns}
            first = meta_values.setdefault(e, row)
            if row != first:
                bad(f"episode {e}: episode metadata changes within the episode")
                meta_values[e] = row
    if total != info.get("total_frames"):
        bad(f"info.json says {info.get('total_frames')} frames, the data files hold {total}")
    if sorted(ep_frames) != list(range(len(ep_frames))):
        bad(f"episode indices are not contiguous 0..{len(ep_frames) - 1}")
    if len(ep_frames) != info.get("total_episodes"):
        bad(f"info.json says {info.get('total_episodes')} episodes, the data files hold {len(ep_frames)}")
    lengths = _episode_lengths(path, bad)
    next_index = 0
    for e in sorted(ep_frames):
        fr = sorted(ep_frames[e])
        gidx = [g for g, _, _ in fr]
        if [f for _, f, _ in fr] != list(range(len(fr))):
            bad(f"episode {e}: frame_index is not 0..{len(fr) - 1}")
        if gidx != list(range(next_index, next_index + len(fr))):
            bad(f"episode {e}: global indices are not contiguous from {next_index}")
        next_index = gidx[-1] + 1 if gidx else next_index
        if [d for _, _, d in fr] != [False] * (len(fr) - 1) + [True]:
            bad(f"episode {e}: {DONE_KEY} must be true on the last frame only")
        if lengths is not None and lengths.get(e) != len(fr):
            bad(f"episode {e}: meta/episodes says length {lengths.get(e)}, data has {len(fr)} frames")
        m = meta_values.get(e, {})
        missing = [c for c in meta_columns if m.get(c) is None]
        if missing:
            bad(f"episode {e}: metadata missing {missing}")
        if m.get("episode.contacts") is not None:
            try:
                events_from_json(m["episode.contacts"])
            except (ValueError, TypeError) as err:
                bad(f"episode {e}: episode.contacts is not a list of contact events ({type(err).__name__})")
        if m.get("episode.phase") not in PHASES:
            bad(f"episode {e}: phase {m.get('episode.phase')!r} is not one of {PHASES}")
        if m.get("episode.phase") != "real":
            if m.get("episode.family") not in FAMILIES or m.get("episode.split") not in SPLITS:
                bad(f"episode {e}: unknown family/split {m.get('episode.family')!r}/{m.get('episode.split')!r}")
            if m.get("episode.outcome") not in OUTCOMES:
                bad(f"episode {e}: unknown outcome {m.get('episode.outcome')!r}")
    _plan_problems(meta_values, bad)
    return problems


def _plan_problems(meta: dict[int, dict], bad) -> None:
    """What ``collect --resume`` would refuse, found without the run's arguments: a plan index or a
    scene twice (two writers at once, or overlapping collections merged), and episodes that differ
    in whether contact ended them."""
    seen_index: dict[int, int] = {}
    seen_scene: dict[tuple, int] = {}
    for e in sorted(meta):
        m = meta[e]
        i = m.get("episode.plan_index")
        if i is None or i < 0:
            continue  # imported or merged from elsewhere: no plan to be consistent with
        if i in seen_index:
            bad(f"episode {e}: plan index {i} appears twice (also episode {seen_index[i]}); `--resume` refuses this dataset")
        seen_index.setdefault(i, e)
        scene = tuple(m.get(f"episode.{k}") for k in ("family", "split", "seed", "difficulty"))
        if scene in seen_scene:
            bad(
                f"episode {e}: scene {scene[0]}/{scene[1]} seed {scene[2]} difficulty {scene[3]:g} appears twice "
                f"(also episode {seen_scene[scene]}); `--resume` refuses this dataset"
            )
        seen_scene.setdefault(scene, e)
    flags = {m.get("episode.contact_terminates") for m in meta.values() if m.get("episode.plan_index", -1) >= 0}
    if len(flags - {None}) > 1:
        bad(
            "episodes differ in whether obstacle contact ended them (episode.contact_terminates); `--resume` refuses this dataset"
        )


def _episode_lengths(path: Path, bad) -> dict[int, int] | None:
    files = sorted((path / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        bad("meta/episodes holds no episode metadata")
        return None
    out = {}
    for f in files:
        try:
            t = pq.read_table(f, columns=["episode_index", "length"]).to_pydict()
        except Exception as e:
            bad(f"meta/episodes/{f.parent.name}/{f.name}: unreadable ({type(e).__name__})")
            continue
        out.update(zip(t["episode_index"], t["length"]))
    return out
