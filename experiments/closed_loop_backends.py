"""A trained policy flying the same episodes in BlueSky and in the fast backend, in closed loop.

    .venv/bin/python experiments/closed_loop_backends.py checkpoints/transformer-1/policy --episodes 3

The validation tests of marl_sa.envs.fastsim fly fixed advisory sequences. Here the policy chooses every
advisory from what each side observes (greedy, as in evaluation), so any difference between the backends
feeds back into the actions. For each training-sector episode (the plan the fast backend draws for its
worker seed, flown by `SeparationEnv` on BlueSky with the same plan) it reports: the first second at which
one aircraft got a different advisory, the share of aircraft-seconds with the same advisory, the largest
position difference before that second, and the episode's NMACs, LoS time and speed adherence on both
sides. Episodes that match to the end say that a policy cannot tell the backends apart; where they
part, the time and size of the first difference say whether it is a near-tie of the policy's logits (a
rounding flips an argmax) or a modelling difference.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile

import numpy as np

from marl_sa.envs.env import SeparationEnv
from marl_sa.envs.fastsim import FastVectorEnv
from marl_sa.envs.types import EnvConfig
from marl_sa.rl.checkpoint import CheckpointError, load_policy
from marl_sa.rl.policy import policy_actions


def fly_fast(model, seed: int, max_steps: int):
    """Greedy episode of worker 0 of FastVectorEnv(1, seed): its plan, worker seed and per-second log."""
    env = FastVectorEnv(1, seed, EnvConfig())
    batch = env.reset()
    plan, worker_seed = env.plans[0], int(env.seeds[0])
    log, episode = {}, None
    for _ in range(max_steps):
        t = float(env.time_s[0])
        actions = policy_actions(model, batch.ownship, batch.intruders, batch.mask)
        snap = env.snapshot(0)
        pos = dict(zip(snap.callsigns, snap.pos_m, strict=True))
        log[t] = {cs: (int(a), pos[cs]) for cs, a in zip(batch.callsigns, actions, strict=True)}
        out = env.step(actions)
        if out.episodes:
            episode = out.episodes[0]
            break
        batch = out.batch
    return plan, worker_seed, log, episode


def fly_bluesky(model, plan, worker_seed: int, max_steps: int, workdir: str):
    env = SeparationEnv(EnvConfig(), seed=worker_seed, workdir=workdir)
    env.reset(seed=worker_seed, options={"plan": plan})
    log, episode = {}, None
    for _ in range(max_steps):
        tick = env.tick
        actions = policy_actions(model, tick.ownship, tick.intruders, tick.mask)
        snap = env._sim.snapshot()
        pos = dict(zip(snap.callsigns, snap.pos_m, strict=True))
        log[float(tick.time_s)] = {cs: (int(a), pos[cs]) for cs, a in zip(tick.callsigns, actions, strict=True)}
        out = env.step_arrays(actions)
        if out.done:
            episode = out.episode
            break
    env.close()  # the next episode's env takes this process's BlueSky
    return log, episode


def compare(fast_log, bs_log):
    """(first second with a different advisory or set of aircraft, or None; share of same advisories;
    largest position difference in m before that second)."""
    first, same, total, d_pos = None, 0, 0, 0.0
    for t in sorted(set(fast_log) | set(bs_log)):
        f, b = fast_log.get(t, {}), bs_log.get(t, {})
        for cs in set(f) & set(b):
            total += 1
            same += f[cs][0] == b[cs][0]
            if first is None:
                d_pos = max(d_pos, float(np.hypot(*(f[cs][1] - b[cs][1]))))
        if first is None and (f.keys() != b.keys() or any(f[cs][0] != b[cs][0] for cs in f)):
            first = t
    return first, same / max(total, 1), d_pos


def _pair(fast_ep, bs_ep, key: str) -> str:
    vals = [ep.get(key, math.nan) if ep else math.nan for ep in (fast_ep, bs_ep)]
    return " / ".join(f"{v:.4g}" for v in vals)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("policy", help="a policy checkpoint (safetensors + JSON pair)")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=100, help="seed of the first episode (the next ones count on)")
    p.add_argument("--max-steps", type=int, default=6000)
    args = p.parse_args(argv)
    try:
        model, _, _ = load_policy(args.policy)
    except CheckpointError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    model.eval()
    print("| seed | seconds | first different advisory (s) | same advisories | max d pos before it (m) "
          "| NMACs fast / BlueSky | LoS s fast / BlueSky | adherence fast / BlueSky |")
    print("| ---: | ---: | ---: | ---: | ---: | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as workdir:
        for seed in range(args.seed, args.seed + args.episodes):
            plan, worker_seed, fast_log, fast_ep = fly_fast(model, seed, args.max_steps)
            bs_log, bs_ep = fly_bluesky(model, plan, worker_seed, args.max_steps, workdir)
            first, share, d_pos = compare(fast_log, bs_log)

            print(f"| {seed} | {len(bs_log)} | {'none' if first is None else f'{first:.0f}'} | {share:.4f} "
                  f"| {d_pos:.2g} | {_pair(fast_ep, bs_ep, 'nmacs')} | {_pair(fast_ep, bs_ep, 'los_time_s')} "
                  f"| {_pair(fast_ep, bs_ep, 'speed_adherence')} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
