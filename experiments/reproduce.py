"""Reproduce the paper's experiments: train every config, evaluate, write the results table and curves.

    python experiments/reproduce.py [--configs experiments/configs/*.json] [--scale paper|reduced]
        [--backend fast|bluesky] [--episodes 1000] [--out runs/reproduce]

Each config (one JSON per run, a ``python -m marl_sa.train --config`` file: the recipe,
``configs/recipe.json``, with the run's policy, layers and seed) is trained with ``python -m marl_sa.train
--config`` into OUT/<config name> (resumed if it was interrupted). The runs of one configuration
(``transformer-1-s0``, ``-s1``, ``-s2``) become one column of the results table, their seeds pooled as in the
paper's table: every policy is evaluated with ``python -m marl_sa.evaluate --seeds`` on the same episodes of
cases a, b, c and the training sector beside the ``none`` and ``mvp`` baselines, on the fast backend with
its BlueSky cross-check; ``mvp``, BlueSky's own resolution, flies in BlueSky into the same table. The paper's results
table (tab:model-safety) is written to OUT/evaluate/summary.md and its training-curves figure
(fig:training-metrics, the seeds of a configuration as mean, min-max band and EMA) to OUT/curves.png.
``--scale reduced`` overrides updates/envs/horizon with a smaller budget (``REDUCED``) for a quick pass.
"""

from __future__ import annotations

import argparse
import glob
import re
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REDUCED = {"updates": 60, "envs": 8, "horizon": 1024}
SEEDED_RUN = re.compile(r"(.*)-s(\d+)")


def run(*args: str) -> None:
    print("$", " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m", *args], check=True)


def columns_of(runs: list[Path]) -> tuple[list[str], list[str]]:
    """``--policy`` entries and ``--seeds`` for the trained runs: ``NAME-sK`` folders of one NAME with the
    same seeds as every other NAME become ``NAME=OUT/NAME-s{seed}/policy.safetensors``; anything else is a
    column of its own."""
    groups: dict[str, list[str]] = {}
    for r in runs:
        seeded = SEEDED_RUN.fullmatch(r.name)
        name, seed = (seeded[1], seeded[2]) if seeded else (r.name, "")
        groups.setdefault(name, []).append(seed)
    seed_sets = {tuple(sorted(v)) for v in groups.values()}
    if len(seed_sets) == 1 and "" not in next(iter(seed_sets)):
        seeds = list(next(iter(seed_sets)))
        return [f"{name}={runs[0].parent / (name + '-s{seed}') / 'policy.safetensors'}" for name in groups], seeds
    return [f"{r.name}={r / 'policy.safetensors'}" for r in runs], []


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=sorted(glob.glob(str(HERE / "configs" / "*-s[0-9].json"))))
    p.add_argument("--scale", choices=("paper", "reduced"), default="paper")
    p.add_argument("--backend", choices=("fast", "bluesky"), default="fast",
                   help="training and evaluation backend (fast: its evaluation replays a sample in BlueSky)")
    p.add_argument("--episodes", type=int, default=1000, help="evaluation episodes per case")
    p.add_argument("--cases", default="a,b,c,training")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--out", default="runs/reproduce")
    args = p.parse_args(argv)
    out = Path(args.out)
    runs = []
    for path in args.configs:
        name = Path(path).stem
        run_dir = out / name
        # The trainer reads the whole file (an unknown key is its error); --scale and --backend lie over it.
        train = ["marl_sa.train", "--config", str(path), "--backend", args.backend, "--out", str(run_dir)]
        if args.scale == "reduced":
            train += [f"--{k}={v}" for k, v in REDUCED.items()]
        if (run_dir / "checkpoint_last.safetensors").exists():
            train.append("--resume")
        if not (run_dir / "policy.safetensors").exists():
            run(*train)
        runs.append(run_dir)
    run("marl_sa.plots", "curves", *map(str, runs), "--out", str(out / "curves.png"))
    columns, seeds = columns_of(runs)
    evaluate = ["marl_sa.evaluate", "--cases", args.cases, "--episodes", str(args.episodes), "--seed", "0",
                "--out", str(out / "evaluate")] + (["--workers", str(args.workers)] if args.workers else [])
    run(*evaluate, "--policy", *columns, "none", "--backend", args.backend,
        *(["--seeds", ",".join(seeds)] if seeds else []))
    # mvp is BlueSky's own resolution: it flies in BlueSky, into the same table.
    run(*evaluate, "--policy", "mvp", "--backend", "bluesky")
    print((out / "evaluate" / "summary.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
