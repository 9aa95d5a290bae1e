"""How much of an exploring teacher dataset's executed actions is exploration noise: the squared
difference between the executed joint targets and the exploration-free teacher's labels of the same
states (``dwmp collect --label``), per exploration level, in the normalised units the student's
behaviour-cloning error is logged in (z-scores of the executed actions over the whole dataset).

Why: a student cloning the executed actions must fit this noise or keep it in its error on D_teacher
(only what its observations show of it is predictable: a command burst's effect, once begun); one
cloning the labels need not (level 0's gap is the labeller's float32 round trip).

    python benchmarks/label_noise.py --dataset datasets/local/teacher_lead11_label
"""

from __future__ import annotations

import argparse
from pathlib import Path

import _record
import numpy as np

from dwmp_data.errors import DatasetError
from dwmp_data.features import ACTION_KEY, TEACHER_ACTION_KEY
from dwmp_data.sampler import FrameStore


def label_noise(store: FrameStore) -> dict:
    if TEACHER_ACTION_KEY not in store.arrays:
        raise DatasetError(f"{store.path} stores no {TEACHER_ACTION_KEY}: collect it with `dwmp collect --label teacher`")
    executed = np.asarray(store.arrays[ACTION_KEY], np.float64)
    labels = np.asarray(store.arrays[TEACHER_ACTION_KEY], np.float64)
    std = executed.std(0) + 1e-6
    gap = ((executed - labels) / std) ** 2  # (frames, joints)
    level = np.full(len(executed), -1)
    for row in store.episodes:
        level[row["from"] : row["to"]] = row["exploration"]
    rows = {}
    for lv in sorted(set(level.tolist())):
        m = level == lv
        rows[str(lv)] = {
            "frames": int(m.sum()),
            "episodes": sum(1 for r in store.episodes if r["exploration"] == lv),
            "mse": float(gap[m].mean()),
            "max_abs_rad": float(np.abs(executed[m] - labels[m]).max()),
        }
    return {"dataset": str(store.path), "frames": len(executed), "levels": rows, "mse_all": float(gap.mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True, help="a dataset collected with `dwmp collect --label`")
    _record.add_results_arg(ap, "label_noise")
    args = ap.parse_args()
    clock = _record.start()
    res = label_noise(FrameStore.open(args.dataset))
    for lv, r in res["levels"].items():
        print(f"level {lv}: {r['frames']:,} frames, executed vs label normalised MSE {r['mse']:.4g}")
    print(f"all: {res['mse_all']:.4g}")
    _record.write(args.results, "label_noise", args, res, clock)


if __name__ == "__main__":
    main()
