"""The reproduction's targets (issue 17) read off an evaluation folder: each case, each weight seed, the mean.

    python experiments/targets.py experiments/results/recipe --policy transformer-1
    python experiments/targets.py runs/eval --policy transformer-1 --actions sampled
    python experiments/targets.py experiments/results/recipe --policy transformer-1 \
        --runs checkpoints/transformer-1-s0 checkpoints/transformer-1-s1 checkpoints/transformer-1-s2

For every case in DIR/episodes.csv (ok rows of ``--policy`` with ``--actions``; a baseline's rows have none):
episodes, weight seeds, and per seed and over the seeds (the mean of the seeds' means, as the paper's table
averages its seeds) NMACs per episode, speed adherence, LoS seconds, the share of an episode's aircraft
removed at their ETA + 20 min and the share of its aircraft-seconds hovering (each averaged over episodes,
like the other metrics), each against its target. ``--runs`` adds the
training target: each run's lambda-return at its last update, as it is and as the paper's curves draw it
(EMA 0.05 over the updates, `plots curves`), and the seeds' mean against the paper's range at update 200.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from marl_sa.plots import EMA_ALPHA, ema, read_curves
from marl_sa.usage import UsageError

# column, label, target, how a value meets it (issue 17's targets)
TARGETS = (("nmacs", "NMACs / episode", 0.01, "<="), ("speed_adherence", "speed adherence", 0.70, ">="),
           ("los_time_s", "LoS (s)", 700.0, "<="), ("eta_share", "ETA removals / aircraft", 0.05, "<"),
           ("hover_share", "hover share", None, ""))
MEETS = {"<=": lambda v, t: v <= t, ">=": lambda v, t: v >= t, "<": lambda v, t: v < t}
# The paper's lambda-returns at update 200 (fig:training-metrics): 75-83 across its 1-, 2- and 3-layer
# encoders, 83.1 for the 1-layer one; issue 17's target is the range.
LAMBDA_RETURN_RANGE = (75.0, 83.0)


def lambda_returns(runs: list[Path]) -> list[tuple[str, int, float, float]]:
    """(run, its last update, lambda-return there, its EMA there) for each run folder."""
    out = []
    for run in runs:
        curves = read_curves(run)
        out.append((run.name, int(curves["update"][-1]), float(curves["lambda_return"][-1]),
                    float(ema(curves["lambda_return"], EMA_ALPHA)[-1])))
    return out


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
    p.add_argument("--runs", nargs="*", type=Path, default=[], metavar="RUN",
                   help="training run folders (their metrics.csv) of the policy's seeds")
    args = p.parse_args(argv)
    csv_path = args.folder / "episodes.csv"
    if not csv_path.is_file():
        p.error(f"{csv_path} does not exist: give an evaluation folder")
    rows = pd.read_csv(csv_path, dtype={"weights_seed": str, "actions": str}, keep_default_na=False, na_values=[""])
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
        for column, _, target, op in TARGETS:
            met = "" if target is None or seed != "mean" else (
                " (met)" if MEETS[op](r[column], target) else " (not met)")
            cells.append(f"{r[column]:.0f}{met}" if column == "los_time_s" else f"{r[column]:.3f}{met}")
        print(f"| {case} | {seed} | {int(r['episodes'])} | " + " | ".join(cells) + " |")
    print("targets: " + ", ".join(f"{label} {op} {target:g}" for _, label, target, op in TARGETS if target is not None))
    if args.runs:
        try:
            returns = lambda_returns(args.runs)
        except UsageError as err:
            p.error(str(err))
        low, high = LAMBDA_RETURN_RANGE
        print(f"\n| run | last update | lambda-return | EMA {EMA_ALPHA:g} |\n| --- | ---: | ---: | ---: |")
        for name, update, value, smooth in returns:
            print(f"| {name} | {update} | {value:.1f} | {smooth:.1f} |")
        mean = sum(r[3] for r in returns) / len(returns)
        met = "met" if low <= mean <= high and all(r[1] == 200 for r in returns) else "not met"
        print(f"| mean of {len(returns)} | | {sum(r[2] for r in returns) / len(returns):.1f} | {mean:.1f} ({met}) |")
        print(f"target: the seeds' EMA lambda-return at update 200 within the paper's {low:g}-{high:g} (its 1-, 2- "
              "and 3-layer encoders; 83.1 for the 1-layer one)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
