"""SeparationEnv on the real BlueSky: PettingZoo's own API test, seeding, terminations against truncations
on constructed cases, the zero-intruder case and spawn clearance.

BlueSky is a process-wide singleton, so every SeparationEnv lives in a subprocess. To pay BlueSky's start
(about 4 to 8 s) once, one subprocess (``ENV_SCRIPT``) runs every case in sequence, each a fresh ``reset``
of the one simulation (which is itself a check that a reset leaves nothing behind), and prints one JSON
object with a section per case; each test below reads its section. A case that raised reports its
traceback in its section, so one broken case fails one test. The BlueSky workdir lives in tmp_path.

``run_python`` is the helper for BlueSky subprocesses; tests/test_vector.py uses it too.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from marl_sa.core import airspace
from marl_sa.core.units import KT_TO_MPS, NM_TO_M

REPO = Path(__file__).resolve().parents[1]


PRELUDE = """import json, sys
ARGS = json.loads(sys.argv[1])
def emit(obj):
    print('RESULT ' + json.dumps(obj), flush=True)
"""


def start_python(code: str, args: dict) -> subprocess.Popen:
    """Start ``code`` in a fresh interpreter at the repo root, with ``ARGS`` (a dict) and ``emit(obj)``."""
    return subprocess.Popen([sys.executable, "-c", PRELUDE + code, json.dumps(args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)


def collect(proc: subprocess.Popen, timeout_s: float = 300.0) -> dict:
    """Wait for a ``start_python`` process; return the object it emitted (its last RESULT line)."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"timed out after {timeout_s} s\n{out[-2000:]}\n{err[-4000:]}") from None
    lines = [ln for ln in out.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"exit {proc.returncode}\n{out[-2000:]}\n{err[-4000:]}"
    return json.loads(lines[-1][len("RESULT "):])


def run_python(code: str, args: dict, timeout_s: float = 300.0) -> dict:
    return collect(start_python(code, args), timeout_s)


# Everything the subprocess needs to build constructed plans: positions in NM from the sector centre.
PLAN_HELPERS = r'''
import numpy as np
from marl_sa.core import airspace
from marl_sa.core.units import KT_TO_MPS, NM_TO_M

def flight(k, t_s, waypoints_nm, cas_kt):
    return airspace.Flight(airspace.callsign(k), float(t_s), np.array(waypoints_nm, float) * NM_TO_M,
                           cas_kt * KT_TO_MPS)

def make_plan(*flights):
    return airspace.EpisodePlan("training", 0, 0, routes=tuple(f.waypoints_m for f in flights), flights=flights)
'''

ENV_SCRIPT = PLAN_HELPERS + r'''
import hashlib, traceback, warnings
from marl_sa.core.episode import DECREASE, HOLD, EpisodeRules
from marl_sa.envs.env import SeparationEnv
from marl_sa.envs.types import EnvConfig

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

hold = lambda a, o, t: HOLD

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
    out = run(env, make_plan(flight(0, 0, [[0, 0], [3, 0]], 100)), lambda a, o, t: DECREASE, 400)
    return out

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
    policy = lambda a, o, t: DECREASE if a == "AC000" else HOLD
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

import time
result, wall_s = {}, {}
for name in ARGS["cases"]:
    t0 = time.perf_counter()
    try:
        result[name] = globals()["case_" + name]()
    except Exception:
        result[name] = dict(error=traceback.format_exc())
    wall_s[name] = round(time.perf_counter() - t0, 2)
result["wall_s"] = wall_s
emit(result)
'''

CASES = ("nmac", "destination", "eta", "truncation", "spawn_clearance", "seeding", "bad_plan", "api", "render")


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("bluesky_env")
    return run_python(ENV_SCRIPT, dict(workdir=str(workdir), cases=list(CASES)), timeout_s=400)


def section(cases, name):
    out = cases[name]
    assert "error" not in out, out.get("error")
    return out


def check_invariants(out):
    assert out["problems"] == []
    assert out["after_end"] == "RuntimeError", "step() after the end must refuse"
    seen_done = set()
    for s in out["steps"]:
        assert not seen_done & set(s["agents"]), "no agent is revived"
        seen_done |= {a for a in s["acting"] if s["term"][a] or s["trunc"][a]}
        for a in s["acting"]:
            assert not (s["term"][a] and s["trunc"][a]), "terminated and truncated exclude each other"
            assert (a in s["agents"]) != (s["term"][a] or s["trunc"][a]), "an agent leaves iff it is done"


# --- PettingZoo's conformance test -------------------------------------------------------------------------


# possible_agents is fixed (PettingZoo: it does not change on reset) and lists every callsign the case can
# spawn, while an episode spawns N of them (or fewer before its time limit): this warning says exactly that,
# and is no defect. Every other warning (a live agent without an observation, a dead one given one, ...) is.
EXPECTED_WARNING = "No agents present but not all possible_agents are terminated or truncated"


@pytest.mark.bluesky
def test_parallel_api_test_passes(cases):
    runs = section(cases, "api")
    for name, run in runs.items():
        unexpected = [w for w in run["warnings"] if w != EXPECTED_WARNING]
        assert unexpected == [], (name, unexpected)
        assert run["possible"] == airspace.MAX_AIRCRAFT["training"]
    assert runs["small_plan"]["t"] > 250, "the small plan ran to its natural end, late spawn included"
    assert runs["training_truncated"]["t"] == pytest.approx(200.0), "the training sector ran to its limit"


# --- constructed cases ------------------------------------------------------------------------------------


def last_step(out):
    assert out["steps"], "the episode never stepped"
    return out["steps"][-1]


@pytest.mark.bluesky
def test_nmac_terminates_both_aircraft(cases):
    out = section(cases, "nmac")
    check_invariants(out)
    end = last_step(out)
    both = ["AC000", "AC001"]
    assert end["acting"] == both and end["agents"] == []
    assert all(end["term"][a] and not end["trunc"][a] for a in both)
    assert all(end["info"][a]["removed"] == "nmac" for a in both)
    assert all(end["rew"][a] == -100.0 for a in both)
    # 6 NM closing at about 2 x 52 m/s (TAS a little above CAS): contact after about 105 s.
    assert 95.0 < end["t"] < 112.0
    episode = end["info"]["AC000"]["episode"]
    assert episode["nmacs"] == 1 and episode["removed_nmac"] == 2
    # Before that, each saw the other as its one intruder; the zero observation marks the leaving step.
    before = out["steps"][-2]
    assert all(before["obs"][a]["n_mask"] == 1 for a in both)
    assert all(end["obs"][a]["ownship"] == [0.0, 0.0] and end["obs"][a]["n_mask"] == 0 for a in both)


@pytest.mark.bluesky
def test_arrival_terminates_and_lone_aircraft_sees_only_padding(cases):
    out = section(cases, "destination")
    check_invariants(out)
    end = last_step(out)
    assert end["term"] == {"AC000": True} and end["trunc"] == {"AC000": False}
    assert end["info"]["AC000"]["removed"] == "destination"
    assert 60.0 < end["t"] < 85.0, "2 NM at 100 kt: about 72 s"
    assert end["info"]["AC000"]["episode"]["removed_destination"] == 1
    # Zero intruders: every slot is padding, in every observation the aircraft got while flying.
    flying = [out["first"]["obs"]["AC000"]] + [s["obs"]["AC000"] for s in out["steps"][:-1]]
    assert len(flying) > 50
    for o in flying:
        assert o["n_mask"] == 0 and not o["intruders_nonzero"]
        assert o["ownship"][0] == pytest.approx(100 * KT_TO_MPS, abs=0.5)  # holds its desired CAS
        assert o["ownship"][1] < 0.5
    assert all(r > 0.99 for s in out["steps"][:-1] for r in s["rew"].values()), "alone at its desired speed"


@pytest.mark.bluesky
def test_eta_removal_terminates(cases):
    out = section(cases, "eta")
    check_invariants(out)
    end = last_step(out)
    assert end["term"] == {"AC000": True} and end["info"]["AC000"]["removed"] == "eta"
    due_s = 3 * NM_TO_M / (100 * KT_TO_MPS) + 30.0
    assert due_s - 10.0 < end["t"] < due_s + 5.0  # TAS slightly above CAS makes it due a little earlier
    assert out["steps"][-2]["obs"]["AC000"]["ownship"][0] < 1.0, "it hovered"


@pytest.mark.bluesky
def test_time_limit_truncates_not_terminates(cases):
    out = section(cases, "truncation")
    check_invariants(out)
    end = last_step(out)
    assert end["t"] == 40.0 and end["agents"] == []
    flying = ["AC000", "AC001"]
    assert sorted(end["acting"]) == flying
    # A flight that spawned in the last second never became an agent: no entry anywhere.
    assert sorted(end["obs"]) == flying and sorted(end["rew"]) == flying
    assert all(end["trunc"][a] and not end["term"][a] for a in flying)
    assert all("removed" not in end["info"][a] for a in flying)
    # The truncated agents get their real last observation, to bootstrap from.
    for a in flying:
        assert end["obs"][a]["ownship"][0] == pytest.approx(100 * KT_TO_MPS, abs=0.5)
        # the state at the limit: the other one, and the one that has just spawned 10 NM off AC000's route
        assert end["obs"][a]["n_mask"] == 2 and end["obs"][a]["padding_zero"]
    episode = end["info"]["AC000"]["episode"]
    # The metrics saw AC002 for its one second in the sky (as a BlueSky replay of the plan would).
    assert episode["aircraft"] == 3 and episode["sim_time_s"] == pytest.approx(40.0)


@pytest.mark.bluesky
def test_spawn_waits_for_a_clear_entry(cases):
    out = section(cases, "spawn_clearance")
    assert out["problems"] == []
    removed = [s for s in out["steps"] if s["term"].get("AC000")]
    assert len(removed) == 1 and removed[0]["info"]["AC000"]["removed"] == "eta"
    appear = next(s for s in out["steps"] if "AC001" in s["agents"])
    assert appear["t"] >= removed[0]["t"], "AC001 spawned while AC000 hovered at the entry"
    assert appear["t"] > 300.0
    assert not any(s["info"].get(a, {}).get("removed") == "nmac" for s in out["steps"] for a in s["info"])


# --- seeding ------------------------------------------------------------------------------------------


@pytest.mark.bluesky
def test_reset_with_a_seed_replays_the_episode(cases):
    out = section(cases, "seeding")
    a, again = out["a"], out["again"]
    assert a["hash"] == again["hash"] and a["spawns"] == again["spawns"] and a["t"] == again["t"]
    assert a["most_agents"] >= 2, "the replayed stretch had traffic to interact"
    assert a["t"] > 250.0
    assert out["other"]["spawns"] != a["spawns"], "another seed, another episode"
    assert out["a_short"]["hash"] != a["hash"]  # the hash covers the steps, not only the plan
    assert out["seq1"] == out["seq2"], "a new env with the same seed replays the same episodes"
    assert out["seq1"][0] != out["seq1"][1], "its episodes differ from one another"
    # A second live env in the process is refused, and says how to run several.
    assert out["second"] and "held by a SeparationEnv" in out["second"] and "VectorEnv" in out["second"]


@pytest.mark.bluesky
def test_a_plan_outside_possible_agents_is_refused(cases):
    errors = section(cases, "bad_plan")
    assert errors["unknown callsign"] and "XY123" in errors["unknown callsign"]
    assert errors["duplicate"]


# --- in the pytest process: no BlueSky needed --------------------------------------------------------------


def test_constructed_plans_use_possible_callsigns():
    # The subprocess cases rely on AC000.. being possible agents of the training case.
    assert airspace.possible_callsigns("training")[:4] == ("AC000", "AC001", "AC002", "AC003")


def test_config_is_checked_where_it_is_made():
    from marl_sa.envs.types import EnvConfig

    with pytest.raises(ValueError, match="unknown case"):
        EnvConfig(case="d")
    with pytest.raises(ValueError, match="max_episode_s"):
        EnvConfig(max_episode_s=0.0)
    stranger = airspace.Flight("XY123", 0.0, [[0.0, 0.0], [1e4, 0.0]], 50.0)
    plan = airspace.EpisodePlan("training", 0, 0, routes=(stranger.waypoints_m,), flights=(stranger,))
    with pytest.raises(ValueError, match="XY123"):
        EnvConfig(plan=plan)


@pytest.mark.bluesky
def test_render_draws_the_episode_so_far_as_an_rgb_array(cases):
    out = section(cases, "render")
    assert out["mode"] == "rgb_array" and out["modes"] == ["rgb_array"]
    h, w, c = out["shape"]
    assert c == 3 and h > 400 and w > 400 and out["dtype"] == "uint8" and out["distinct"] > 50
    assert out["none"] is None and any("render_mode" in m for m in out["warned"])
    assert out["bad"] and "one of None, rgb_array" in out["bad"]
