"""``dwmp dataset merge``: shards written by ``dwmp collect --shard K/N`` joined into one dataset
with lerobot's own aggregation, after checking that they are one plan's disjoint, contiguous,
finished shares collected with the same settings; in plan order, so the result has the content
hash of the unsharded run."""

from __future__ import annotations

from itertools import pairwise
from pathlib import Path

from dwmp_data.errors import DatasetError, ExistsError
from dwmp_data.lerobot_io.checkpoint import needs_recovery
from dwmp_data.lerobot_io.readers import episode_table
from dwmp_data.lerobot_io.schema import check_schema
from dwmp_data.locks import DirLock, writable_dir

#: What must be the same in every shard: one plan run with one set of settings.
SAME = ("policy_id", "settings", "contact_terminates", "split", "difficulty", "phase")


def _share(path: Path) -> tuple[range, dict]:
    check_schema(path)
    if needs_recovery(path):
        raise DatasetError(f"{path} was not finished (its writer stopped mid-write); finish it with --resume first")
    rows = episode_table(path)
    if not rows:
        raise DatasetError(f"{path} holds no episodes")
    idx = [r.get("plan_index") for r in rows]
    if any(i is None or i < 0 for i in idx):
        raise DatasetError(f"{path} holds episodes no collection plan produced (imported or merged); only shards merge")
    if idx != list(range(idx[0], idx[0] + len(idx))):
        raise DatasetError(f"{path} holds plan items {idx[0]}..{idx[-1]} with gaps or out of order: not a complete shard")
    first = rows[0]
    for r in rows:
        for k in SAME:
            if r.get(k) != first.get(k):
                raise DatasetError(f"{path}: episode {r['episode_index']} differs from episode 0 in {k}")
    return range(idx[0], idx[-1] + 1), first


def merge_shards(out: Path | str, shards: list[Path | str], log=print) -> int:
    """Merge ``shards`` (any order) into the new dataset ``out``; returns its episode count."""
    from lerobot.datasets.aggregate import aggregate_datasets

    out, shards = Path(out), [Path(p) for p in shards]
    if out.exists():
        raise ExistsError(f"{out} already exists; merge into a new directory")
    if len(shards) < 2:
        raise DatasetError("merge needs at least two shards")
    seen = [p.resolve() for p in shards]
    twice = sorted({str(p) for p in seen if seen.count(p) > 1})
    if twice:
        raise DatasetError(f"{twice[0]} is given twice")
    locks = [DirLock(p).acquire() for p in shards]  # no shard may still be written while it is read
    try:
        shares = sorted((_share(p) + (p,) for p in shards), key=lambda s: s[0].start)
        base = shares[0][1]
        for (a, _, pa), (b, meta, pb) in pairwise(shares):
            if b.start != a.stop:
                what = "overlap" if b.start < a.stop else "leave a gap"
                raise DatasetError(f"{pa} (plan items {a.start}..{a.stop - 1}) and {pb} ({b.start}..{b.stop - 1}) {what}")
            for k in SAME:
                if meta.get(k) != base.get(k):
                    raise DatasetError(
                        f"{pb} was collected with another {k} than {shares[0][2]}; these are not one plan's shards"
                    )
        writable_dir(out.parent, f"the merged dataset {out}")
        with DirLock(out):
            log(f"merging {len(shares)} shards (plan items {shares[0][0].start}..{shares[-1][0].stop - 1}) into {out}")
            aggregate_datasets(
                repo_ids=[f"local/{p.name}" for _, _, p in shares],
                aggr_repo_id=f"local/{out.name}",
                roots=[p for _, _, p in shares],
                aggr_root=out,
            )
    finally:
        for lock in locks:
            lock.release()
    return sum(len(r) for r, _, _ in shares)
