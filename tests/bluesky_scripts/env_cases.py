"""The BlueSky side of tests/test_env.py: every case (``case_<name>``) of ``ARGS["cases"]`` in sequence in one
process, each on a fresh ``reset`` of the one simulation; printed as one JSON object with a section per case (a
case that raised gives its traceback as ``error``) and each case's wall time under ``wall_s``."""

from __future__ import annotations

import hashlib
import time
import traceback
import warnings

import numpy as np

from marl_sa.core import airspace
from marl_sa.core.episode import DECREASE, HOLD, EpisodeRules
from marl_sa.core.units import KT_TO_MPS, NM_TO_M
from marl_sa.envs.env import SeparationEnv
from marl_sa.envs.types import EnvConfig
from tests.bluesky_scripts.results import ARGS, print_now


# Constructed plans: positions in NM from the sector centre.
def flight(k, t_s, waypoints_nm, cas_kt):
    return airspace.Flight(airspace.callsign(k), float(t_s), np.array(waypoints_nm, float) * NM_TO_M,
                           cas_kt * KT_TO_MPS)


def make_plan(*flights):
    return airspace.EpisodePlan("training", 0, 0, routes=tuple(f.waypoints_m for f in flights), flights=flights)


WORKDIR = ARGS["workdir"]
_envs = {}


def make_env(**config):
    # One BlueSky per process, one live SeparationEnv at a time: the last one is closed before another is made.
    key = repr(sorted(config.items()))
    if key not in _envs:
        for env in _envs.values():
            env.close()
        _envs.clear()
        _envs[key] = SeparationEnv(EnvConfig(**config), seed=0, workdir=WORKDIR)
    return _envs[key]


def run(env, plan, policy, max_steps, stop=None):
    """Fly ``plan`` with ``policy(agent, obs, t)``; record every step, and check the dict invariants."""
    obs, infos = env.reset(seed=0, options={"plan": plan})
    steps, problems = [], []
    def check(obs):
        for a, o in obs.items():
            if not env.observation_space(a).contains(o):
                problems.append(f"obs of {a} outside the observation space")
    check(obs)
    first = dict(t=env._sim.time_s(), agents=list(env.agents), obs={a: _obs(o) for a, o in obs.items()})
    while env.agents and len(steps) < max_steps:
        acting = list(env.agents)
        obs, rew, term, trunc, info = env.step({a: policy(a, obs[a], env._sim.time_s()) for a in acting})
        check(obs)
        keys = [set(d) for d in (obs, rew, term, trunc, info)]
        if any(k != keys[0] for k in keys):
            problems.append(f"dict keys differ at t={env._sim.time_s()}")
        if not set(acting) <= keys[0]:
            problems.append("an agent that acted got no entry")
        steps.append(dict(t=env._sim.time_s(), acting=acting, agents=list(env.agents),
                          obs={a: _obs(o) for a, o in obs.items()}, rew=rew, term=term, trunc=trunc,
                          info={a: {k: v for k, v in i.items()} for a, i in info.items()}))
        if stop is not None and stop(env):
            break
    after = "still running"
    if not env.agents:
        try:
            env.step({})
            after = "no error"
        except RuntimeError:
            after = "RuntimeError"
    return dict(first=first, steps=steps, problems=problems, after_end=after)


def _obs(o):
    return dict(ownship=o["ownship"].tolist(), n_mask=int(o["mask"].sum()),
                intruders_nonzero=bool(np.any(o["intruders"] != 0)),
                padding_zero=bool(np.all(o["intruders"][o["mask"] == 0] == 0)), mask=o["mask"].tolist())


def hold(a, o, t):
    return HOLD


def case_nmac():
    # Head-on on one line, 6 NM apart at 100 kt each: NMAC after about 105 s.
    plan = make_plan(flight(0, 0, [[-3, 0], [3, 0]], 100), flight(1, 0, [[3, 0], [-3, 0]], 100))
    return run(make_env(), plan, hold, 400)


def case_destination():
    # Alone on a 2 NM route: every intruder slot is padding; it arrives after about 72 s.
    return run(make_env(), make_plan(flight(0, 0, [[0, 0], [2, 0]], 100)), hold, 400)


def case_eta():
    # 3 NM at 100 kt is due after about 108 s; with a 30 s buffer, hovering gets it removed near 140 s.
    env = make_env(rules=EpisodeRules(eta_buffer_s=30.0))
    return run(env, make_plan(flight(0, 0, [[0, 0], [3, 0]], 100)), lambda a, o, t: DECREASE, 400)


def case_truncation():
    # Time limit 40 s: two aircraft still flying then, one spawning at 39 s (inside the last second), one
    # planned for 100 s that never comes.
    plan = make_plan(flight(0, 0, [[-25, 0], [25, 0]], 100), flight(1, 0, [[0, -25], [0, 25]], 100),
                     flight(2, 39, [[-25, 10], [25, 10]], 100), flight(3, 100, [[-25, -10], [25, -10]], 100))
    return run(make_env(max_episode_s=40.0), plan, hold, 400)


def case_spawn_clearance():
    # AC000 hovers near the entry; AC001, planned 60 s behind it on the same route, waits until AC000 is
    # removed (ETA: 10 NM at 100 kt + 60 s = about 420 s) instead of spawning on top of it.
    env = make_env(rules=EpisodeRules(eta_buffer_s=60.0))
    plan = make_plan(flight(0, 0, [[0, 0], [10, 0]], 100), flight(1, 60, [[0, 0], [10, 0]], 100))

    def policy(a, o, t):
        return DECREASE if a == "AC000" else HOLD

    return run(env, plan, policy, 700, stop=lambda env: "AC001" in env.agents)


def _episode_hash(env, seed, n_steps, action_seed=123):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    h = hashlib.sha256()
    most = len(env.agents)
    def add(obs):
        for a in sorted(obs):
            h.update(a.encode())
            for key in ("ownship", "intruders", "mask"):
                h.update(np.ascontiguousarray(obs[a][key]).tobytes())
    add(obs)
    for _ in range(n_steps):
        if not env.agents:
            break
        obs, rew, term, trunc, _ = env.step({a: int(rng.integers(3)) for a in sorted(env.agents)})
        add(obs)
        h.update(repr(sorted(rew.items())).encode() + repr(sorted(term.items())).encode()
                 + repr(sorted(trunc.items())).encode() + repr(list(env.agents)).encode())
        most = max(most, len(env.agents))
    spawns = [(f.callsign, f.spawn_time_s) for f in env.plan.flights]
    return dict(hash=h.hexdigest(), most_agents=most, spawns=spawns, t=env._sim.time_s())


def case_seeding():
    env = make_env()
    a = _episode_hash(env, 11, 300)
    b = _episode_hash(env, 12, 100)  # something else in between
    again = _episode_hash(env, 11, 300)
    b_short = _episode_hash(env, 11, 100)
    # The generator's own stream: a new env with the same seed replays the same sequence of episodes.
    env.close()
    _envs.clear()
    e1 = SeparationEnv(EnvConfig(), seed=7, workdir=WORKDIR)
    seq1 = [_episode_hash(e1, None, 40)["hash"] for _ in range(2)]
    try:  # a second live env would step the same sky: refused
        SeparationEnv(EnvConfig(), seed=7, workdir=WORKDIR)
        second = None
    except Exception as exc:
        second = str(exc)
    e1.close()
    e2 = SeparationEnv(EnvConfig(), seed=7, workdir=WORKDIR)
    seq2 = [_episode_hash(e2, None, 40)["hash"] for _ in range(2)]
    e2.close()
    return dict(a=a, again=again, other=b, a_short=b_short, seq1=seq1, seq2=seq2, second=second)


def case_bad_plan():
    env = make_env()
    errors = {}
    stranger = airspace.Flight("XY123", 0.0, np.array([[0.0, 0.0], [1e4, 0.0]]), 50.0)
    twice = [flight(0, t, [[0, 0], [3, 0]], 100) for t in (0, 90)]
    for name, plan in (("unknown callsign", make_plan(stranger)), ("duplicate", make_plan(*twice))):
        try:
            env.reset(options={"plan": plan})
            errors[name] = None
        except ValueError as exc:
            errors[name] = str(exc)
    return errors


def case_api():
    from pettingzoo.test import parallel_api_test
    # NMAC pair, an arrival, and a flight after the sky has emptied (the skip over empty seconds);
    # aircraft random-walk their speed, so a short ETA buffer bounds the episode. PettingZoo's test resets
    # the env itself, so the plan comes through the config.
    small = make_plan(flight(0, 0, [[-3, 0], [3, 0]], 100), flight(1, 0, [[3, 0], [-3, 0]], 100),
                      flight(2, 5, [[0, 5], [0, 8]], 80), flight(3, 250, [[5, 5], [7, 5]], 110))
    runs = {}
    for name, config, seed in (
        ("small_plan", EnvConfig(plan=small, rules=EpisodeRules(eta_buffer_s=60.0)), 0),
        ("training_truncated", EnvConfig(max_episode_s=200.0), 3),
    ):
        for other in _envs.values():
            other.close()
        _envs.clear()
        env = SeparationEnv(config, seed=seed, workdir=WORKDIR)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            parallel_api_test(env, num_cycles=2000)
        runs[name] = dict(warnings=sorted({str(w.message) for w in caught}), t=env._sim.time_s(),
                          possible=len(env.possible_agents))
        env.close()
    return runs


def case_render():
    from marl_sa.envs.env import parallel_env
    for env in _envs.values():  # one BlueSky: the other envs of this process step aside
        env.close()
    plan = make_plan(flight(0, 0, [[-3, 0], [3, 0]], 100), flight(1, 0, [[0, -3], [0, 3]], 100))
    env = parallel_env(render_mode="rgb_array", seed=0, workdir=WORKDIR)
    env.reset(options={"plan": plan})
    for _ in range(60):
        env.step({a: 1 for a in env.agents})
    img = env.render()
    env.close()
    quiet = SeparationEnv(EnvConfig(), seed=0, workdir=WORKDIR)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        none = quiet.render()
    quiet.close()
    try:
        SeparationEnv(render_mode="human", workdir=WORKDIR)
        bad = None
    except ValueError as exc:
        bad = str(exc)
    return dict(shape=list(img.shape), dtype=str(img.dtype), distinct=int(len(np.unique(img.reshape(-1, 3), axis=0))),
                none=none, warned=[str(w.message) for w in caught], bad=bad, mode=env.render_mode,
                modes=env.metadata["render_modes"])


def main():
    result, wall_s = {}, {}
    for name in ARGS["cases"]:
        t0 = time.perf_counter()
        try:
            result[name] = globals()["case_" + name]()
        except Exception:
            result[name] = dict(error=traceback.format_exc())
        wall_s[name] = round(time.perf_counter() - t0, 2)
    result["wall_s"] = wall_s
    print_now(result)


if __name__ == "__main__":
    main()
