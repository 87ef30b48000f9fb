"""A/B arms for the training choices the paper leaves open (experiments/results/open_choices.md).

    python experiments/open_choices.py [--arms base novclip ...] [--seeds 0 1] [--parallel 2]
        [--updates 60 --envs 8 --horizon 1024] [--out runs/open-choices]

Each arm is the paper's method (its hyperparameter table, feature |cas - desired|, reward form, -100 NMAC)
with one open choice set otherwise; every arm trains each seed on the fast backend at one fixed budget,
`--parallel` runs at a time at one torch thread each. A run already in OUT is resumed (`--resume`), a
finished one skipped, so the command can be given again after any interruption. Each run's
config.json and metrics.csv are in OUT/<arm>-s<seed>/. ``--report`` trains nothing: it prints each arm's
training curve over its last updates (mean over updates 51-60, then mean and min-max over the seeds).
"""

from __future__ import annotations

import argparse
import csv
import math
import subprocess
import sys
import time
from pathlib import Path

# One flag set per arm, against the defaults of `python -m marl_sa.train` (the paper's values and this
# project's first readings of what the paper leaves open).
ARMS: dict[str, list[str]] = {
    "base": [],
    "novclip": ["--clip-vloss", "false"],
    "vnorm": ["--value-norm", "true"],
    "mb128": ["--num-minibatches", "128"],
    "sepclip": ["--critic-grad", "separate_clip"],
    "detach": ["--critic-grad", "detach"],
    "lrlinear": ["--lr-schedule", "linear"],
    # The remaining choices on top of value normalisation, the best arm of the first round.
    "vnorm-mb128": ["--value-norm", "true", "--num-minibatches", "128"],
    "vnorm-sepclip": ["--value-norm", "true", "--critic-grad", "separate_clip"],
    "vnorm-detach": ["--value-norm", "true", "--critic-grad", "detach"],
    "vnorm-lrlinear": ["--value-norm", "true", "--lr-schedule", "linear"],
    # The third round, on top of the recipe (value normalisation, 128 minibatches an epoch); the last arm is
    # not an open choice but the documented departure, the signed speed deviation, at the same budget.
    "recipe-detach": ["--value-norm", "true", "--num-minibatches", "128", "--critic-grad", "detach"],
    "recipe-sepclip": ["--value-norm", "true", "--num-minibatches", "128", "--critic-grad", "separate_clip"],
    "recipe-lrlinear": ["--value-norm", "true", "--num-minibatches", "128", "--lr-schedule", "linear"],
    "recipe-signed": ["--value-norm", "true", "--num-minibatches", "128", "--signed-speed-deviation"],
    # The fourth round, on top of the recipe: the reward's weights and look-ahead, which the paper does not
    # give. They set what a standoff costs to leave (probe_standoffs.py, results/standoffs/): passing
    # through it is a long loss of separation, each second of which costs up to alpha_conflict + alpha_los.
    "recipe-alpha05": ["--value-norm", "true", "--num-minibatches", "128", "--alpha-conflict", "0.5",
                       "--alpha-los", "0.5"],
    "recipe-alpha025": ["--value-norm", "true", "--num-minibatches", "128", "--alpha-conflict", "0.25",
                        "--alpha-los", "0.25"],
    "recipe-L60": ["--value-norm", "true", "--num-minibatches", "128", "--lookahead-s", "60"],
    # Late training: continuations of the recipe's paper-scale seeds (checkpoints/transformer-1-s<seed>, weights
    # and value-normalisation statistics) under the recipe's reward and under a changed one, run with
    # --updates 30. "{seed}" is the run's seed.
    "late-recipe": ["--value-norm", "true", "--num-minibatches", "128",
                    "--init-from", "checkpoints/transformer-1-s{seed}/policy"],
    "late-alpha05": ["--value-norm", "true", "--num-minibatches", "128", "--alpha-conflict", "0.5",
                     "--alpha-los", "0.5", "--init-from", "checkpoints/transformer-1-s{seed}/policy"],
}


def command(arm: str, seed: int, args: argparse.Namespace) -> list[str]:
    run_dir = Path(args.out) / f"{arm}-s{seed}"
    cmd = [sys.executable, "-m", "marl_sa.train", "--backend", "fast", "--threads", "1", "--out", str(run_dir)]
    if (run_dir / "checkpoint_last.safetensors").exists():
        return [*cmd, "--resume"]
    return [*cmd, "--seed", str(seed), "--updates", str(args.updates), "--envs", str(args.envs),
            "--horizon", str(args.horizon), *(flag.replace("{seed}", str(seed)) for flag in ARMS[arm])]


def finished_updates(run_dir: Path) -> int:
    """Updates in the run's metrics.csv (a run stopped by a signal has a policy too, so that says nothing)."""
    metrics = run_dir / "metrics.csv"
    if not metrics.is_file():
        return 0
    return max(0, sum(1 for line in metrics.read_text().splitlines() if line.strip()) - 1)


# What --report reads off each run's metrics.csv: the column, its label and its format.
REPORT = (("lambda_return", "lambda-return", ".1f"), ("mean_reward", "mean reward", ".3f"),
          ("calibration", "lambda-return / mean reward", ".0f"),
          ("entropy", "entropy", ".2f"), ("speed_adherence", "adherence (rollout)", ".3f"),
          ("hover_share", "hover share", ".3f"), ("nmacs", "NMACs / rollout", ".2f"),
          ("explained_variance", "explained var.", ".2f"), ("update_s", "update s", ".0f"))


def run_summary(run_dir: Path, last: int) -> dict[str, float] | None:
    """Means over the run's last `last` updates of the REPORT columns; None for a run with no rows."""
    path = run_dir / "metrics.csv"
    if not path.is_file():
        return None
    with open(path) as f:
        rows = list(csv.DictReader(f))[-last:]
    if not rows:
        return None
    out = {}
    for key, _, _ in REPORT:
        if key != "calibration":
            values = [float(r[key]) for r in rows if r.get(key, "") != ""]
            out[key] = sum(values) / len(values) if values else math.nan
    # The ratio of the window's means: a per-update ratio blows up in an update whose mean reward is near 0.
    out["calibration"] = out["lambda_return"] / out["mean_reward"] if out["mean_reward"] else math.nan
    out["updates"] = int(rows[-1]["update"])
    return out


def report(args: argparse.Namespace) -> str:
    lines = [f"Mean over each run's last {args.last} updates; per arm the mean over its seeds, [min, max] in brackets.",
             "", "| arm | seeds (updates) | " + " | ".join(label for _, label, _ in REPORT) + " |",
             "| --- | --- |" + " ---: |" * len(REPORT)]
    for arm in args.arms:
        runs = {seed: run_summary(Path(args.out) / f"{arm}-s{seed}", args.last) for seed in args.seeds}
        runs = {seed: r for seed, r in runs.items() if r is not None}
        if not runs:
            continue
        cells = []
        for key, _, fmt in REPORT:
            values = [r[key] for r in runs.values()]
            mean = sum(values) / len(values)
            cells.append(f"{mean:{fmt}} [{min(values):{fmt}}, {max(values):{fmt}}]" if len(values) > 1
                         else f"{mean:{fmt}}")
        seeds = ", ".join(f"{s} ({r['updates']})" for s, r in runs.items())
        lines.append(f"| {arm} | {seeds} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS), metavar="ARM",
                   help=f"the arms to train (default all: {', '.join(ARMS)})")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--parallel", type=int, default=2, help="runs at a time (one torch thread each)")
    p.add_argument("--updates", type=int, default=60)
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--horizon", type=int, default=1024)
    p.add_argument("--out", default="runs/open-choices")
    p.add_argument("--report", action="store_true", help="print the arms' table instead of training")
    p.add_argument("--last", type=int, default=10, help="--report: the updates averaged at each run's end")
    args = p.parse_args(argv)
    if args.parallel < 1 or args.last < 1:
        p.error("--parallel and --last must be at least 1")
    if args.report:
        print(report(args))
        return 0
    queue = [(arm, seed) for arm in args.arms for seed in args.seeds
             if finished_updates(Path(args.out) / f"{arm}-s{seed}") < args.updates]
    running: list[tuple[str, subprocess.Popen]] = []
    failed = []
    while queue or running:
        while queue and len(running) < args.parallel:
            arm, seed = queue.pop(0)
            run_dir = Path(args.out) / f"{arm}-s{seed}"
            run_dir.mkdir(parents=True, exist_ok=True)
            cmd = command(arm, seed, args)
            print("$", " ".join(cmd), flush=True)
            log = open(run_dir / "train.log", "a")
            running.append((run_dir.name, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)))
        time.sleep(5)
        for name, proc in list(running):
            if proc.poll() is not None:
                running.remove((name, proc))
                print(f"{name}: exit {proc.returncode}", flush=True)
                if proc.returncode:
                    failed.append(name)
    if failed:
        print("failed: " + ", ".join(failed) + " (see their train.log)", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
