"""``make demo``: the shipped policy against no advisories on case-(a) episodes, in BlueSky.

Replays a small set of the paper's case (a) (three routes merging) through the MARLSA plugin, once with
the shipped 1-layer transformer advising and once with no advisories, prints the results table and draws
the episode where the policy's help is largest. Without a shipped checkpoint it evaluates ``none`` alone.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from pathlib import Path

from marl_sa.resources import default_policy

SHIPPED = default_policy()


def _run(*args: str) -> None:
    cmd = [sys.executable, "-m", *args]
    print("$ python -m", " ".join(args), flush=True)
    subprocess.run(cmd, check=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m marl_sa.demo", description=__doc__)
    p.add_argument("--episodes", type=int, default=6, help="case (a) episodes (default 6)")
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    out = Path(args.out)
    policies = [str(SHIPPED.with_suffix(".safetensors")), "none"] if SHIPPED.with_suffix(".safetensors").exists() \
        else ["none"]
    _run("marl_sa.evaluate", "--policy", *policies, "--cases", "a", "--episodes", str(args.episodes),
         "--seed", str(args.seed), "--out", str(out), "--workers", str(args.workers))
    print((out / "summary.md").read_text())

    with open(out / "episodes.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["status"] == "ok"]
    if not rows:
        print("no episode finished: nothing to draw", file=sys.stderr)
        return 1
    # The episode where no advisories lose separation the longest shows what the policy is for.
    baseline = [r for r in rows if r["policy"] == "none"]
    worst = max(baseline, key=lambda r: float(r["los_time_s"]))
    tags = sorted({r["policy"] for r in rows})
    for tag in tags:
        png = out / f"episode_{worst['scenario']}_{tag}.png"
        _run("marl_sa.plots", "episode", str(out), worst["scenario"], "--policy", tag, "--out", str(png))
        print(f"picture: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
