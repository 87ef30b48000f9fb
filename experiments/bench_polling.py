"""Rollout steps/s of the BlueSky vector env with the policy in the loop, its workers polling or blocking.

    python experiments/bench_polling.py                  # 2 workers, training sector, 1-layer transformer
    python experiments/bench_polling.py --envs 8 --rounds 3

`train.collect` (the trainer's own rollout loop: a forward pass of an untrained 1-layer transformer, then
`VectorEnv.step`) runs in alternating rounds on two vector envs with the same seed: one whose workers poll
their pipe for `vector.SPIN_S` before blocking (the default) and one with ``spin_s=0`` (block at once).
Alternating puts a shared machine's load on both alike; the medians over the rounds and their ratio are
printed. One torch thread, as in training.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch

from marl_sa import train, vector
from marl_sa.env import EnvConfig
from marl_sa.policy import PolicyConfig, make_policy


class _NoRollout:
    def add(self, *args) -> None:
        pass


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=2, help="BlueSky workers (default 2)")
    parser.add_argument("--steps", type=int, default=300, help="steps per round (default 300)")
    parser.add_argument("--rounds", type=int, default=5, help="alternating rounds (default 5)")
    parser.add_argument("--workdir", default=None, help="BlueSky workdir (default: a temporary folder)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    model = make_policy(PolicyConfig(kind="transformer", layers=1))
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.workdir or tmp
        kinds = {f"poll {vector.SPIN_S * 1e3:g} ms": vector.SPIN_S, "block": 0.0}
        vecs = {k: vector.VectorEnv(args.envs, seed=0, config=EnvConfig(), workdir=workdir, spin_s=v)
                for k, v in kinds.items()}
        try:
            batches = {k: v.reset() for k, v in vecs.items()}
            rates: dict[str, list[float]] = {k: [] for k in kinds}
            for _ in range(args.rounds):
                for k, vec in vecs.items():
                    t0 = time.perf_counter()
                    batches[k] = train.collect(vec, batches[k], model, args.steps, _NoRollout(), [])
                    rates[k].append(args.steps / (time.perf_counter() - t0))
        finally:
            for vec in vecs.values():
                vec.close()
    print(f"{args.envs} BlueSky workers, training sector, 1-layer transformer in the loop, {args.rounds} rounds of "
          f"{args.steps} steps")
    for k, r in rates.items():
        print(f"  workers {k}: {np.median(r):,.0f} steps/s (median; rounds {', '.join(f'{x:.0f}' for x in r)})")
    poll, block = (np.array(r) for r in rates.values())
    print(f"  polling / blocking: {np.median(poll / block):.2f} (median of the rounds' ratios)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
