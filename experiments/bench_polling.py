"""Rollout steps/s of the BlueSky vector env with the policy in the loop: workers polling or blocking, or
environment 0 in the trainer's process.

    python experiments/bench_polling.py                  # 2 environments, training sector, 1-layer transformer
    python experiments/bench_polling.py --envs 8 --rounds 3

`train.collect` (the trainer's own rollout loop: a forward pass of an untrained 1-layer transformer, then
`VectorEnv.step`) runs in alternating rounds on three vector envs with the same seed: one whose workers poll
their pipe for `vector.SPIN_S` before blocking (the default), one with ``spin_s=0`` (block at once), and one
polling with environment 0 in this process (``in_process=True``). Alternating puts a shared machine's load
on all alike; the medians over the rounds and the medians of the rounds' ratios are printed. One torch
thread, as in training.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch

from marl_sa.envs import vector
from marl_sa.envs.types import EnvConfig
from marl_sa.rl import train
from marl_sa.rl.policy import PolicyConfig, make_policy


class _NoRollout:
    def add(self, *args) -> None:
        pass


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=2, help="BlueSky environments (default 2)")
    parser.add_argument("--steps", type=int, default=300, help="steps per round (default 300)")
    parser.add_argument("--rounds", type=int, default=5, help="alternating rounds (default 5)")
    parser.add_argument("--workdir", default=None, help="BlueSky workdir (default: a temporary folder)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    model = make_policy(PolicyConfig(kind="transformer", layers=1))
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.workdir or tmp
        kinds = {f"workers poll {vector.SPIN_S * 1e3:g} ms": (vector.SPIN_S, False),
                 "workers block": (0.0, False), "env 0 in process, workers poll": (vector.SPIN_S, True)}
        vecs = {k: vector.VectorEnv(args.envs, seed=0, config=EnvConfig(), workdir=workdir, spin_s=spin,
                                    in_process=local) for k, (spin, local) in kinds.items()}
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
    print(f"{args.envs} BlueSky environments, training sector, 1-layer transformer in the loop, {args.rounds} "
          f"rounds of {args.steps} steps")
    for k, r in rates.items():
        print(f"  {k}: {np.median(r):,.0f} steps/s (median; rounds {', '.join(f'{x:.0f}' for x in r)})")
    poll, block, local = (np.array(r) for r in rates.values())
    print(f"  polling / blocking: {np.median(poll / block):.2f}; in process / polling: {np.median(local / poll):.2f} "
          "(medians of the rounds' ratios)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
