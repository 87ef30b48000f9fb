"""Wall time of a training run so far and projected to its end, from its metrics.csv.

    python experiments/project_paper_run.py runs/paper-full-s0 [--updates 200] [--last 20] [--exclude 3,12]

Each row of metrics.csv gives one update's rollout and PPO-update seconds (the trainer's own clock: BlueSky's
or the fast backend's start and the checkpoint writes are outside it). The projection is the measured total
plus the remaining updates at the median wall time per update of the last ``--last`` measured ones; the
per-transition costs say how much of that follows from the traffic the policy keeps in the sky (transitions
per update). ``--exclude`` leaves out updates whose clock is known to be wrong (the process was paused):
they count at the median of the others.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np


def load(run: Path) -> dict[str, np.ndarray]:
    with open(run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise SystemExit(f"{run}/metrics.csv has no updates yet")
    return {k: np.array([float(r[k]) for r in rows]) for k in ("update", "transitions", "rollout_s", "update_s")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a run directory (with metrics.csv)")
    parser.add_argument("--updates", type=int, default=200, help="updates of the whole run (paper: 200)")
    parser.add_argument("--last", type=int, default=20, help="project from the median of the last N updates")
    parser.add_argument("--exclude", default="", help="comma-separated updates whose wall time is not to be used")
    args = parser.parse_args(argv)
    m = load(args.run)
    excluded = {int(u) for u in args.exclude.split(",") if u.strip()}
    wall = m["rollout_s"] + m["update_s"]
    good = ~np.isin(m["update"], list(excluded))
    if not good.any():
        raise SystemExit("--exclude leaves no update to measure")
    wall_used = np.where(good, wall, np.median(wall[good]))  # an excluded update counts at the median
    n = len(wall)
    recent = wall[good][-args.last:]
    per_update_s = float(np.median(recent))
    remaining = max(args.updates - n, 0)
    total_h = (wall_used.sum() + remaining * per_update_s) / 3600.0
    print(f"{args.run}: {n} updates measured ({len(excluded & set(m['update'].astype(int)))} excluded, counted at "
          f"the median {np.median(wall[good]):.1f} s)")
    print(f"  so far: {wall_used.sum() / 3600.0:.2f} h; {m['transitions'][good].mean():,.0f} transitions per update "
          f"(last {len(recent)}: {m['transitions'][good][-args.last:].mean():,.0f})")
    per_transition = {k: 1e6 * m[k][good].sum() / m["transitions"][good].sum() for k in ("rollout_s", "update_s")}
    print(f"  per transition: rollout {per_transition['rollout_s']:.0f} us, "
          f"PPO update {per_transition['update_s']:.0f} us")
    print(f"  last {len(recent)} updates: median {per_update_s:.1f} s per update")
    print(f"  projected: {total_h:.2f} h for {args.updates} updates ({remaining} more at {per_update_s:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
