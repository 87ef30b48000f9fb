"""Env-steps per second of the batched training backend against the BlueSky-backed vector env.

    python experiments/bench_fastsim.py                      # 8, 32 and 128 fast envs vs 2 BlueSky workers, 2000 s each
    python experiments/bench_fastsim.py --horizon 4096 --out bench.json
    python experiments/bench_fastsim.py --skip-bluesky --policy checkpoints/transformer-1/policy.safetensors
    python experiments/bench_fastsim.py --skip-bluesky --case a     # an evaluation case's routes and turns

Both run the training sector (or ``--case``) from reset with a uniform random policy in the loop (no network): each
environment is stepped ``--horizon`` seconds, so both see the same traffic density per env-step (the
aircraft rows per env-step are printed to show it); the fast backend is also timed over the BlueSky run's
number of env-steps. Only the step loop is timed (not BlueSky's start or the first reset); the fast runs
are the best of ``--repeats`` (they take seconds, and a shared machine's load comes and goes). The projection is
the paper's rollout, 200 updates x 8 envs x 4096 s, at the measured rate: environment only, the policy's
forward pass is separate. With ``--policy``, the trainer's own rollout loop (`train.collect`: that policy's
forward pass, the fast backend's step, the rollout store) also runs for ``--horizon`` steps, and the share
of its time spent in the backend's step is printed: what a faster backend could still save in training.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

from marl_sa.core import airspace
from marl_sa.core.episode import EpisodeRules
from marl_sa.envs.fastsim import FastVectorEnv
from marl_sa.envs.types import EnvConfig
from marl_sa.envs.vector import VectorEnv

PAPER_ENV_STEPS = 200 * 8 * 4096  # updates x environments x seconds per rollout


def bench_config(case: str) -> EnvConfig:
    """The case's environment as training and evaluation fly it (case c with its early termination)."""
    return EnvConfig(case=case, rules=EpisodeRules(
        remove_stopped_in_los=case in airspace.EARLY_TERMINATION_CASES))


def cpu_s(pids) -> float:
    """CPU seconds (user + system) used so far by this process and the processes ``pids``."""
    total = time.process_time()
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
    return total


def run(env, n_steps: int, seed: int) -> dict:
    """Step ``env`` ``n_steps`` times with uniform random actions; time the loop only, in wall and CPU seconds
    (the CPU of this process and of the env's workers: a shared machine's load moves the one, not the other)."""
    rng = np.random.default_rng(seed)
    batch = env.reset()
    rows = episodes = 0
    c0, t0 = cpu_s(env.pids), time.perf_counter()
    for _ in range(n_steps):
        out = env.step(rng.integers(0, 3, size=len(batch.callsigns)))
        batch = out.batch
        rows += len(batch.callsigns)
        episodes += len(out.episodes)
    wall_s, cpu = time.perf_counter() - t0, cpu_s(env.pids) - c0
    env_steps = n_steps * env.n_envs
    return dict(n_envs=env.n_envs, processes=1 + len(env.pids), steps=n_steps, env_steps=env_steps, wall_s=wall_s,
                cpu_s=cpu, env_steps_per_s=env_steps / wall_s, env_steps_per_cpu_s=env_steps / cpu,
                rows_per_env_step=rows / env_steps, episodes=episodes)


class _TimedSteps:
    """The env, with the time spent in its step() added up."""

    def __init__(self, env):
        self.env, self.step_s = env, 0.0

    def step(self, actions):
        t0 = time.perf_counter()
        out = self.env.step(actions)
        self.step_s += time.perf_counter() - t0
        return out


def rollout_share(args, n_envs: int) -> dict:
    """Seconds per step of train.collect and of the backend's step inside it (the run with the fastest step),
    and the aircraft rows (transitions) per step."""
    import torch

    from marl_sa.rl import checkpoint, train

    torch.set_num_threads(1)
    model, _, _ = checkpoint.load_policy(args.policy)
    best = None
    for k in range(args.repeats):
        env = FastVectorEnv(n_envs, args.seed + k, bench_config(args.case))
        batch = train.collect(env, env.reset(), model, 100, train.Rollout(), [])  # into traffic first
        timed, rollout = _TimedSteps(env), train.Rollout()
        t0 = time.perf_counter()
        train.collect(timed, batch, model, args.horizon, rollout, [])
        run_s = dict(n_envs=n_envs, step_s=(time.perf_counter() - t0) / args.horizon, env_s=timed.step_s / args.horizon,
                     rows_per_step=sum(len(s["keys"]) for s in rollout.steps) / args.horizon)
        best = run_s if best is None or run_s["step_s"] < best["step_s"] else best
    return best


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fast-envs", type=int, nargs="+", default=[8, 32, 128],
                        help="fast-backend environment counts to time (default 8 32 128; 8 is the paper's)")
    parser.add_argument("--bluesky-envs", type=int, default=2, help="BlueSky workers (one process each)")
    parser.add_argument("--horizon", type=int, default=2000, help="seconds each environment is stepped")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--case", default="training", choices=airspace.CASES,
                        help="airspace case (default training; c with its early termination)")
    parser.add_argument("--repeats", type=int, default=3, help="fast runs to take the best of")
    parser.add_argument("--skip-bluesky", action="store_true", help="time the fast backend only")
    parser.add_argument("--workdir", default=None, help="BlueSky workdir (default: a temporary folder)")
    parser.add_argument("--out", default=None, help="also write the results as JSON here")
    parser.add_argument("--policy", default=None, help="also time the trainer's rollout with this policy in the loop")
    args = parser.parse_args(argv)
    if min(args.fast_envs) < 1 or args.horizon < 1 or args.repeats < 1:
        parser.error("--fast-envs, --horizon and --repeats must be positive")

    config = bench_config(args.case)

    def fast(n_envs, n_steps):
        runs = [run(FastVectorEnv(n_envs, args.seed, config), n_steps, args.seed) for _ in range(args.repeats)]
        return max(runs, key=lambda r: r["env_steps_per_s"])

    results = {f"fast, {e} envs": fast(e, args.horizon) for e in args.fast_envs}
    first = args.fast_envs[0]
    if not args.skip_bluesky:
        with tempfile.TemporaryDirectory() as tmp, \
                VectorEnv(args.bluesky_envs, args.seed, config, workdir=args.workdir or tmp) as env:
            results["bluesky"] = run(env, args.horizon, args.seed)
        results[f"fast, {first} envs, BlueSky's env-steps"] = fast(first, results["bluesky"]["env_steps"] // first)

    print(f"CPU cores {os.cpu_count()}, load average {os.getloadavg()[0]:.2f} at the end\n")
    print("| backend | envs | processes | steps | env-steps | wall s | env-steps/s | CPU s | env-steps per CPU s "
          "| aircraft rows per env-step |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, r in results.items():
        print(f"| {name} | {r['n_envs']} | {r['processes']} | {r['steps']} | {r['env_steps']} | {r['wall_s']:.2f} | "
              f"{r['env_steps_per_s']:.0f} | {r['cpu_s']:.2f} | {r['env_steps_per_cpu_s']:.0f} | "
              f"{r['rows_per_env_step']:.2f} |")
    if "bluesky" in results:
        blue = results["bluesky"]["env_steps_per_s"]
        print()
        for e in args.fast_envs:
            r = results[f"fast, {e} envs"]
            r["ratio"] = r["env_steps_per_s"] / blue
            r["ratio_cpu"] = r["env_steps_per_cpu_s"] / results["bluesky"]["env_steps_per_cpu_s"]
            print(f"fast ({e} envs) / BlueSky ({args.bluesky_envs} workers), env-steps/s: {r['ratio']:.1f} x "
                  f"(target >= 50 x); per CPU second: {r['ratio_cpu']:.1f} x")
        same = results[f"fast, {first} envs, BlueSky's env-steps"]["env_steps_per_s"] / blue
        results["ratio_same_env_steps"] = same
        print(f"fast ({first} envs) over BlueSky's env-steps (the same traffic per env-step): {same:.1f} x "
              f"(BlueSky's workers run on {args.bluesky_envs} cores at once, the fast backend on one)")
    rate = results[f"fast, {first} envs"]
    projected_s = PAPER_ENV_STEPS / rate["env_steps_per_s"]
    results["paper_rollout_projected_s"] = projected_s
    line = (f"paper's rollout, 200 x 8 x 4096 s = {PAPER_ENV_STEPS:,} env-steps: {projected_s / 60:.1f} min "
            f"with the fast backend at {first} envs")
    if "bluesky" in results:
        line += f", {PAPER_ENV_STEPS / results['bluesky']['env_steps_per_s'] / 3600:.1f} h with BlueSky"
    print(line + " (environment only; the policy's forward pass is separate)")
    if args.policy:
        print(f"\ntrainer's rollout (train.collect, {args.policy} in the loop, 1 torch thread, "
              f"best of {args.repeats}):")
        print("| envs | ms per step | of which the backend's step | transitions per step | us per transition |")
        print("| --- | --- | --- | --- | --- |")
        for e in args.fast_envs:
            r = results[f"rollout, {e} envs"] = rollout_share(args, e)
            print(f"| {e} | {1e3 * r['step_s']:.2f} | {1e3 * r['env_s']:.2f} ({100 * r['env_s'] / r['step_s']:.0f}%) | "
                  f"{r['rows_per_step']:.1f} | {1e6 * r['step_s'] / r['rows_per_step']:.1f} |")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(results, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
