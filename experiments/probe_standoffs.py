"""Why a greedy policy hovers: standoffs of two aircraft, where each is the nearest aircraft ahead of the other.

    python experiments/probe_standoffs.py POLICY [--episodes 20] [--case training] [--rule ahead|closure] [--branch]
    python experiments/probe_standoffs.py POLICY --by-angle [--episodes 100]
    python experiments/probe_standoffs.py POLICY --non-adherence --case a

Flies episodes 0..K-1 of the evaluation set (case, seed 0) in the fast backend with the policy's greedy
advisories.

Default: every aircraft-second below 5 kt CAS (metrics.HOVER_CAS_MPS) is followed along "the nearest
aircraft within 7 NM and within 60 deg of its heading" to the end of its queue: a queue ends at a flying
aircraft, at a hovering one with nothing ahead, or in a cycle. A cycle of two is a standoff: neither can
move without closing on the other. The 60-deg cone misses a blocker nearly abeam, as at a 90-deg crossing
where one of the pair is close to the crossing point; --rule closure follows instead "the aircraft it would
first come within 5 NM of (the protection zone) if it flew on along its heading, the others standing still,
within 7 NM of track". For each standoff that has lasted 30 s it prints where the pair stands
(along-track distance to the crossing, the sector centre, and the routes' heading difference). --branch also
flies each standoff on twice from a copy of the simulation, each time with one of the pair forced to +5 kt
until it reaches its desired CAS (at most 120 s), and prints the discounted return (gamma 0.99, 900 s) of
the forced aircraft, its partner and every aircraft against the greedy continuation.

--by-angle: per training-sector episode, the routes' heading difference against hover share, ETA removals,
speed adherence and LoS time.

--non-adherence: where the non-adherent aircraft-seconds (|cas - desired| beyond 10 kt) are: too fast, or
slow with an aircraft in trail ahead (split by the leader's relative speed), ahead and converging, beside or
behind, or nobody within 8 NM.
"""

from __future__ import annotations

import argparse
import collections
import copy

import numpy as np
import torch

from marl_sa.core import airspace
from marl_sa.core.metrics import HOVER_CAS_MPS, adherent
from marl_sa.core.obs_spec import Intruder, Ownship
from marl_sa.core.units import KT_TO_MPS, NM_TO_M, R_PZ_M
from marl_sa.envs.fastsim import FastVectorEnv
from marl_sa.envs.types import EnvConfig
from marl_sa.rl.checkpoint import load_policy

GAMMA, BRANCH_S, FORCE_S = 0.99, 900, 120
AHEAD_NM, AHEAD_COS = 7.0, 0.5  # "ahead": within 7 NM and 60 deg of the heading
STANDOFF_S = 30  # both of the pair hovering this long


def greedy(model, batch) -> np.ndarray:
    own, intr, mask = (torch.from_numpy(x) for x in (batch.ownship, batch.intruders, batch.mask))
    with torch.inference_mode():
        return model(own, intr, mask)[0].argmax(-1).numpy()


def along_track(pos_m: np.ndarray, hdg_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row i, column j: the offset of aircraft j from aircraft i (m, east/north) and its along-track part (m)."""
    hdg = np.radians(hdg_deg)
    fwd = np.stack([np.sin(hdg), np.cos(hdg)], 1)
    rel = pos_m[None] - pos_m[:, None]
    return rel, (rel * fwd[:, None]).sum(-1)


def nearest_ahead(pos_m: np.ndarray, hdg_deg: np.ndarray) -> np.ndarray:
    """For each aircraft (rows of one episode), the row of the nearest aircraft ahead of it, -1 if none."""
    rel, along = along_track(pos_m, hdg_deg)
    d = np.hypot(rel[..., 0], rel[..., 1])
    np.fill_diagonal(d, np.inf)
    cos = along / np.maximum(d, 1e-9)
    d_ahead = np.where((d < AHEAD_NM * NM_TO_M) & (cos > AHEAD_COS), d, np.inf)
    return np.where(np.isfinite(d_ahead.min(1, initial=np.inf)), d_ahead.argmin(1), -1)


def first_closure(pos_m: np.ndarray, hdg_deg: np.ndarray) -> np.ndarray:
    """For each aircraft, the row of the aircraft whose protection zone it would enter first if it flew on along
    its heading while the others stood still (within AHEAD_NM of track, closing only), -1 if none."""
    rel, along = along_track(pos_m, hdg_deg)
    cross2 = (rel * rel).sum(-1) - along**2
    entry = along - np.sqrt(np.maximum(R_PZ_M**2 - cross2, 0.0))  # < 0: inside the zone already
    hit = (along > 0) & (cross2 < R_PZ_M**2) & (entry < AHEAD_NM * NM_TO_M)
    np.fill_diagonal(hit, False)
    s = np.where(hit, entry, np.inf)
    return np.where(hit.any(1), s.argmin(1), -1)


RULES = {"ahead": nearest_ahead, "closure": first_closure}


def rows_state(env: FastVectorEnv):
    """East/north position (m) and compass heading (deg) of every batch row."""
    return env._pos[env._rows], env._hdg.reshape(-1)[env._rows]


def heading_difference_deg(plan: airspace.EpisodePlan) -> float:
    u = [(r[-1] - r[0]) / np.hypot(*(r[-1] - r[0])) for r in plan.routes[:2]]
    return float(np.degrees(np.arccos(np.clip(u[0] @ u[1], -1.0, 1.0))))


def hovering(model, case: str, n_episodes: int, branch: bool, rule: str = "ahead") -> None:
    follow = RULES[rule]
    nothing = "ahead" if rule == "ahead" else "to close on"
    chains: collections.Counter = collections.Counter()
    by_episode: collections.Counter = collections.Counter()
    n_s = hover_s = 0
    forced = []
    for i in range(n_episodes):
        plan = airspace.plan_episode(case, 0, i)
        env = FastVectorEnv(1, 0, EnvConfig(case=case))
        batch = env.reset(plans=[plan])
        spell: collections.Counter = collections.Counter()
        last_report_s, t = -np.inf, 0
        while True:
            hover = batch.ownship[:, Ownship.CAS_MPS] < HOVER_CAS_MPS
            for cs, h in zip(batch.callsigns, hover, strict=True):
                spell[cs] = spell[cs] + 1 if h else 0
            n_s += len(hover)
            hover_s += int(hover.sum())
            if hover.any():
                pos, hdg = rows_state(env)
                nxt = follow(pos, hdg)
                for a in np.flatnonzero(hover):
                    seen, x = [], a
                    while x >= 0 and x not in seen and hover[x]:
                        seen.append(x)
                        x = nxt[x]
                    kind = ("standoff (a cycle of 2)" if x in seen and len(seen) - seen.index(x) == 2 else
                            f"a cycle of {len(seen) - seen.index(x)}" if x in seen else
                            f"queue behind a hovering aircraft with nothing {nothing}" if x < 0 else
                            "queue behind a flying aircraft")
                    chains[kind] += 1
                    if x in seen:
                        by_episode[i] += 1
                pair = next(((a, b) for a, b in enumerate(nxt) if b > a and nxt[b] == a
                             and min(spell[batch.callsigns[a]], spell[batch.callsigns[b]]) >= STANDOFF_S), None)
                if pair is not None and t - last_report_s > BRANCH_S:
                    last_report_s = t
                    report_standoff(model, env, batch, plan, i, t, pair, forced if branch else None)
            out = env.step(greedy(model, batch))
            batch, t = out.batch, t + 1
            if out.episodes:
                break
        env.close()
    print(f"\n{case}, episodes 0..{n_episodes - 1}, rule {rule}: aircraft-seconds {n_s}, "
          f"hovering {hover_s} ({hover_s / n_s:.3f})")
    for kind, v in chains.most_common():
        print(f"  {kind}: {v / hover_s:.3f} of hovering seconds")
    print(f"  hovering seconds in cycles, by episode: {dict(by_episode)}")
    if forced:
        own, partner, every = (np.array([f[k] for f in forced]) for k in range(3))
        print(f"forcing one of a standoff's pair to +5 kt up to its desired CAS ({len(forced)} branches), "
              f"discounted return (gamma {GAMMA}, {BRANCH_S} s) minus the greedy continuation's:")
        for name, v in (("the forced aircraft", own), ("its partner", partner), ("every aircraft", every)):
            print(f"  {name}: mean {v.mean():+.1f}, median {np.median(v):+.1f}, share > 0 {np.mean(v > 0):.2f}")


def report_standoff(model, env, batch, plan, episode, t, pair, forced) -> None:
    pos, hdg = rows_state(env)
    pos, hdg = pos[list(pair)], np.radians(hdg[list(pair)])
    fwd = np.stack([np.sin(hdg), np.cos(hdg)], 1)
    along_nm = (pos * fwd).sum(1) / NM_TO_M  # < 0: before the sector centre
    diff = np.degrees(np.arccos(np.clip(fwd[0] @ fwd[1], -1.0, 1.0)))
    sep_nm = np.hypot(*(pos[0] - pos[1])) / NM_TO_M
    own = batch.ownship[list(pair)]
    desired_kt = (own[:, Ownship.CAS_MPS] - own[:, Ownship.SPEED_DEVIATION_MPS]) / KT_TO_MPS
    print(f"episode {episode} t {t} s: standoff {batch.callsigns[pair[0]]}/{batch.callsigns[pair[1]]} "
          f"{sep_nm:.2f} NM apart, {along_nm[0]:+.1f} / {along_nm[1]:+.1f} NM along track from the centre, "
          f"headings {diff:.0f} deg apart, desired {desired_kt[0]:.0f} / {desired_kt[1]:.0f} kt", flush=True)
    if forced is None:
        return
    calls = [batch.callsigns[k] for k in pair]
    base = fly_on(model, env, batch, None)
    for k, cs in enumerate(calls):
        ret = fly_on(model, env, batch, cs)
        forced.append((ret[cs] - base[cs], ret[calls[1 - k]] - base[calls[1 - k]],
                       sum(ret.values()) - sum(base.values())))


def fly_on(model, env, batch, force: str | None) -> dict[str, float]:
    env = copy.deepcopy(env)
    ret: dict[str, float] = collections.defaultdict(float)
    for t in range(BRANCH_S):
        act = greedy(model, batch)
        if force is not None and t < FORCE_S and force in batch.callsigns:
            k = batch.callsigns.index(force)
            if batch.ownship[k, Ownship.SPEED_DEVIATION_MPS] < 0.0:
                act[k] = 2
        out = env.step(act)
        for cs, r in zip(batch.callsigns, out.rewards, strict=True):
            ret[cs] += GAMMA ** t * float(r)
        batch = out.batch
        if out.episodes:
            break
    return ret


def by_angle(model, n_episodes: int) -> None:
    plans = [airspace.plan_episode("training", 0, i) for i in range(n_episodes)]
    env = FastVectorEnv(min(16, n_episodes), 0, EnvConfig(case="training"), plans=plans)
    batch, rows = env.reset(), {}
    while not env.queue_done:
        out = env.step(greedy(model, batch))
        rows.update((ep["queue_index"], ep) for ep in out.episodes)
        batch = out.batch
    env.close()
    diff = np.array([heading_difference_deg(plans[k]) for k in sorted(rows)])
    col = {name: np.array([rows[k][name] for k in sorted(rows)], float)
           for name in ("hover_share", "speed_adherence", "los_time_s", "removed_eta", "aircraft")}
    eta = col["removed_eta"] / np.maximum(col["aircraft"], 1)
    print(f"training sector, episodes 0..{n_episodes - 1}, greedy, fast backend; means over the episodes of each bin")
    print("| routes' heading difference | episodes | hover share | share removed at ETA | speed adherence | LoS (s) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for lo, hi in ((0, 60), (60, 90), (90, 120), (120, 150), (150, 180)):
        m = (diff >= lo) & (diff < hi) if hi < 180 else diff >= lo
        if m.any():
            print(f"| {lo}-{hi} deg | {m.sum()} | {col['hover_share'][m].mean():.3f} | {eta[m].mean():.3f} | "
                  f"{col['speed_adherence'][m].mean():.3f} | {col['los_time_s'][m].mean():.0f} |")


def non_adherence(model, case: str, n_episodes: int) -> None:
    plans = [airspace.plan_episode(case, 0, i) for i in range(n_episodes)]
    env = FastVectorEnv(min(16, n_episodes), 0, EnvConfig(case=case), plans=plans)
    batch = env.reset()
    kinds: collections.Counter = collections.Counter()
    n_s = 0
    while not env.queue_done:
        dev = batch.ownship[:, Ownship.SPEED_DEVIATION_MPS]
        off = ~adherent(dev)
        d = np.where(batch.mask, batch.intruders[..., Intruder.D_PZ_M] + 5.0 * NM_TO_M, np.inf)
        cos = batch.intruders[..., Intruder.COS_BEARING]
        v_t, v_r = batch.intruders[..., Intruder.V_TANGENTIAL_MPS], batch.intruders[..., Intruder.V_RADIAL_MPS]
        near = d < 8.0 * NM_TO_M
        trail = near & (cos > 0.9) & (np.abs(v_t) < 5.0 * KT_TO_MPS)  # dead ahead, not crossing the line of sight
        n_s += len(dev)
        for i in np.flatnonzero(off):
            if dev[i] > 0:
                kinds["too fast"] += 1
            elif trail[i].any():
                j = np.argmin(np.where(trail[i], d[i], np.inf))
                kinds["slow, in trail: " + ("the leader pulling away (> 5 kt faster)" if v_r[i, j] > 5 * KT_TO_MPS else
                                            "closing on the leader" if v_r[i, j] < -5 * KT_TO_MPS else
                                            "speed matched to the leader (within 5 kt)")] += 1
            elif (near[i] & (cos[i] > AHEAD_COS)).any():
                kinds["slow, an aircraft within 8 NM ahead, converging"] += 1
            elif near[i].any():
                kinds["slow, an aircraft within 8 NM beside or behind"] += 1
            else:
                kinds["slow, nobody within 8 NM"] += 1
        out = env.step(greedy(model, batch))
        batch = out.batch
    env.close()
    total = sum(kinds.values())
    print(f"case {case}, episodes 0..{n_episodes - 1}, greedy: aircraft-seconds {n_s}, "
          f"not adherent {total} ({total / n_s:.3f})")
    for kind, v in sorted(kinds.items()):
        print(f"  {kind}: {v / total:.3f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policy", help="a checkpoint folder's policy (with or without .safetensors)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--case", default="training", choices=("training", "a", "b", "c"))
    p.add_argument("--rule", default="ahead", choices=sorted(RULES),
                   help="which aircraft a hovering one waits for: the nearest in a 60-deg cone ahead (ahead) or the "
                        "first whose protection zone it would enter flying on (closure)")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--branch", action="store_true",
                      help="also fly each standoff on with one of the pair forced on")
    what.add_argument("--by-angle", action="store_true",
                      help="training sector: results by the routes' heading difference")
    what.add_argument("--non-adherence", action="store_true", help="where the non-adherent aircraft-seconds are")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be at least 1")
    torch.set_num_threads(1)
    model, _, _ = load_policy(args.policy.removesuffix(".safetensors"))
    model.eval()
    if args.by_angle:
        by_angle(model, args.episodes)
    elif args.non_adherence:
        non_adherence(model, args.case, args.episodes)
    else:
        hovering(model, args.case, args.episodes, args.branch, args.rule)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
