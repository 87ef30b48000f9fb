"""Where and why a policy hovers: its hovering aircraft-seconds on held-out training-sector episodes.

    python experiments/probe_hover.py checkpoints/transformer-1-paper-scale/policy --episodes 20 [--sample]

Flies episodes 0..K-1 of the evaluation set (training, SEED) in the fast backend with the policy and looks
at every aircraft-second below 5 kt CAS (metrics.HOVER_CAS_MPS): the reward it earned (the paper's speed
term 1 - |cas - desired| / 140 kt when no conflict is predicted, a penalty otherwise), whether it was in
conflict or in loss of separation, whether its nearest intruder hovered too (a queue or a standoff), the
policy's probability of asking for +5 kt there, and the critic's value against the discounted value of
hovering on for ever, (1 - desired / 140 kt) / (1 - gamma).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from marl_sa.core import airspace
from marl_sa.core.metrics import HOVER_CAS_MPS
from marl_sa.core.obs_spec import Intruder, Ownship
from marl_sa.core.units import KT_TO_MPS, NM_TO_M
from marl_sa.envs.fastsim import EC35_VMAX_MPS, FastVectorEnv
from marl_sa.envs.types import EnvConfig
from marl_sa.rl.checkpoint import load_policy

GAMMA = 0.99


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policy")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sample", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model, _, _ = load_policy(args.policy.removesuffix(".safetensors"))
    model.eval()
    plans = [airspace.plan_episode("training", args.seed, i) for i in range(args.episodes)]
    env = FastVectorEnv(len(plans), 0, EnvConfig())
    batch = env.reset(plans=plans)
    gen = torch.Generator().manual_seed(args.seed)
    finished: set[int] = set()
    rec: dict[str, list] = {k: [] for k in ("hover", "reward", "los", "conflict", "partner_hovers", "p_up", "value",
                                            "hover_value", "desired_kt", "nearest_nm")}
    while len(finished) < len(plans):
        own, intr, mask = (torch.from_numpy(x) for x in (batch.ownship, batch.intruders, batch.mask))
        with torch.inference_mode():
            logits, value = model(own, intr, mask)
            probs = torch.softmax(logits, -1)
            actions = (torch.multinomial(probs, 1, generator=gen).squeeze(-1) if args.sample
                       else logits.argmax(-1)).numpy()
        out = env.step(actions)
        live = np.array([k not in finished for k in batch.env_index.tolist()], bool)
        cas = batch.ownship[:, Ownship.CAS_MPS]
        desired = cas - batch.ownship[:, Ownship.SPEED_DEVIATION_MPS]
        hover = cas < HOVER_CAS_MPS
        # The nearest intruder: smallest d - r_pz; its own hover state from its row in the batch.
        d_rpz = np.where(batch.mask, batch.intruders[..., Intruder.D_PZ_M], np.inf)
        nearest_m = d_rpz.min(axis=1, initial=np.inf) + 5.0 * NM_TO_M if d_rpz.shape[1] else np.full(len(cas), np.inf)
        los = (np.where(batch.mask, batch.intruders[..., Intruder.LOS], 0.0) > 0).any(axis=1)
        # The intruder's speed relative to the ownship, radial and tangential: ~0 when both hover.
        if d_rpz.shape[1]:
            nearest = batch.intruders[np.arange(len(cas)), d_rpz.argmin(axis=1)]
            rel_speed = np.hypot(nearest[:, Intruder.V_RADIAL_MPS], nearest[:, Intruder.V_TANGENTIAL_MPS])
        else:
            rel_speed = np.full(len(cas), np.inf)
        sel = live
        rec["hover"].append(hover[sel])
        rec["reward"].append(out.rewards[sel])
        rec["los"].append(los[sel])
        rec["conflict"].append(out.rewards[sel] <= 0.0)
        rec["partner_hovers"].append((rel_speed < HOVER_CAS_MPS)[sel] & np.isfinite(nearest_m[sel]))
        rec["p_up"].append(probs[:, 2].numpy()[sel])
        rec["value"].append(value.numpy()[sel])
        rec["hover_value"].append(((1.0 - desired / EC35_VMAX_MPS) / (1.0 - GAMMA))[sel])
        rec["desired_kt"].append((desired / KT_TO_MPS)[sel])
        rec["nearest_nm"].append((nearest_m / NM_TO_M)[sel])
        for ep in out.episodes:
            finished.add(ep["env"])
        batch = out.batch
    r = {k: np.concatenate(v) for k, v in rec.items()}
    h = r["hover"]
    n, nh = len(h), int(h.sum())
    print(f"aircraft-seconds {n}, hovering (< 5 kt) {nh} ({nh / n:.3f})")
    if nh == 0:
        return 0
    for name, sel in (("hovering", h), ("flying", ~h)):
        print(f"\n{name}: {int(sel.sum())} aircraft-seconds")
        print(f"  mean reward {r['reward'][sel].mean():.3f}; share in conflict (reward <= 0) "
              f"{r['conflict'][sel].mean():.3f}; in LoS {r['los'][sel].mean():.3f}")
        print(f"  nearest intruder within 10 NM {np.mean(r['nearest_nm'][sel] < 10):.3f}; nearest moving with it "
              f"(relative speed < 5 kt) {r['partner_hovers'][sel].mean():.3f}")
        print(f"  P(+5 kt) median {np.median(r['p_up'][sel]):.3f}, share of seconds with P(+5 kt) < 0.05 "
              f"{np.mean(r['p_up'][sel] < 0.05):.3f}")
        print(f"  critic V mean {r['value'][sel].mean():.1f}; hover-for-ever value (1 - v_des / v_max) / (1 - gamma) "
              f"mean {r['hover_value'][sel].mean():.1f}")
    calm = h & ~r["conflict"]
    print(f"\nhovering with no conflict predicted (earning the speed term): {calm.mean() / h.mean():.3f} of hovering "
          f"seconds, mean reward {r['reward'][calm].mean():.3f}, nearest intruder median "
          f"{np.median(r['nearest_nm'][calm]):.2f} NM")
    return 0


if __name__ == "__main__":
    sys.exit(main())
