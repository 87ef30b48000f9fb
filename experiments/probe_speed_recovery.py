"""What a policy advises a lone aircraft (no intruders) at each CAS, for a few desired speeds.

    .venv/bin/python experiments/probe_speed_recovery.py checkpoints/transformer-1/policy [more checkpoints]

With nobody around, the reward is the speed term alone, so a policy that has learned it increases below
the desired speed, holds at it, and decreases above it. A cell reads ``D``/``H``/``I`` (decrease, hold,
increase: the greedy action) and the probability of that action. A policy that holds far below its desired
speed keeps aircraft slow after a conflict is over, which is what low speed adherence with few conflicts
looks like in an evaluation.
"""

from __future__ import annotations

import argparse

import torch

from marl_sa.core.obs_spec import INTRUDER_DIM, Ownship
from marl_sa.core.units import KT_TO_MPS
from marl_sa.rl.checkpoint import CheckpointError, load_policy

DESIRED_KT = (60, 90, 110)  # the training range's ends and middle-upper, 110 = cases a and b
CAS_KT = (20, 40, 60, 80, 90, 100, 110, 120)


def table(path: str) -> str:
    model, _, extra = load_policy(path)
    cas = torch.tensor(CAS_KT, dtype=torch.float32) * KT_TO_MPS
    lines = [f"{path} (update {extra.get('update', extra.get('updates', '?'))}): greedy action and its "
             "probability, no intruders", "desired \\ CAS kt " + " ".join(f"{c:>8d}" for c in CAS_KT)]
    for des in DESIRED_KT:
        columns = {Ownship.CAS_MPS: cas, Ownship.SPEED_DEVIATION_MPS: cas - des * KT_TO_MPS}
        own = torch.stack([columns[c] for c in Ownship], dim=1)
        with torch.no_grad():
            logits, _ = model(own, torch.zeros(len(CAS_KT), 0, INTRUDER_DIM),
                              torch.zeros(len(CAS_KT), 0, dtype=torch.bool))
        p = torch.softmax(logits, dim=-1)
        best = p.argmax(dim=-1)
        cells = [f"{'DHI'[int(a)]} {float(p[i, a]):.2f}" for i, a in enumerate(best)]
        lines.append(f"{des:>16d} " + " ".join(f"{c:>8s}" for c in cells))
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", nargs="+", help="policy checkpoints (python -m marl_sa.train's policy.*)")
    args = parser.parse_args()
    for path in args.checkpoints:
        try:
            print(table(path), end="\n\n")
        except CheckpointError as err:
            print(f"error: {err}\n")
            return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
