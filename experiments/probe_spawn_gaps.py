"""Do a policy's NMACs follow near-simultaneous first spawns? An evaluation's episodes, binned by the gap.

    python experiments/probe_spawn_gaps.py EVAL_DIR [--case a] [--policy NAME] [--weights-seed 0]

In cases a and b every aircraft wants 110 kt, and each route's first aircraft spawns U(0, 60) s into the
episode with nobody ahead of it. Two routes' first aircraft that spawn a few seconds apart are then in
mirror-image states at the merge or the crossing, and a greedy policy gives both the same advisory. For every
row of EVAL_DIR/episodes.csv (status ok, fast or BlueSky) the probe rebuilds the episode's plan from its case,
seed and index (airspace.plan_episode), takes the smallest gap between two routes' first spawns, and prints,
per gap bin, the episodes, those with an NMAC, and that share. An episode whose aircraft all fly one route has
no gap and is counted in the last bin.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import pandas as pd

from marl_sa.core import airspace

BIN_EDGES_S = (0.0, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0, math.inf)


def first_spawn_gap_s(plan: airspace.EpisodePlan) -> float:
    """The smallest gap (s) between two routes' first spawns; inf when only one route has traffic."""
    first: dict[int, float] = {}
    for f in plan.flights:
        first[f.route_index] = min(first.get(f.route_index, math.inf), f.spawn_time_s)
    times = sorted(first.values())
    return min((b - a for a, b in zip(times, times[1:], strict=False)), default=math.inf)


def gap_table(rows: pd.DataFrame) -> pd.DataFrame:
    """Per gap bin: episodes, episodes with an NMAC, their share. ``rows`` has columns gap_s and nmacs."""
    # Right-open bins, so the last one takes inf (a one-route episode) only once it is clipped to a finite gap.
    bins = pd.cut(rows["gap_s"].clip(upper=1e9), list(BIN_EDGES_S), right=False)
    grouped = (rows["nmacs"] > 0).groupby(bins, observed=False)
    table = pd.DataFrame({"episodes": grouped.size(), "with_nmac": grouped.sum()})
    table["share"] = table["with_nmac"] / table["episodes"].where(table["episodes"] > 0)
    return table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("eval_dir", type=Path, help="an evaluation's --out folder (holds episodes.csv)")
    ap.add_argument("--case", default="a", choices=("a", "b"), help="the structured case to read (default a)")
    ap.add_argument("--policy", help="the policy column to read (default: the only one)")
    ap.add_argument("--weights-seed", type=int, help="the weights seed to read (default: every one)")
    args = ap.parse_args(argv)
    path = args.eval_dir / "episodes.csv"
    if not path.is_file():
        ap.error(f"{path} does not exist: give an evaluation's --out folder")
    rows = pd.read_csv(path)
    rows = rows[(rows["status"] == "ok") & (rows["case"] == args.case)]
    policies = sorted(rows["policy"].unique())
    if args.policy is None and len(policies) > 1:
        ap.error(f"{path} holds several policies ({', '.join(policies)}): name one with --policy")
    if args.policy is not None:
        rows = rows[rows["policy"] == args.policy]
    if args.weights_seed is not None:
        rows = rows[rows["weights_seed"] == args.weights_seed]
    if rows.empty:
        ap.error(f"no ok rows of case {args.case} for that policy and weights seed in {path}")
    rows = rows.assign(gap_s=[first_spawn_gap_s(airspace.plan_episode(args.case, int(s), int(i)))
                              for s, i in zip(rows["seed"], rows["index"], strict=True)])
    for seed, part in rows.groupby("weights_seed", dropna=False):
        label = "-" if pd.isna(seed) else int(seed)
        print(f"weights seed {label}: {len(part)} episodes of case {args.case}, "
              f"{int((part['nmacs'] > 0).sum())} with an NMAC")
        print(gap_table(part).to_string(float_format=lambda v: f"{v:.3f}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
