"""The reproduction's targets (issue 17) read off an evaluation folder: each case, each weight seed, the mean.

    python experiments/targets.py experiments/results/recipe --policy transformer-1
    python experiments/targets.py runs/eval --policy transformer-1 --actions sampled

For every case in DIR/episodes.csv (ok rows of ``--policy`` with ``--actions``; a baseline's rows have none):
episodes, weight seeds, and per seed and over the seeds (the mean of the seeds' means, as the paper's table
averages its seeds) NMACs per episode, speed adherence, LoS seconds, the share of aircraft removed at their
ETA + 20 min and the share of aircraft-seconds hovering, each against its target. The paper's lambda-return
target is a training number: `plots curves` and the runs' metrics.csv show it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

# column, label, target, whether larger is better
TARGETS = (("nmacs", "NMACs / episode", 0.01, False), ("speed_adherence", "speed adherence", 0.70, True),
           ("los_time_s", "LoS (s)", 700.0, False), ("eta_share", "ETA removals / aircraft", 0.05, False),
           ("hover_share", "hover share", None, False))


def table(rows: pd.DataFrame) -> pd.DataFrame:
    """One row per (case, seed) and per case over its seeds ("mean"), with the episodes behind each."""
    rows = rows.assign(eta_share=rows["removed_eta"] / rows["aircraft"].where(rows["aircraft"] > 0))
    columns = [c for c, *_ in TARGETS]
    per_seed = rows.groupby(["case", "weights_seed"])[columns].mean()
    per_seed["episodes"] = rows.groupby(["case", "weights_seed"]).size()
    over = per_seed.groupby(level="case")[columns].mean()
    over["episodes"] = per_seed.groupby(level="case")["episodes"].sum()
    over.index = pd.MultiIndex.from_tuples([(case, "mean") for case in over.index], names=per_seed.index.names)
    return pd.concat([per_seed, over]).sort_index()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folder", type=Path)
    p.add_argument("--policy", required=True)
    p.add_argument("--actions", default="greedy", choices=("greedy", "sampled"))
    args = p.parse_args(argv)
    csv_path = args.folder / "episodes.csv"
    if not csv_path.is_file():
        p.error(f"{csv_path} does not exist: give an evaluation folder")
    rows = pd.read_csv(csv_path, dtype={"weights_seed": str}, keep_default_na=False, na_values=[""])
    # A baseline's rows have no actions column value: it chooses no advisories.
    actions = rows["actions"].fillna("")
    rows = rows[(rows["policy"] == args.policy) & (rows["status"] == "ok") & actions.isin([args.actions, ""])]
    if rows.empty:
        p.error(f"no ok {args.actions} rows of policy {args.policy!r} in {csv_path}")
    rows = rows.assign(weights_seed=rows["weights_seed"].fillna("-"))
    t = table(rows)
    print(f"{args.policy}, {args.actions}, {csv_path}: per case and weight seed, then the mean of the seeds")
    print("| case | seed | episodes | " + " | ".join(label for _, label, *_ in TARGETS) + " |")
    print("| --- | --- | ---: | " + " | ".join("---:" for _ in TARGETS) + " |")
    for (case, seed), r in t.iterrows():
        cells = []
        for column, _, target, larger in TARGETS:
            met = "" if target is None or seed != "mean" else (
                " (met)" if (r[column] >= target if larger else r[column] <= target) else " (not met)")
            cells.append(f"{r[column]:.0f}{met}" if column == "los_time_s" else f"{r[column]:.3f}{met}")
        print(f"| {case} | {seed} | {int(r['episodes'])} | " + " | ".join(cells) + " |")
    print("targets: " + ", ".join(f"{label} {'>=' if larger else '<='} {target:g}"
                                  for _, label, target, larger in TARGETS if target is not None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
