"""Evaluation episodes per second: the fast backend against the BlueSky path, on the same episodes, one run.

    python experiments/bench_eval.py                                  # 8 case-a episodes on BlueSky, 128 fast
    python experiments/bench_eval.py --fast-episodes 1000 --out runs/bench-eval   # the paper's table size

Both are the real command, ``python -m marl_sa.evaluate``, timed end to end (start-up, the policy's checks,
the workers, summary), with the same ``--workers``: the first ``--episodes`` episodes of ``--case`` (seed
``--seed``) on the BlueSky path, then the first ``--fast-episodes`` of the same set on the fast backend. A
BlueSky episode costs the same alone or beside others, so its rate over a few episodes stands for many; the
fast backend batches its episodes' forward passes, so its rate is measured at the size it is used at. The
episodes both flew must agree on every number the cross-check compares (`crosscheck_mismatches`), or the
benchmark fails; the cross-check inside the runs is off (``--crosscheck 0``), since this comparison is it.
Prints both rates, their ratio (target >= 8x) and the fast run's wall time scaled to 1000 episodes (target
15 min); ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from marl_sa.evaluation.fast import crosscheck_mismatches

TARGET_S = 15 * 60  # 1000 case-(a) episodes
TARGET_EPISODES = 1000


def evaluate(policy: str, case: str, seed: int, episodes: int, backend: str, workers: int, out: Path,
             time_limit_s: float | None = None) -> float:
    """Wall seconds of one ``python -m marl_sa.evaluate`` run; raises if it fails."""
    cmd = [sys.executable, "-m", "marl_sa.evaluate", "--policy", policy, "--cases", case, "--episodes",
           str(episodes), "--seed", str(seed), "--backend", backend, "--workers", str(workers), "--no-tracks",
           "--out", str(out)] + (["--crosscheck", "0"] if backend == "fast" else [])
    if time_limit_s is not None:
        cmd += ["--time-limit", str(time_limit_s)]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall_s = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {done.returncode}:\n{done.stderr[-2000:]}")
    return wall_s


def rows_of(out: Path) -> dict[str, dict]:
    with open(out / "episodes.csv", newline="") as f:
        return {r["scenario"]: r for r in csv.DictReader(f)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="checkpoints/transformer-1", help="what both backends fly (default: the "
                   "shipped 1-layer transformer)")
    p.add_argument("--case", default="a", choices=("a", "b", "c"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=8, help="episodes flown on the BlueSky path")
    p.add_argument("--fast-episodes", type=int, default=128, metavar="N",
                   help="episodes flown on the fast backend, the BlueSky path's among them (at least --episodes)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="simulated seconds per episode (default: evaluate's, each episode to its end)")
    p.add_argument("--out", type=Path, default=None, help="keep the runs' folders here (default: a temporary one)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-eval-") as tmp:
        out = args.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        if args.fast_episodes < args.episodes:
            p.error("--fast-episodes must be at least --episodes: the fast run holds the BlueSky run's episodes")
        result: dict = {"policy": args.policy, "case": args.case, "seed": args.seed, "workers": args.workers}
        for backend, n in (("bluesky", args.episodes), ("fast", args.fast_episodes)):
            wall = evaluate(args.policy, args.case, args.seed, n, backend, args.workers, out / backend,
                            args.time_limit)
            result[backend] = {"episodes": n, "wall_s": round(wall, 1), "episodes_per_s": n / wall}
            print(f"{backend:8s} {n:5d} episodes in {wall:7.1f} s: {n / wall:.3f} episodes/s", flush=True)
        ratio = result["fast"]["episodes_per_s"] / result["bluesky"]["episodes_per_s"]
        at_target = TARGET_EPISODES / result["fast"]["episodes_per_s"]
        result.update(fast_vs_bluesky=ratio, fast_1000_episodes_s=round(at_target, 1))
        print(f"fast vs BlueSky: {ratio:.1f}x the episodes per second (target >= 8x); {TARGET_EPISODES} episodes "
              f"on the fast backend: {at_target / 60:.1f} min at this rate (target {TARGET_S / 60:.0f} min)")
        slow, fast = rows_of(out / "bluesky"), rows_of(out / "fast")
        differ = crosscheck_mismatches([fast[name] for name in slow if name in fast], list(slow.values()))
        differ += [f"{name}: not flown on the fast backend" for name in slow if name not in fast]
        differ += [f"{name}: fast row {r['status']}" for name, r in fast.items() if r["status"] != "ok"]
        result["rows_agree"] = not differ
        print(f"rows: the {len(slow)} episodes both flew " + ("agree on every number the cross-check compares"
                                                              if not differ else f"DISAGREE: {'; '.join(differ[:10])}"))
        if args.json:
            args.json.write_text(json.dumps(result, indent=2) + "\n")
        return 0 if result["rows_agree"] else 1


if __name__ == "__main__":
    sys.exit(main())
