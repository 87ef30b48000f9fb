"""The policy's forward pass for acting: the full `forward` against `action_logits`, on real evaluation batches.

    python experiments/bench_act.py                                   # the shipped 1-layer transformer, case a
    python experiments/bench_act.py --policy checkpoints/transformer-1-s0/policy --episodes 64 --every 20

Flies ``--episodes`` episodes of ``--case`` (seed ``--seed``) on the fast backend, ``--envs`` at once as the
fast evaluation does, and keeps every ``--every``-th second's batch (ownship, intruders, mask). Then, at one
torch thread, times the two ways to the logits over the kept batches (best of ``--repeats``): ``forward``
(the encoder, as training computes it) and ``action_logits`` (what the plugin and the fast evaluation call:
for one layer, keys and values folded through the features' dimensions). Prints the batch sizes, both
times per batch, their ratio, the largest logit difference and how many rows' most likely action differs.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from marl_sa.core import airspace
from marl_sa.evaluation import fast as evaluate_fast
from marl_sa.rl import policy
from marl_sa.rl.checkpoint import load_policy


def capture(model, case: str, seed: int, episodes: int, envs: int, every: int) -> list[tuple]:
    """Every ``every``-th batch the policy acts on while flying the episodes (greedy), as tensors."""
    kept, seen = [], [0]
    original = policy.policy_actions

    def keep(m, ownship, intruders, mask, **kw):
        seen[0] += 1
        if seen[0] % every == 0:
            kept.append(tuple(torch.as_tensor(np.array(a)) for a in (ownship, intruders, mask)))
        return original(m, ownship, intruders, mask, **kw)

    policy.policy_actions = keep
    try:
        plans = [airspace.plan_episode(case, seed, i) for i in range(episodes)]
        evaluate_fast.fly(model, plans, case=case, stop_in_los=case in airspace.EARLY_TERMINATION_CASES,
                          limit_s=lambda plan: 4 * 3600.0, envs_at_once=envs)
    finally:
        policy.policy_actions = original
    return kept


def best_ms(fn, batches, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        with torch.inference_mode():
            for b in batches:
                fn(*b)
        best = min(best, time.perf_counter() - t0)
    return best / len(batches) * 1e3


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="checkpoints/transformer-1/policy")
    p.add_argument("--case", default="a", choices=airspace.CASES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--envs", type=int, default=evaluate_fast.ENVS_AT_ONCE)
    p.add_argument("--every", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model = load_policy(args.policy)[0].eval()
    batches = capture(model, args.case, args.seed, args.episodes, args.envs, args.every)
    rows = sum(len(b[0]) for b in batches)
    tokens = sum(int(b[2].sum()) for b in batches)
    with torch.inference_mode():
        pairs = [(model(*b)[0], model.action_logits(*b)) for b in batches]
    diff = max(float((a - b).abs().max()) for a, b in pairs if len(a))
    flips = sum(int((a.argmax(-1) != b.argmax(-1)).sum()) for a, b in pairs)
    full, acting = best_ms(lambda *b: model(*b), batches, args.repeats), best_ms(model.action_logits, batches,
                                                                                  args.repeats)
    print(f"{len(batches)} batches: {rows / len(batches):.0f} aircraft and {tokens / len(batches):.0f} intruder "
          f"tokens each on average ({tokens / max(rows, 1):.2f} per aircraft)")
    print(f"forward       {full:.2f} ms a batch")
    print(f"action_logits {acting:.2f} ms a batch: {full / acting:.2f}x faster")
    print(f"largest logit difference {diff:.2e}; most likely action differs in {flips} of {rows} rows")
    return 0


if __name__ == "__main__":
    sys.exit(main())
