"""``python -m marl_sa.evaluate --backend fast``: the files of `marl_sa.scenarios` flown by `marl_sa.fastsim`.

The fast backend flies every plan of `marl_sa.airspace` as BlueSky does (tests/test_fastsim.py holds it to
BlueSky side by side), here in its ``plugin_replay`` mode: as the MARLSA plugin sees a .scn file replayed
(its local view for the features, every flight created at its time stamp), so an episode here is the episode
the BlueSky path replays, at a fraction of the cost: many episodes at once in one process, the policy's forward pass
batched across all of their aircraft. Only the simulator differs, so every run checks itself: a random
sample of its episodes (`crosscheck_sample`) is replayed through the BlueSky path and must agree on every
episode's NMACs, LoS seconds, adherence and removals by cause (`crosscheck_mismatches`).

What it cannot fly it refuses, never approximates: files not written by ``marl_sa.scenarios`` (their plan is
unknown), the ``mvp`` baseline (BlueSky's own resolution), and any plan fastsim refuses.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from marl_sa import airspace

# The per-episode numbers both backends must agree on, exactly as episodes.csv writes them.
CROSSCHECK_COLUMNS = ("aircraft", "nmacs", "los_time_s", "speed_adherence", "sim_time_s", "removed_destination",
                      "removed_eta", "removed_nmac", "removed_stopped_in_los")
CROSSCHECK_SHARE = 0.02
CROSSCHECK_MIN = 3
ENVS_AT_ONCE = 64  # episodes flown side by side: enough rows for a batched forward pass, little memory


class FastBackendError(ValueError):
    """Something the fast backend will not fly; the message says what and what to do instead."""


def plan_of(scenario) -> airspace.EpisodePlan:
    """The plan a scenario file was written from; refused for a file whose plan is not known exactly."""
    if scenario.nominal_density is None or scenario.case not in airspace.CASES:
        raise FastBackendError(f"{scenario.name}: the fast backend flies the files of python -m marl_sa.scenarios "
                               "(their plan is known); run this one with --backend bluesky")
    return airspace.plan_episode(scenario.case, scenario.seed, scenario.index)


def fly(model, plans: Sequence[airspace.EpisodePlan], *, case: str, stop_in_los: bool,
        limit_s: Callable[[airspace.EpisodePlan], float], sample_seed: int | None = None,
        envs_at_once: int = ENVS_AT_ONCE, progress: Callable[[int, dict], None] | None = None,
        device: str = "cpu") -> list[dict]:
    """The metrics row of each plan's episode, in plan order. ``model`` None: no advisories (policy none).

    ``limit_s(plan)``: the episode's time limit, as the BlueSky path sets it. Actions are the policy's most
    likely ones, or drawn with a CPU generator seeded by ``sample_seed``. ``progress(queue_index, row)`` is
    called as each episode ends. ``device`` (one of ``policy.DEVICES``) is where the batched forward pass
    runs; ``model`` is moved there. Raises ValueError for "cuda" where torch sees no GPU."""
    import torch

    from marl_sa.controller import ControllerConfig
    from marl_sa.env import EnvConfig
    from marl_sa.fastsim import NO_ADVISORY, FastVectorEnv
    from marl_sa.policy import policy_actions, resolve_device

    target = resolve_device(device)
    if model is not None:
        model.to(target)
    config = EnvConfig(case=case, controller=ControllerConfig(remove_stopped_in_los=stop_in_los))
    env = FastVectorEnv(max(1, min(envs_at_once, len(plans))), 0, config, plans=list(plans), limit_s=limit_s,
                        plugin_replay=True)
    generator = torch.Generator().manual_seed(sample_seed) if sample_seed is not None else None
    rows: dict[int, dict] = {}
    t0 = time.perf_counter()
    batch = env.reset()
    while not env.queue_done:
        if model is None:
            actions = np.full(len(batch.callsigns), NO_ADVISORY, dtype=np.int64)
        else:
            actions = policy_actions(model, batch.ownship, batch.intruders, batch.mask,
                                     deterministic=generator is None, generator=generator)
        out = env.step(actions)
        for ep in out.episodes:
            rows[ep["queue_index"]] = ep
            if progress is not None:
                progress(ep["queue_index"], ep)
        batch = out.batch
    env.close()
    wall_s = (time.perf_counter() - t0) / max(1, len(plans))
    for r in rows.values():
        r["wall_s"] = wall_s  # the run's wall time per episode: they are flown together
    return [rows[k] for k in range(len(plans))]


def crosscheck_sample(n_episodes: int, k: int | None, rng: np.random.Generator) -> list[int]:
    """Indices of the episodes to replay in BlueSky: ``k`` of them, else CROSSCHECK_SHARE (at least
    CROSSCHECK_MIN), drawn without replacement."""
    want = k if k is not None else max(CROSSCHECK_MIN, math.ceil(CROSSCHECK_SHARE * n_episodes))
    want = min(max(want, 0), n_episodes)
    return sorted(rng.choice(n_episodes, size=want, replace=False).tolist()) if want else []


def _same(a: str, b: str) -> bool:
    """Equal as episodes.csv numbers: exactly, or both empty (no aircraft-seconds)."""
    if a == b:
        return True
    try:
        x, y = float(a), float(b)
    except ValueError:
        return False
    return x == y or (math.isnan(x) and math.isnan(y))


def crosscheck_mismatches(fast_rows: Sequence[dict], bluesky_rows: Sequence[dict]) -> list[str]:
    """One line per disagreement between a fast row and the BlueSky row of the same (policy, scenario)."""
    by_key = {(r["policy"], r["weights_seed"], r["scenario"]): r for r in bluesky_rows}
    out = []
    for f in fast_rows:
        key = (f["policy"], f["weights_seed"], f["scenario"])
        b = by_key.get(key)
        if b is None or b["status"] != "ok":
            out.append(f"{f['policy']} {f['scenario']}: the BlueSky replay did not finish ok "
                       f"({b['status'] if b else 'no row'})")
            continue
        diffs = [f"{c} fast {f[c]} vs BlueSky {b[c]}" for c in CROSSCHECK_COLUMNS if not _same(f[c], b[c])]
        if diffs:
            out.append(f"{f['policy']} {f['scenario']}: " + "; ".join(diffs))
    return out
