"""Reproduce the paper's experiments: train every config, evaluate, write the results table and curves.

    python experiments/reproduce.py [--configs experiments/configs/*.json] [--scale paper|reduced]
        [--backend fast|bluesky] [--episodes 1000] [--out runs/reproduce]

Each config (one JSON per run, a ``python -m marl_sa.train --config`` file: policy, layers, seed,
updates, envs, horizon and any other setting of the trainer) is trained with
``python -m marl_sa.train --config`` into OUT/<config name> (resumed if it was interrupted), then every trained
policy is evaluated in BlueSky with ``python -m marl_sa.evaluate`` on cases a, b, c and the training
sector beside the ``none`` and ``mvp`` baselines; the paper's results table (tab:model-safety) is written
to OUT/evaluate/summary.md and its training-curves figure (fig:training-metrics) to OUT/curves.png.
``--scale reduced`` overrides updates/envs/horizon with a smaller budget (``REDUCED``) for a quick pass.
"""

from __future__ import annotations

import argparse
import glob
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REDUCED = {"updates": 60, "envs": 8, "horizon": 1024}


def run(*args: str) -> None:
    print("$", " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m", *args], check=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=sorted(glob.glob(str(HERE / "configs" / "*-s[0-9].json"))))
    p.add_argument("--scale", choices=("paper", "reduced"), default="paper")
    p.add_argument("--backend", choices=("fast", "bluesky"), default="fast")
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
    policies = [f"{r.name}={r / 'policy.safetensors'}" for r in runs] + ["none", "mvp"]
    evaluate = ["marl_sa.evaluate", "--policy", *policies, "--cases", args.cases,
                "--episodes", str(args.episodes), "--seed", "0", "--out", str(out / "evaluate")]
    if args.workers:
        evaluate += ["--workers", str(args.workers)]
    run(*evaluate)
    print((out / "evaluate" / "summary.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
