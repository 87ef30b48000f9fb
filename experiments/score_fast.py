"""Score policies on held-out episodes of a case in the fast backend (marl_sa.envs.fastsim).

    python experiments/score_fast.py RUN_OR_POLICY... [--case training] [--episodes 50] [--seed 0] [--sample]
        [--envs 16] [--out scores.csv]

Each policy flies episodes 0..K-1 of the evaluation set (CASE, SEED): the plans that
``python -m marl_sa.scenarios`` writes and ``python -m marl_sa.evaluate --cases CASE`` replays in BlueSky,
so they are held out from training traffic (another generator stream). The fast backend flies them as
BlueSky does (tests/test_fastsim.py; experiments/results/backend_proof), ``--envs`` at a time from its plan
queue, with case (c)'s early termination in case (c). Actions are the policy's most likely ones, or drawn from
it with ``--sample``. One CSV row per (policy, episode) with the episode metrics, then a summary per policy on
stdout: mean adherence, NMACs, LoS pair-seconds, share of aircraft removed at their ETA deadline, hover share.
"""

from __future__ import annotations

import argparse
import csv
import sys

import numpy as np
import torch

from marl_sa.core import airspace
from marl_sa.core.episode import EpisodeRules
from marl_sa.envs.fastsim import FastVectorEnv
from marl_sa.envs.types import EnvConfig
from marl_sa.rl.checkpoint import CheckpointError, load_policy
from marl_sa.rl.policy import policy_actions

SUMMARY = ("speed_adherence", "nmacs", "los_time_s", "eta_share", "hover_share")


def fly(model, plans: list, n_envs: int, generator: torch.Generator | None, case: str = "training") -> list[dict]:
    """The metrics row of each plan's episode, in plan order: ``n_envs`` episodes at a time from the queue."""
    config = EnvConfig(case=case, rules=EpisodeRules(
        remove_stopped_in_los=case in airspace.EARLY_TERMINATION_CASES))
    env = FastVectorEnv(min(n_envs, len(plans)), 0, config, plans=plans)
    rows: dict[int, dict] = {}
    batch = env.reset()
    while not env.queue_done:
        actions = policy_actions(model, batch.ownship, batch.intruders, batch.mask,
                                 deterministic=generator is None, generator=generator)
        out = env.step(actions)
        rows.update((ep["queue_index"], ep) for ep in out.episodes)
        batch = out.batch
    env.close()
    return [rows[k] for k in range(len(plans))]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policies", nargs="+", metavar="RUN_OR_POLICY")
    p.add_argument("--case", default="training", choices=airspace.CASES, help="airspace case (default training)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0, help="evaluation set seed (default 0)")
    p.add_argument("--envs", type=int, default=16, help="episodes flown at once")
    p.add_argument("--sample", action="store_true", help="draw actions from the policy (seeded) instead of the argmax")
    p.add_argument("--out", default=None, help="per-episode CSV (default: none)")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.envs < 1:
        p.error("--episodes and --envs must be at least 1")
    torch.set_num_threads(1)
    plans = [airspace.plan_episode(args.case, args.seed, i) for i in range(args.episodes)]
    all_rows = []
    print("| policy | episodes | adherence | NMACs | LoS (s) | ETA removals | hover share |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for spec in args.policies:
        try:
            model, _, _ = load_policy(spec)
        except CheckpointError as err:
            print(f"error: {spec}: {err}", file=sys.stderr)
            return 1
        generator = torch.Generator().manual_seed(args.seed) if args.sample else None
        rows = fly(model.eval(), plans, args.envs, generator, args.case)
        for i, r in enumerate(rows):
            r.update(policy=spec, index=i, actions="sampled" if args.sample else "greedy",
                     eta_share=r["removed_eta"] / r["aircraft"] if r["aircraft"] else float("nan"))
        all_rows += rows
        means = {k: float(np.nanmean([r[k] for r in rows])) for k in SUMMARY}
        print(f"| {spec} | {len(rows)} | {means['speed_adherence']:.3f} | {means['nmacs']:.3f} | "
              f"{means['los_time_s']:.0f} | {means['eta_share']:.3f} | {means['hover_share']:.3f} |", flush=True)
    if args.out:
        with open(args.out, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(all_rows[0]))
            w.writeheader()
            w.writerows(all_rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
