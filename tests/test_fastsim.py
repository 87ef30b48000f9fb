"""The batched backend, marl_sa.envs.fastsim: against BlueSky, against the shared controller, and alone.

Against BlueSky (slow): the same plan and the same advisories fly in `SeparationEnv` on BlueSky (in a
subprocess of its own: tests/bluesky_scripts/fastsim_env.py) and in `FastVectorEnv`; every step's positions, CAS,
headings, rewards, flags, active waypoints, features, removals (cause and second), LoS events and the episode's
metrics are compared: random traffic of the training sector and of cases a, b and c (their routes through a
merge point, a crossing or an interior waypoint, fly-by turns and all), constructed training-sector events,
constructed case (c) turns (a 175 deg reversal, a waypoint passed in the first step, a hover mid-turn), and one
EC35 flown through large speed-target changes. The bounds asserted, and why they are enough, are at
``POS_TOL_M`` and below; what was measured is printed (``pytest -s``).

Against the shared controller (fast): `ReferenceEnv` (below) runs `EpisodeTracker.update` per environment and
second, as env.py does (and the plugin's host, under plugin_replay); the batched FastVectorEnv, every environment
a group of one call to the episode engine, must give the same bits for every output, on the training sector and
on a plan queue of every case side by side.

Alone (fast): interface, shapes and masks, seeding, plans drawn as the BlueSky env draws them, episodes that
end and restart, each removal rule, the plan queue, refusals, and the EC35 speed response and fly-by turns
measured in BlueSky 1.1.1.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from marl_sa.core import airspace, metrics
from marl_sa.core.episode import DECREASE, HOLD, INCREASE, EpisodeRules, EpisodeTracker
from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM
from marl_sa.core.units import FT_TO_M, KT_TO_MPS, NM_TO_M
from marl_sa.envs import fastsim
from marl_sa.envs.fastsim import DT_S, FastVectorEnv, plugin_view, route_remaining_m
from marl_sa.envs.types import Batch, EnvConfig, WorkerError
from tests.bluesky_scripts.recorder import CAUSES, Recorder, plan_to_json
from tests.conftest import run_script

# --- bounds against BlueSky and why they suffice --------------------------------------------------------
# The fast backend replays BlueSky's own arithmetic (its bearing, ISA conversions, acceleration and sphere
# integration), so the differences measured are rounding: about 1e-9 m and 1e-12 m/s. The bounds leave room
# for a different libm, and are still far inside what could change an outcome:
POS_TOL_M = 1.0  # 1e-4 of the 9260 m protection zone and 0.7 % of the 152 m NMAC radius, anywhere in an episode
CAS_TOL_MPS = 1e-6  # every second: the 5 kt (2.57 m/s) advisory step is 2.6e6 times larger
HDG_TOL_DEG = 1e-6
REWARD_TOL = 1e-9  # rewards lie in [-100, 1]
FEATURE_TOL = 1e-3  # float32 features in m and m/s (a float32 step at 60 NM is 0.008 m)
# LoS and NMAC events (pair and second), removals (aircraft, cause and second), spawns and the episode's
# metrics must be equal: with positions within 1 m, a pair would have to sit within 1 m of a zone's edge at
# a tick to disagree, and the test checks that none did.


def action_table(seed: int, horizon_s: int, n: int = 20) -> np.ndarray:
    """Advisories [callsign number, second]: per aircraft, runs of 5 to 90 s of one action, slow-downs and
    speed-ups more often than holds, so that speeds sweep from hover to vmax."""
    rng = np.random.default_rng(seed)
    table = np.empty((n, horizon_s), np.int64)
    for k in range(n):
        t = 0
        while t < horizon_s:
            length = int(rng.integers(5, 91))
            table[k, t:t + length] = rng.choice(3, p=[0.4, 0.2, 0.4])
            t += length
    return table


def fly_fast(worker_seed_of, seed, controller, plan, table, max_steps, case="training"):
    """The fast side of tests/bluesky_scripts/fastsim_env.py: FastVectorEnv(1, seed), whose worker seed is the
    BlueSky env's."""
    env = FastVectorEnv(1, seed, EnvConfig(case=case, rules=EpisodeRules(**controller)))
    assert env.seeds[0] == worker_seed_of
    rec = Recorder()
    batch = env.reset(plans=[plan] if plan is not None else None)
    rec.state(env.snapshot(0))
    rec.features(batch.callsigns, batch.ownship, batch.intruders, batch.mask)
    episode = None
    while len(rec.steps) < max_steps:
        t, acting = env.time_s[0], batch.callsigns
        out = env.step(table[[int(cs[2:]) for cs in acting], int(t)])
        for _, cs, cause, t_s in env.removals:
            rec.removal(t_s, cs, cause)
        rec.step(t, acting, out.rewards, out.terminated, out.truncated)
        if out.episodes:
            episode = {k: v for k, v in out.episodes[0].items() if k not in ("env_seed", "episode", "env")}
            break
        batch = out.batch
        rec.state(env.snapshot(0))
        rec.features(batch.callsigns, batch.ownship, batch.intruders, batch.mask)
    return rec.arrays(), episode, env.plans[0]


def los_events(states) -> set:
    """(second, callsign number, callsign number) of every pair within the protection zone, from the states."""
    events = set()
    for step in np.unique(states[:, 0]):
        s = states[states[:, 0] == step]
        los, _ = metrics.separation_masks(s[:, 3:5])
        for i, j in zip(*np.nonzero(np.triu(los, 1)), strict=True):
            events.add((s[i, 1], *sorted((int(s[i, 2]), int(s[j, 2])))))
    return events


def first_seen(states) -> dict[int, float]:
    """Callsign number -> the first second it was in the sky."""
    seen = {}
    for t, c in zip(states[:, 1], states[:, 2], strict=True):
        seen.setdefault(int(c), float(t))
    return seen


def compare_with_bluesky(bluesky_workdir, tmp_path, seed, controller, plan=None, table=None, max_steps=4000,
                         case="training"):
    """Fly worker 0 of ``seed`` (or ``plan``) of ``case`` with the advisories ``table`` on both sides; assert the
    bounds."""
    worker_seed = int(np.random.SeedSequence(seed).generate_state(1)[0])
    table = action_table(3, 20000) if table is None else table
    np.save(tmp_path / "table.npy", table)
    bs = run_script("fastsim_env", cwd=tmp_path, timeout_s=900, args=dict(
        workdir=str(bluesky_workdir), out=str(tmp_path), worker_seed=worker_seed, controller=controller,
        plan=plan_to_json(plan) if plan is not None else None, table=str(tmp_path / "table.npy"),
        max_steps=max_steps, case=case))["main"]
    assert "error" not in bs, bs["error"]
    ref = dict(np.load(tmp_path / "bluesky.npz"))
    fast, episode, fast_plan = fly_fast(worker_seed, seed, controller, plan, table, max_steps, case)

    assert np.array_equal(fast["steps"], ref["steps"]), "the same seconds acted on"
    for key in ("rows", "states", "feats"):
        assert fast[key].shape == ref[key].shape, key
    rows, states, feats = fast["rows"], fast["states"], fast["feats"]
    assert np.array_equal(rows[:, [0, 1, 3, 4]], ref["rows"][:, [0, 1, 3, 4]]), "acting rows, terminated, truncated"
    assert np.array_equal(states[:, [0, 1, 2, 9, 10]], ref["states"][:, [0, 1, 2, 9, 10]]), \
        "aircraft, seconds, LNAV and the active waypoint"
    assert np.array_equal(feats[:, :2], ref["feats"][:, :2])
    d_pos = np.hypot(*(states[:, 3:5] - ref["states"][:, 3:5]).T)
    d_cas = np.abs(states[:, 8] - ref["states"][:, 8])
    d_hdg = np.abs((states[:, 7] - ref["states"][:, 7] + 180.0) % 360.0 - 180.0)
    d_rew = np.abs(rows[:, 2] - ref["rows"][:, 2])
    d_feat = np.abs(feats[:, 2:] - ref["feats"][:, 2:])
    at_1000 = states[:, 1] == 1000.0
    print(f"\nseed {seed}: {len(ref['steps'])} steps, {len(states)} aircraft-seconds, BlueSky {bs['wall_s']:.1f} s; "
          f"max |d pos| {d_pos.max():.3g} m (at t = 1000 s: {d_pos[at_1000].max(initial=0.0):.3g} m, "
          f"{at_1000.sum()} aircraft), |d CAS| {d_cas.max():.3g} m/s, |d hdg| {d_hdg.max():.3g} deg, "
          f"|d reward| {d_rew.max():.3g}, |d feature| {d_feat.max():.3g}")
    assert d_pos.max() <= POS_TOL_M
    assert d_cas.max() <= CAS_TOL_MPS
    assert d_hdg.max() <= HDG_TOL_DEG
    assert d_rew.max() <= REWARD_TOL
    assert d_feat.max() <= FEATURE_TOL
    # Events: removals (second, aircraft, cause), NMACs among them, LoS pairs and seconds, spawns.
    assert sorted(map(tuple, fast["removals"])) == sorted(map(tuple, ref["removals"]))
    los = los_events(states)
    assert los == los_events(ref["states"])
    assert first_seen(states) == first_seen(ref["states"])
    if bs["episode"] is not None or episode is not None:
        assert episode is not None and bs["episode"] is not None
        assert episode.keys() == bs["episode"].keys()
        for key, value in episode.items():
            assert value == pytest.approx(bs["episode"][key], rel=1e-12, abs=1e-12), key
    causes = [CAUSES[int(c)] for c in fast["removals"][:, 2]]
    print(f"  removals {dict((c, causes.count(c)) for c in CAUSES)}, LoS pair-seconds {len(los)}, "
          f"episode {episode}")
    return dict(fast=fast, ref=ref, episode=episode, plan=fast_plan, causes=causes, los=los)


def crossing_plan() -> airspace.EpisodePlan:
    """Two diameters at right angles: a head-on-free NMAC at the centre (AC000, AC001 on HOLD), an aircraft
    hovering near route B's entry that blocks the next spawn there until its deadline removes it while alone
    in the sky, a fast and a slow flight on route A, and one that spawns past the one that waits."""
    r = airspace.SECTOR_RADIUS_M
    a = np.array([[-r, 0.0], [r, 0.0]])  # west to east
    b = np.array([[0.0, -r], [0.0, r]])  # south to north
    kt = KT_TO_MPS
    spec = [(10.0, a, 100), (10.0, b, 100), (200.0, b, 100), (300.0, a, 120), (400.0, b, 90), (420.0, a, 62)]
    flights = tuple(airspace.Flight(airspace.callsign(k), t, wps, cas * kt, route_index=int(wps is b))
                    for k, (t, wps, cas) in enumerate(spec))
    return airspace.EpisodePlan(case="training", seed=0, index=0, routes=(a, b), flights=flights)


def crossing_table(horizon_s: int = 20000) -> np.ndarray:
    table = action_table(5, horizon_s)
    table[0] = table[1] = table[3] = HOLD  # the NMAC pair meets at the centre; AC003 arrives
    table[2] = DECREASE  # 100 kt to hover in 20 steps of 5 kt, about 500 m past route B's entry
    table[5, :] = HOLD
    table[5, 420:440] = DECREASE  # 62 kt down through the Mach band (a 1.03 m/s target goes to 2 m/s), to hover
    # then to 115 kt, slower than AC003 ahead: it arrives before AC002's deadline, which leaves AC002 alone
    table[5, 440:463] = INCREASE
    return table


def turns_plan() -> airspace.EpisodePlan:
    """Case (c) routes through the corners of BlueSky's fly-by logic (waypoints in NM, CAS in kt)."""
    spec = [
        (5.0, [[-25, 10], [0, 10], [-24, 12]], 110),  # AC000: a 175 deg turn back, its turn begins 17.6 km early
        (5.0, [[25, -20], [24.95, -20], [0, -10]], 100),  # AC001: 93 m to its turn: the next waypoint in step one
        (30.0, [[-10, -25], [-10, -5], [-10.3, -5.1]], 120),  # AC002: its destination 0.3 NM past a 160 deg turn
        (60.0, [[20, 20], [5, 5], [5, 25]], 90),  # AC003: a 135 deg turn, slowed to a hover in it, then on
        (80.0, [[-20, -20], [0, 0], [20, -20]], 60),  # AC004: 90 deg at 60 kt, then up to 135 kt in the turn
        (100.0, [[0, 28], [0.5, 0], [0, -28]], 70),  # AC005: nearly straight, slowed: removed at its deadline
        (120.0, [[28, 5], [-5, 3], [10, -25]], 100),  # AC006: a 120 deg turn under random advisories
    ]
    flights = tuple(airspace.Flight(airspace.callsign(k), t, np.array(wps, float) * NM_TO_M, cas * KT_TO_MPS,
                                    route_index=k) for k, (t, wps, cas) in enumerate(spec))
    return airspace.EpisodePlan("c", 0, 0, tuple(f.waypoints_m for f in flights), flights)


def turns_table(horizon_s: int = 20000) -> np.ndarray:
    table = np.full((20, horizon_s), HOLD)
    table[3, 860:880] = DECREASE  # 90 kt to a hover just after its waypoint switch (868 s)
    table[3, 950:975] = INCREASE
    table[4, 1735:1750] = INCREASE  # from 60 kt, as its turn starts (1735 s)
    table[5, 300:306] = DECREASE  # 70 to 40 kt: late
    table[6] = action_table(11, horizon_s, 1)[0]
    return table


TURNS_CONTROLLER = dict(eta_buffer_s=60.0, remove_stopped_in_los=True)
# What BlueSky 1.1.1 did with turns_plan() and turns_table() (test_constructed_turns_fly_as_in_bluesky measures
# them): the second each aircraft's second waypoint became active, and its removals.
TURNS_SWITCH_S = {0: 503.0, 1: 6.0, 2: 599.0, 3: 868.0, 4: 1735.0, 5: 2415.0}
TURNS_REMOVALS = {0: (1009.0, "destination"), 1: (955.0, "destination"), 2: (618.0, "destination"),
                  3: (1514.0, "destination"), 4: (2480.0, "destination"), 5: (2978.0, "eta"),
                  6: (1854.0, "stopped_in_los")}


# --- against BlueSky (slow) ------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("seed, eta_buffer_s", [(10, 1200.0), (24, 120.0)])
def test_random_traffic_flies_as_in_bluesky(bluesky_workdir, tmp_path, seed, eta_buffer_s):
    out = compare_with_bluesky(bluesky_workdir, tmp_path, seed, dict(eta_buffer_s=eta_buffer_s), max_steps=9000)
    assert len(out["fast"]["steps"]) >= 1000 and (out["fast"]["states"][:, 1] == 1000.0).any()
    assert len(set(out["fast"]["states"][:, 2])) >= 3, "a plan with traffic"
    assert out["causes"], "aircraft left the sky"


@pytest.mark.slow
@pytest.mark.parametrize("case, seed, controller", [
    ("a", 0, {}),
    ("b", 0, {}),
    ("c", 1, dict(remove_stopped_in_los=True)),
])
def test_case_traffic_flies_as_in_bluesky(bluesky_workdir, tmp_path, case, seed, controller):
    """A random episode of each evaluation case (the worker seed's first plan, as SeparationEnv draws it) with
    random advisories: every aircraft's route flown through its waypoint, fly-by turns and all."""
    out = compare_with_bluesky(bluesky_workdir, tmp_path, seed, controller, max_steps=9000, case=case)
    states = out["fast"]["states"]
    assert out["plan"].case == case and out["episode"] is not None, "a whole episode"
    switched = {int(c) for c in states[states[:, 10] == 1, 2]}
    assert len(switched) >= 3, "aircraft past their first waypoint"
    assert {"destination", "eta"} <= set(out["causes"])
    assert ("nmac" if case != "c" else "stopped_in_los") in out["causes"]


@pytest.mark.slow
def test_constructed_turns_fly_as_in_bluesky(bluesky_workdir, tmp_path):
    out = compare_with_bluesky(bluesky_workdir, tmp_path, 0, TURNS_CONTROLLER, plan=turns_plan(), table=turns_table(),
                               max_steps=8000, case="c")
    states = out["ref"]["states"]
    switch = {int(c): float(states[(states[:, 2] == c) & (states[:, 10] == 1), 1].min()) for c in set(states[:, 2])
              if (states[(states[:, 2] == c), 10] == 1).any()}
    removals = {int(c): (t, CAUSES[int(k)]) for t, c, k in out["ref"]["removals"]}
    print(f"  BlueSky: second waypoint active at {switch}; removals {removals}")
    assert switch == TURNS_SWITCH_S and removals == TURNS_REMOVALS


@pytest.mark.slow
def test_constructed_events_fly_as_in_bluesky(bluesky_workdir, tmp_path):
    out = compare_with_bluesky(bluesky_workdir, tmp_path, 0, dict(eta_buffer_s=60.0), plan=crossing_plan(),
                               table=crossing_table(), max_steps=8000)
    removals = {int(c): (t, CAUSES[int(k)]) for t, c, k in out["fast"]["removals"]}
    assert removals[0][1] == removals[1][1] == "nmac" and removals[0][0] == removals[1][0]
    assert removals[2][1] == "eta" and removals[3][1] == "destination"
    assert any(p[1:] == (0, 1) for p in out["los"])
    seen = first_seen(out["fast"]["states"])
    assert seen[5] < seen[4], "AC005 spawned past AC004, which waited for the hovering AC002 to leave its entry"
    # AC002's removal left the sky empty, and AC004 was created in the step's next second.
    assert seen[4] == removals[2][0] + 1.0


def replay_fast(plan, controller, table=None, policy=None):
    """The fast side of tests/bluesky_scripts/fastsim_plugin.py: FastVectorEnv(plugin_replay=True) with the same
    advisories."""
    env = FastVectorEnv(1, 0, EnvConfig(case=plan.case, rules=EpisodeRules(**controller)), plans=[plan],
                        plugin_replay=True)
    model = checkpoint_policy(policy) if policy else None
    rec = Recorder()
    batch = env.reset()
    while True:
        rec.state(env.snapshot(0))
        if len(batch.callsigns):
            rec.features(batch.callsigns, batch.ownship, batch.intruders, batch.mask)
        if model is not None:
            from marl_sa.rl.policy import policy_actions
            actions = policy_actions(model, batch.ownship, batch.intruders, batch.mask, deterministic=True)
        else:
            actions = table[[int(cs[2:]) for cs in batch.callsigns], int(env.time_s[0])]
        out = env.step(actions)
        for _, cs, cause, t_s in env.removals:
            rec.removal(t_s, cs, cause)
        if out.episodes:
            drop = ("env", "env_seed", "episode", "case", "seed", "index", "queue_index")
            return rec.arrays(), {k: v for k, v in out.episodes[0].items() if k not in drop}
        batch = out.batch


def checkpoint_policy(path):
    from marl_sa.rl.checkpoint import load_policy

    return load_policy(path)[0].eval()


def compare_with_plugin(run_bluesky, tmp_path, plan, controller, table=None, policy=None):
    """Replay ``plan`` through the MARLSA plugin in BlueSky and in FastVectorEnv(plugin_replay=True): positions,
    features, removals and the episode's metrics."""
    if table is not None:
        np.save(tmp_path / "table.npy", table)
    bs = run_bluesky("fastsim_plugin", timeout_s=1500, plan=plan_to_json(plan), controller=controller,
                     table=str(tmp_path / "table.npy"), policy=policy)
    ref = dict(np.load(tmp_path / "bluesky.npz"))
    fast, episode = replay_fast(plan, controller, table, policy)
    # BlueSky's states are every second's; the fast side's the seconds with aircraft (it skips empty sky)
    for key in ("states", "feats"):
        assert fast[key].shape == ref[key].shape, key
    states, feats = fast["states"], fast["feats"]
    assert np.array_equal(states[:, [1, 2, 9, 10]], ref["states"][:, [1, 2, 9, 10]]), \
        "aircraft, seconds, LNAV, waypoint"
    assert np.array_equal(feats[:, 1], ref["feats"][:, 1])
    d_pos = np.hypot(*(states[:, 3:5] - ref["states"][:, 3:5]).T)
    d_feat = np.abs(feats[:, 2:] - ref["feats"][:, 2:])
    print(f"\n{plan.case} {plan.seed} {plan.index}: {len(states)} aircraft-seconds, BlueSky {bs['wall_s']:.1f} s; "
          f"max |d pos| {d_pos.max():.3g} m, |d feature| {d_feat.max():.3g}; episode {episode}")
    assert d_pos.max() <= POS_TOL_M and d_feat.max() <= FEATURE_TOL
    assert sorted(map(tuple, fast["removals"])) == sorted(map(tuple, ref["removals"]))
    assert episode.keys() == bs["episode"].keys()
    for key, value in episode.items():
        assert value == pytest.approx(bs["episode"][key], rel=1e-12, abs=1e-12), key
    return dict(fast=fast, ref=ref, episode=episode)


@pytest.mark.slow
@pytest.mark.parametrize("case, index", [("a", 1), ("b", 0), ("c", 1)])
def test_plugin_replay_flies_as_the_plugin_in_bluesky(run_bluesky, tmp_path, case, index):
    """FastVectorEnv(plugin_replay=True) is the evaluation's BlueSky path: the plugin's local view (features,
    LoS and NMACs on its stereographic projection), each flight created at its time stamp, the desired CAS
    the created one; random advisories."""
    controller = dict(remove_stopped_in_los=case in airspace.EARLY_TERMINATION_CASES)
    out = compare_with_plugin(run_bluesky, tmp_path, airspace.plan_episode(case, 0, index), controller,
                              table=action_table(3, 20000))
    assert len(out["fast"]["removals"]) and out["episode"]["los_time_s"] > 0


@pytest.mark.slow
def test_shipped_policy_replays_as_in_the_plugin(run_bluesky, tmp_path):
    """The shipped policy advising every second from what each side shows it, through the plugin in BlueSky and
    in FastVectorEnv(plugin_replay=True): the same episode (a case (a) episode whose LoS seconds the sector
    projection's view gets wrong by 4 s: a near-tie advisory flips)."""
    policy = str(Path(__file__).resolve().parent.parent / "checkpoints" / "transformer-1" / "policy")
    compare_with_plugin(run_bluesky, tmp_path, airspace.plan_episode("a", 0, 2), {}, policy=policy)


@pytest.mark.slow
def test_ec35_speed_response_matches_bluesky(run_bluesky):
    """One EC35 on a diameter, selected CAS stepped far up and down (past the 3.5 m/s^2 limit), to hover,
    above vmax and into the Mach band, flown in BlueSky and by fastsim.fly_second: every second's CAS,
    position and heading, and the second LNAV goes off."""
    schedule = {5: 60.0, 30: 0.0, 60: 139.9, 120: 95.0, 150: 100.0, 151: 105.0, 152: 100.0, 153: 95.0,
                200: 1.0 / KT_TO_MPS, 260: 0.05 / KT_TO_MPS, 300: 110.0}
    r = airspace.SECTOR_RADIUS_M
    a = np.radians(30.0)
    wps = np.array([[-r, 0.0], [r, 0.0]]) @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    flown = run_bluesky("ec35_speed", plugins=(), wps=wps.tolist(), schedule=schedule)
    ref = np.array(flown["rows"])

    lat, lon = fastsim.geo.enu_to_latlon(wps[:, 0], wps[:, 1], 0.0, 0.0)
    lat0, lon0, wplat, wplon = (float(format(x, ".8f")) for x in (lat[0], lon[0], lat[1], lon[1]))
    atm = fastsim.atmosphere(float(format(1500.0, ".2f")) * fastsim.BLUESKY_FT_M)
    route = fastsim.leg(np.array([lat0]), np.array([lon0]), np.array([wplat]), np.array([wplon]))
    cas = float(format(100.0, ".4f")) * fastsim.BLUESKY_KT_MPS
    hdg0 = float(format(float(fastsim.geo.bearing_deg(*(wps[1] - wps[0]))), ".4f"))
    state = (np.array([lat0]), np.array([lon0]), np.array([hdg0]),
             fastsim.cas_to_tas(np.array([cas]), atm), np.array([True]))
    selspd = np.array([cas])
    rows = []
    for k in range(len(ref)):
        if k in schedule:
            selspd = np.array([schedule[k] * KT_TO_MPS])
        out = fastsim.fly_second(*state, selspd, route, atm)
        state = (out.lat_deg, out.lon_deg, out.hdg_deg, out.tas_mps, out.lnav)
        rows.append([out.lat_deg[0], out.lon_deg[0], out.hdg_deg[0], out.tas_mps[0], out.cas_mps[0],
                     float(out.lnav[0])])
    rows = np.array(rows)
    east, north = fastsim.geo.latlon_to_enu(rows[:, 0], rows[:, 1], 0.0, 0.0)
    ref_east, ref_north = fastsim.geo.latlon_to_enu(ref[:, 0], ref[:, 1], 0.0, 0.0)
    d_pos = np.hypot(east - ref_east, north - ref_north)
    d_cas = np.abs(rows[:, 4] - ref[:, 4])
    print(f"\nEC35 response, {len(ref)} s: max |d pos| {d_pos.max():.3g} m, |d CAS| {d_cas.max():.3g} m/s, "
          f"LNAV off at {len(ref)} s in both: {rows[-1, 5] == ref[-1, 5] == 0.0}")
    assert len(ref) > 1500 and ref[-1, 5] == 0.0 and (ref[:-1, 5] == 1.0).all()
    assert np.array_equal(rows[:, 5], ref[:, 5]), "LNAV goes off in the same second"
    assert d_pos.max() <= POS_TOL_M and d_cas.max() <= CAS_TOL_MPS
    assert np.abs(rows[:, 2] - ref[:, 2]).max() <= HDG_TOL_DEG
    # What BlueSky did, in numbers (kt): 6.66 kt/s of CAS while accelerating, hover at exactly 0, the top
    # CAS 136.85 kt (vmax 71.95 m/s applied to TAS), and a 1 m/s target read as Mach 1 (to vmax).
    cas_kt = ref[:, 4] / KT_TO_MPS
    assert cas_kt[5] == pytest.approx(93.342, abs=1e-3) and cas_kt[11] == pytest.approx(60.0, abs=1e-9)
    assert (ref[40:60, 4] == 0.0).all()
    assert cas_kt[119] == pytest.approx(136.848, abs=1e-3)
    assert cas_kt[259] == pytest.approx(136.848, abs=1e-3), "a 1 m/s target flew at vmax"


# --- against the shared controller (fast) ----------------------------------------------------------------
class ReferenceEnv(FastVectorEnv):
    """FastVectorEnv's flight with env.py's episode: per environment one `EpisodeTracker`, keyed by callsign,
    updated once per simulated second from `snapshot(k)` as SeparationEnv._advance updates its own (spawns held
    clear of the last snapshot's aircraft less what it removed; under plugin_replay, as the plugin's host does:
    desired CAS registered at creation, its local view about the first tick's aircraft). Several times slower
    than the batched second: the yardstick it is held to."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.trackers = [EpisodeTracker(self.config.rules) for _ in range(self.n_envs)]
        self.slot_by_cs: list[dict[str, int]] = [{} for _ in range(self.n_envs)]
        self.ticks: list = [None] * self.n_envs  # each environment's last Tick
        self.last: list = [(None, {})] * self.n_envs  # its last second's snapshot, and what that tick removed

    def _new_episode(self, k, plan=None):
        super()._new_episode(k, plan)
        self.trackers[k].reset()
        self.slot_by_cs[k] = {}
        self.ticks[k], self.last[k] = None, (None, {})

    def _episode_row(self, k):
        return self.trackers[k].summary()

    def _route_remaining_m(self, k, callsign):
        """sim.route_remaining_m for aircraft ``callsign`` of environment k: through its waypoints left."""
        s = [self.slot_by_cs[k][callsign]]
        return float(route_remaining_m(self._lat[k, s], self._lon[k, s], self._route[0][k, s], self._route[1][k, s],
                                       self._iact[k, s], self._nwp[k, s])[0])

    def _advance(self, envs, with_reward):
        for k in envs.tolist():
            self._advance_one(k, with_reward)

    def _advance_one(self, k, with_reward):
        """SeparationEnv._advance for environment k: one second, then on through empty sky."""
        sub = np.array([k])
        tracker = self.trackers[k]
        while True:
            due = self._due(k)
            if due.any():
                snap, removed = self.last[k]  # env.py's _sky_positions_m
                if snap is None or snap.n == 0 or self.plugin_replay:
                    occupied = np.zeros((0, 2))
                else:
                    occupied = snap.pos_m[[cs not in removed for cs in snap.callsigns]]
                created = int(self._n_created[k])
                self._spawn(k, np.flatnonzero(due), occupied)
                for s in range(created, int(self._n_created[k])):
                    cs = self._cs[k * self.n_slots + s]
                    self.slot_by_cs[k][cs] = s
                    if self.plugin_replay:  # the plugin's create hook: desired CAS = the CAS of CRE
                        tracker.register(cs, float(self._selspd[k, s]))
            self._fly(sub)
            self._time[sub] += DT_S
            snap = self.snapshot(k)
            if self.plugin_replay and snap.n:  # advisor.Host._tick: its centre, then its local view
                if np.isnan(self._view_centre[k, 0]):
                    self._view_centre[k] = float(snap.lat_deg.mean()), float(snap.lon_deg.mean())
                pos, vel, hdg = plugin_view(snap.lat_deg, snap.lon_deg, snap.vel_mps, snap.heading_deg,
                                            *self._view_centre[k])
                snap = replace(snap, pos_m=pos, vel_mps=vel, heading_deg=hdg, centre_lat_deg=self._view_centre[k, 0],
                               centre_lon_deg=self._view_centre[k, 1])
            tick = tracker.update(snap, with_reward=True, route_remaining_m=lambda cs: self._route_remaining_m(k, cs))
            for cs, cause in tick.removed.items():
                s = self.slot_by_cs[k][cs]
                self._active[k, s] = False
                self._removed[k, s] = True
                self.removals.append((k, cs, cause, tick.time_s))
            if with_reward:
                in_nmac = {cs for pair in tick.events.nmac_pairs for cs in pair}
                for cs, value in tick.rewards.items():
                    self._reward[k, self.slot_by_cs[k][cs]] = value
                    self._in_nmac[k, self.slot_by_cs[k][cs]] = cs in in_nmac
                with_reward = False
            self.last[k] = (snap, tick.removed)
            pending = self._next_due_s[k] < np.inf
            if tick.callsigns or not pending or tick.time_s >= self._limit[k]:
                break
        self.ticks[k] = tick

    def _observe(self, envs):
        """The rows of the environments' last Ticks, stacked as VectorEnv's _assemble does."""
        if envs.size == self.n_envs:
            flat = np.flatnonzero(self._active.ravel())
        else:
            flat = (envs[:, None] * self.n_slots + np.arange(self.n_slots))[self._active[envs]]
        ticks = [self.ticks[k] for k in envs.tolist() if self.ticks[k] is not None]
        k_max = max((t.intruders.shape[1] for t in ticks), default=0)
        ownship = np.zeros((flat.size, OWNSHIP_DIM), np.float32)
        intruders = np.zeros((flat.size, k_max, INTRUDER_DIM), np.float32)
        mask = np.zeros((flat.size, k_max), bool)
        row = 0
        for t in ticks:
            n, kk = t.intruders.shape[:2]
            assert list(t.callsigns) == [self._cs[f] for f in flat[row:row + n]], "a tick's rows are its slots"
            ownship[row:row + n] = t.ownship
            intruders[row:row + n, :kk] = t.intruders
            mask[row:row + n, :kk] = t.mask
            row += n
        return flat, ownship, intruders, mask


def same_batch(a: Batch, b: Batch) -> bool:
    return (a.callsigns == b.callsigns and np.array_equal(a.ownship, b.ownship)
            and np.array_equal(a.intruders, b.intruders) and np.array_equal(a.mask, b.mask)
            and np.array_equal(a.env_index, b.env_index) and np.array_equal(a.episode, b.episode))


def same_row(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]) for k in a)


def run_random(env: FastVectorEnv, n_steps: int, p_decrease: float = 1 / 3, plans=None, seed: int = 0):
    rng = np.random.default_rng(seed)
    batch = env.reset(plans=plans)
    out = [(batch, [])]
    for _ in range(n_steps):
        acts = rng.choice(3, size=len(batch.callsigns), p=[p_decrease, 1 - 2 * p_decrease, p_decrease])
        step = env.step(acts)
        out.append((step, list(env.removals)))
        batch = step.batch
    return out


@pytest.mark.parametrize("name, config, n_steps, p_decrease", [
    ("default", EnvConfig(), 1500, 1 / 3),
    ("time limit", EnvConfig(max_episode_s=300.0), 1200, 1 / 3),
    # The deadline and stop-in-LoS rules also fire in test_batched_routes_are_the_shared_controller.
    pytest.param("deadline", EnvConfig(rules=EpisodeRules(eta_buffer_s=-900.0)), 1500, 0.45, marks=pytest.mark.slow),
    pytest.param("stop in LoS", EnvConfig(rules=EpisodeRules(remove_stopped_in_los=True)), 1500, 0.45,
                 marks=pytest.mark.slow),
])
def test_batched_tick_is_the_shared_controller(name, config, n_steps, p_decrease):
    fast = run_random(FastVectorEnv(3, 7, config), n_steps, p_decrease)
    ref = run_random(ReferenceEnv(3, 7, config), n_steps, p_decrease)
    assert same_batch(fast[0][0], ref[0][0])
    causes, n_final, n_episodes, on_boundary = set(), 0, 0, False
    for t, ((f, f_rem), (r, r_rem)) in enumerate(zip(fast[1:], ref[1:], strict=True)):
        assert np.array_equal(f.rewards, r.rewards) and np.array_equal(f.nmac, r.nmac), t
        assert np.array_equal(f.terminated, r.terminated) and np.array_equal(f.truncated, r.truncated), t
        assert same_batch(f.batch, r.batch) and same_batch(f.final, r.final), t
        assert f_rem == r_rem, t
        assert len(f.episodes) == len(r.episodes) and all(map(same_row, f.episodes, r.episodes)), t
        causes |= {c for _, _, c, _ in f_rem}
        n_final += len(f.final.callsigns)
        n_episodes += len(f.episodes)
        # Aircraft-seconds exactly 10 kt off (two 5 kt steps): the two adherences part, in both paths alike.
        on_boundary |= any(ep["speed_adherence_strict"] < ep["speed_adherence"] for ep in f.episodes)
    expected = {"default": {"causes": {"nmac"}}, "time limit": {"finals": 1, "episodes": 3, "on_boundary": True},
                "deadline": {"causes": {"eta"}}, "stop in LoS": {"causes": {"stopped_in_los"}}}[name]
    assert expected.get("causes", set()) <= causes
    assert n_final >= expected.get("finals", 0) and n_episodes >= expected.get("episodes", 0)
    assert on_boundary or not expected.get("on_boundary")


def test_batched_tick_is_the_shared_controller_on_constructed_events():
    config = EnvConfig(rules=EpisodeRules(eta_buffer_s=60.0))
    table = crossing_table()

    def run(reference):
        env = (ReferenceEnv if reference else FastVectorEnv)(1, 0, config)
        batch = env.reset(plans=[crossing_plan()])
        out = []
        while not out or not out[-1][0].episodes:
            step = env.step(table[[int(cs[2:]) for cs in batch.callsigns], int(env.time_s[0])])
            out.append((step, list(env.removals)))
            batch = step.batch
        return out

    fast, ref = run(False), run(True)
    assert len(fast) == len(ref)
    for (f, f_rem), (r, r_rem) in zip(fast, ref, strict=True):
        assert np.array_equal(f.rewards, r.rewards) and same_batch(f.batch, r.batch) and f_rem == r_rem
        assert np.array_equal(f.nmac, r.nmac)
    assert all(map(same_row, fast[-1][0].episodes, ref[-1][0].episodes))
    removals = {cs: (cause, t) for step in fast for _, cs, cause, t in step[1]}
    assert removals["AC000"][0] == removals["AC001"][0] == "nmac" and removals["AC002"][0] == "eta"
    # AC004 waited at its entry while AC002 hovered there, and AC005 spawned past it.
    spawned = {}
    for step, _ in fast:
        for cs in step.batch.callsigns:
            spawned.setdefault(cs, len(spawned))
    assert spawned["AC005"] < spawned["AC004"]


def scaled(plan: airspace.EpisodePlan, factor: float) -> airspace.EpisodePlan:
    """``plan`` shrunk in space and time (routes, spawn times): the same geometry, episodes ``factor`` as long."""
    flights = tuple(airspace.Flight(f.callsign, round(f.spawn_time_s * factor, 2), f.waypoints_m * factor,
                                    f.desired_cas_mps, route_index=f.route_index) for f in plan.flights)
    return airspace.EpisodePlan(plan.case, plan.seed, plan.index, tuple(r * factor for r in plan.routes), flights)


def mixed_queue(n: int = 4):
    """Episodes of every case, shrunk to 0.15 (9 NM routes, spawns 9 to 180 s apart): routed and straight plans
    side by side in one FastVectorEnv."""
    for i in range(n):
        for case in ("c", "a", "b", "training"):
            yield scaled(airspace.plan_episode(case, 1, i), 0.15)


def run_queue(env: FastVectorEnv, n_steps: int, p_decrease: float = 0.4, seed: int = 0):
    rng = np.random.default_rng(seed)
    batch = env.reset()
    out = [(batch, [])]
    for _ in range(n_steps):
        acts = rng.choice(3, size=len(batch.callsigns), p=[p_decrease, 1 - 2 * p_decrease, p_decrease])
        step = env.step(acts)
        out.append((step, list(env.removals)))
        batch = step.batch
    return out


@pytest.mark.parametrize("plugin_replay", [False, True])
def test_batched_routes_are_the_shared_controller(plugin_replay):
    """Cases a, b, c and the training sector in one FastVectorEnv (a plan queue): the batched path gives the
    shared EpisodeTracker's bits, every removal rule firing, fly-by turns on and off the merge point; as env.py
    runs it, and as the plugin does (its local view, desired CAS and spawns)."""
    config = EnvConfig(case="a", rules=EpisodeRules(remove_stopped_in_los=True, eta_buffer_s=0.0))
    env = FastVectorEnv(3, 7, config, plans=mixed_queue(), plugin_replay=plugin_replay)
    fast = run_queue(env, 1200)
    ref = run_queue(ReferenceEnv(3, 7, config, plans=mixed_queue(), plugin_replay=plugin_replay), 1200)
    assert same_batch(fast[0][0], ref[0][0])
    causes, cases = set(), set()
    for t, ((f, f_rem), (r, r_rem)) in enumerate(zip(fast[1:], ref[1:], strict=True)):
        assert np.array_equal(f.rewards, r.rewards) and np.array_equal(f.nmac, r.nmac), t
        assert np.array_equal(f.terminated, r.terminated) and np.array_equal(f.truncated, r.truncated), t
        assert same_batch(f.batch, r.batch) and same_batch(f.final, r.final), t
        assert f_rem == r_rem, t
        assert len(f.episodes) == len(r.episodes) and all(map(same_row, f.episodes, r.episodes)), t
        causes |= {c for _, _, c, _ in f_rem}
        cases |= {ep["case"] for ep in f.episodes}
    assert causes == {"nmac", "destination", "eta", "stopped_in_los"} and {"a", "b", "c"} <= cases
    assert any((env.snapshot(k).active_wp == 1).any() for k in range(3)), "aircraft past their first waypoint"


def test_constructed_turns_as_bluesky_flew_them():
    """turns_plan() with turns_table(): each second waypoint becomes active, and each aircraft leaves, in the
    second it did in BlueSky 1.1.1 (test_constructed_turns_fly_as_in_bluesky)."""
    env = FastVectorEnv(1, 0, EnvConfig(case="c", rules=EpisodeRules(**TURNS_CONTROLLER)))
    table = turns_table()
    batch = env.reset(plans=[turns_plan()])
    switch, removals = {}, {}
    while True:
        snap = env.snapshot(0)
        for cs, wp in zip(snap.callsigns, snap.active_wp, strict=True):
            if wp == 1:
                switch.setdefault(int(cs[2:]), snap.time_s)
        step = env.step(table[[int(cs[2:]) for cs in batch.callsigns], int(env.time_s[0])])
        removals.update({int(cs[2:]): (t, cause) for _, cs, cause, t in env.removals})
        if step.episodes:
            break
        batch = step.batch
    assert switch == TURNS_SWITCH_S and removals == TURNS_REMOVALS


# --- alone (fast) ----------------------------------------------------------------------------------------
def test_interface_shapes_and_masks():
    with FastVectorEnv(4, 3) as env:
        assert env.pids == [] and env.seeds == [int(s) for s in np.random.SeedSequence(3).generate_state(4)]
        with pytest.raises(RuntimeError, match="before reset"):
            env.step(np.zeros(0, np.int64))
        batch = env.reset()
        for _ in range(400):
            b = len(batch.callsigns)
            assert batch.ownship.shape == (b, 2) and batch.ownship.dtype == np.float32
            assert batch.intruders.shape == (b, batch.mask.shape[1], 7) and batch.intruders.dtype == np.float32
            assert batch.mask.dtype == bool and batch.env_index.dtype == np.int64 and batch.episode.dtype == np.int64
            assert (np.diff(batch.env_index) >= 0).all(), "env-major"
            assert not batch.intruders[~batch.mask].any(), "padding is zeros"
            assert (batch.mask.sum(axis=1) == np.bincount(batch.env_index, minlength=4)[batch.env_index] - 1).all(), \
                "every other aircraft of the environment is an intruder (the sector is inside 60 NM)"
            assert (batch.mask[:, :-1] >= batch.mask[:, 1:]).all() if batch.mask.shape[1] else True
            for k in range(4):
                cs = [c for c, e in zip(batch.callsigns, batch.env_index, strict=True) if e == k]
                assert len(set(cs)) == len(cs)
            step = env.step(np.full(b, HOLD))
            assert step.rewards.shape == step.terminated.shape == step.truncated.shape == (b,)
            assert step.final.ownship.shape == (0, 2) and step.final.intruders.shape[0] == 0
            batch = step.batch
        assert batch.mask.shape[1] >= 1, "some traffic by now"
        with pytest.raises(ValueError, match="actions"):
            env.step(np.full(len(batch.callsigns) + 1, HOLD))
        with pytest.raises(ValueError, match="0 \\(decrease\\)"):
            env.step(np.full(len(batch.callsigns), 3))
    with pytest.raises(WorkerError, match="closed"):
        env.step(np.full(len(batch.callsigns), HOLD))


def straight(cs="AC000", actype=fastsim.ACTYPE, wps=((-20, 0), (0, 0), (20, 0))):
    return airspace.Flight(cs, 0.0, np.array(wps, float) * NM_TO_M, 100 * KT_TO_MPS, actype=actype)


def test_plugin_replay_sees_what_the_plugin_sees():
    """plugin_replay=True: the features and separation events are computed on the plugin's local view
    (advisor.local_view about the first tick's aircraft, bit for bit), and a flight is created at its time even
    where an aircraft hovers at its entry (a .scn replay has no spawn clearance)."""
    from marl_sa.deploy import advisor

    env = FastVectorEnv(1, 0, EnvConfig(case="c"), plans=[scaled(airspace.plan_episode("c", 0, 3), 0.3)],
                        plugin_replay=True)
    batch, seen = env.reset(), 0
    centre = tuple(env._view_centre[0])
    while not env.queue_done:
        snap = env.snapshot(0)
        if snap.n:
            view = advisor.local_view(snap, *centre)
            flat = env._rows
            assert np.array_equal(env._pos[flat], view.pos_m) and np.array_equal(env._view_hdg[flat], view.heading_deg)
            assert np.array_equal(env._view_vel[flat], view.vel_mps)
            seen += 1
        batch = env.step(np.full(len(batch.callsigns), HOLD)).batch
        assert env.queue_done or tuple(env._view_centre[0]) == centre, "one centre per episode"
    assert seen > 300
    spawned = {}
    for plugin_replay in (False, True):
        env = FastVectorEnv(1, 0, EnvConfig(rules=EpisodeRules(eta_buffer_s=60.0)),
                            plugin_replay=plugin_replay)
        batch, table, first = env.reset(plans=[crossing_plan()]), crossing_table(), {}
        while True:
            for cs in batch.callsigns:
                first.setdefault(cs, env.time_s[0])
            step = env.step(table[[int(cs[2:]) for cs in batch.callsigns], int(env.time_s[0])])
            if step.episodes:
                break
            batch = step.batch
        spawned[plugin_replay] = first["AC004"]
    assert spawned[True] == 401.0 < spawned[False], "due at 400 s, created in the step to 401 s: no waiting"


def test_plan_queue_flies_each_plan_once_and_stops():
    """FastVectorEnv(plans=...): every episode takes the queue's next plan; an environment whose queue ran dry
    stops (no rows, not stepped); each episode's row names its plan and queue position and is the row of that
    plan flown alone."""
    plans = [scaled(airspace.plan_episode(case, 2, i), 0.15) for i in range(2) for case in ("a", "c")]
    config = EnvConfig(case="a", max_episode_s=400.0)
    env = FastVectorEnv(2, 0, config, plans=iter(plans))
    assert not env.queue_done and env.queue_taken == 0
    batch = env.reset()
    assert env.queue_taken == 2 and [p.index for p in env.plans] == [0, 0]
    with pytest.raises(RuntimeError, match="once"):
        env.reset()
    rows, envs_stepping = [], []
    while not env.queue_done:
        step = env.step(np.full(len(batch.callsigns), HOLD))
        rows += step.episodes
        batch = step.batch
        envs_stepping.append(set(batch.env_index.tolist()))
        assert not (set(batch.env_index.tolist()) & set(np.flatnonzero(env._stopped).tolist())), "no rows"
    assert env.queue_taken == len(plans) and len(batch.callsigns) == 0
    assert sorted(r["queue_index"] for r in rows) == list(range(len(plans)))
    assert len(env.step(np.zeros(0, np.int64)).episodes) == 0, "a stopped env does not end again"
    frozen = env.time_s
    env.step(np.zeros(0, np.int64))
    assert np.array_equal(env.time_s, frozen), "stopped environments are not stepped"
    for r in rows:
        plan = plans[r["queue_index"]]
        assert (r["case"], r["seed"], r["index"]) == (plan.case, plan.seed, plan.index)
        alone = FastVectorEnv(1, 0, config)
        b = alone.reset(plans=[plan])
        while True:
            out = alone.step(np.full(len(b.callsigns), HOLD))
            if out.episodes:
                break
            b = out.batch
        drop = ("env", "env_seed", "episode", "case", "seed", "index", "queue_index")
        assert same_row({k: v for k, v in r.items() if k not in drop},
                        {k: v for k, v in out.episodes[0].items() if k not in drop})
    limited = FastVectorEnv(2, 0, config, plans=plans, limit_s=lambda plan: 100.0 + 10 * plan.index)
    batch, ends = limited.reset(), []
    while not limited.queue_done:
        step = limited.step(np.full(len(batch.callsigns), HOLD))
        ends += [(r["index"], r["sim_time_s"]) for r in step.episodes]
        batch = step.batch
    assert sorted(ends) == [(0, 100.0)] * 2 + [(1, 110.0)] * 2, "limit_s(plan) overrides max_episode_s"
    empty = FastVectorEnv(3, 0, config, plans=[])
    assert len(empty.reset().callsigns) == 0 and empty.queue_done
    with pytest.raises(ValueError, match="takes no plans"):
        FastVectorEnv(1, 0, config, plans=plans).reset(plans=plans[:1])


def test_fly_by_turn_measured_in_bluesky():
    """An EC35 at 110 kt on HOLD through a 45 deg fly-by merge point, as BlueSky 1.1.1 flew it (case a's first
    flight of episode (seed 0, index 1), created at 0 s, probed step by step): the turn begins 303.04 m before the
    waypoint (radius TAS^2 / (g0 tan 25 deg) = 731.6 m, times tan 22.5 deg), the heading turns 4.5299 deg/s
    (g0 tan 25 deg / TAS) for nine seconds and takes the rest in the tenth, LNAV goes off past the exit."""
    wps = np.array([[-54800.26954074178, 9156.640118626992], [0.0, 0.0], [32274.919882343183, -45224.36452387506]])
    lat, lon = fastsim.geo.enu_to_latlon(wps[:, 0], wps[:, 1], 0.0, 0.0)
    lat, lon = (np.array([float(format(x, ".8f")) for x in v]) for v in (lat, lon))
    atm = fastsim.atmosphere(float(format(1500.0, ".2f")) * fastsim.BLUESKY_FT_M)
    cas = np.array([float(format(110.0, ".4f")) * fastsim.BLUESKY_KT_MPS])
    tas = fastsim.cas_to_tas(cas, atm)
    legdir = fastsim.bearing_deg(lat[:1], lon[:1], lat[1:2], lon[1:2])
    nextqdr = fastsim.qdrdist(lat[1:2], lon[1:2], lat[2:3], lon[2:3])[0]
    route = fastsim.Route(np.array([lat[1:]]), np.array([lon[1:]]), np.array([[nextqdr[0], fastsim.NO_NEXT_QDR]]),
                          np.array([2]), np.array([0]), legdir, fastsim.turn_distance_m(tas, legdir, nextqdr))
    assert route.turndist_m[0] == pytest.approx(303.0401601729891, abs=1e-9)
    hdg = float(format(float(fastsim.geo.bearing_deg(*(wps[1] - wps[0]))), ".4f"))
    state = (lat[:1], lon[:1], np.array([hdg]), tas, np.array([True]), np.array([hdg]))
    headings, switched = [hdg], None
    for t in range(1, 3000):
        out, aptrk, route = fastsim.fly_route_second(*state, cas, route, atm)
        state = (out.lat_deg, out.lon_deg, out.hdg_deg, out.tas_mps, out.lnav, aptrk)
        headings.append(out.hdg_deg[0])
        if switched is None and route.iactwp[0] == 1:
            switched = t
            assert route.turndist_m[0] == 0.0, "the exit is the last waypoint: no turn there"
        if not out.lnav[0]:
            break
    assert switched == 957 and t == 1922
    bluesky_deg = [99.48610576396028, 104.01597448591414, 108.545843207868, 113.07571192982186,
                   117.60558065177572, 122.13544937372959, 126.66531809568345, 131.1951868176373,
                   135.72505553959115, 140.254924261545, 144.49349333358532, 144.49349332167716]
    assert headings[956:968] == pytest.approx(bluesky_deg, abs=1e-9)
    assert np.diff(bluesky_deg)[:9] == pytest.approx([np.degrees(fastsim.G0_MPS2 * np.tan(np.radians(25.0))
                                                                 / tas[0])] * 9, abs=1e-9)


def test_fly_route_second_on_one_waypoint_is_fly_second():
    """The whole fly-by rule on the training sector's one-waypoint diameters gives fly_second's bits: no turn
    there is rate-limited and no waypoint is passed by another clause (flying away within 4 s is passing it)."""
    rng = np.random.default_rng(0)
    flights = [f for i in range(3) for f in airspace.plan_episode("training", 3, i).flights]
    wps = np.array([f.waypoints_m for f in flights])
    lat, lon = fastsim.geo.enu_to_latlon(wps[..., 0], wps[..., 1], 0.0, 0.0)
    lat, lon = np.vectorize(lambda x: float(format(x, ".8f")))(np.stack([lat, lon]))
    atm = fastsim.atmosphere(float(format(1500.0, ".2f")) * fastsim.BLUESKY_FT_M)
    n = len(flights)
    hdg0 = np.array([float(format(float(fastsim.geo.bearing_deg(*(w[1] - w[0]))), ".4f")) for w in wps])
    cas = np.array([float(format(f.desired_cas_mps / KT_TO_MPS, ".4f")) * fastsim.BLUESKY_KT_MPS for f in flights])
    straight = fastsim.leg(lat[:, 0], lon[:, 0], lat[:, 1], lon[:, 1])
    route = fastsim.Route(lat[:, 1:], lon[:, 1:], np.full((n, 1), fastsim.NO_NEXT_QDR), np.ones(n, np.int64),
                          np.zeros(n, np.int64), straight.legdir_deg, np.zeros(n))
    tas = fastsim.cas_to_tas(cas, atm)
    a = (lat[:, 0], lon[:, 0], hdg0, tas, np.ones(n, bool))
    b = (*a, hdg0)
    selspd = cas.copy()
    for t in range(5000):
        if t % 7 == 0:  # speeds from hover to vmax and back, as the advisories move them
            selspd = fastsim.outside_mach_band(np.clip(selspd + rng.choice([-1, 0, 1], n) * 5 * KT_TO_MPS, 0, 72.0))
        ka = fastsim.fly_second(*a, selspd, straight, atm)
        kb, aptrk, route = fastsim.fly_route_second(*b, selspd, route, atm)
        for x, y in zip(ka, kb, strict=True):
            assert np.array_equal(x, y), t
        a = (ka.lat_deg, ka.lon_deg, ka.hdg_deg, ka.tas_mps, ka.lnav)
        b = (*a, aptrk)
    assert not a[4].all() and a[4].any(), "some passed their waypoint, some not yet"


def test_unflyable_plans_and_other_settings_are_refused():
    """What the fast backend cannot fly as BlueSky does is refused, naming the flight and why, never approximated."""
    assert set(fastsim.SUPPORTED_CASES) == set(airspace.CASES)
    env = FastVectorEnv(1, 0, EnvConfig(case="a"))
    for flight, why in [(straight(actype="B744"), "aircraft type 'B744'"),
                        (straight(wps=((-20, 0), (-5, 1), (0, 0), (20, 0))), "a route of 3 waypoints")]:
        plan = airspace.EpisodePlan("a", 4, 7, (flight.waypoints_m,), (straight("AC001"), flight))
        with pytest.raises(ValueError, match=rf"case 'a', seed 4, index 7\), flight AC000: {why}"):
            env.reset(plans=[plan])
        with pytest.raises(ValueError, match="flight AC000"):
            fastsim.check_flyable(plan)
        queued = FastVectorEnv(1, 0, EnvConfig(case="a", max_episode_s=30.0),
                               plans=[airspace.plan_episode("a", 0, 0), plan])
        batch = queued.reset()
        with pytest.raises(ValueError, match="flight AC000"):  # at its turn in the queue
            for _ in range(100):
                batch = queued.step(np.full(len(batch.callsigns), HOLD)).batch
    from marl_sa.adapter.sim import SimSettings
    with pytest.raises(ValueError, match="resolution"):
        FastVectorEnv(1, 0, EnvConfig(settings=SimSettings(reso="MVP")))
    with pytest.raises(ValueError, match="steps 1 s"):
        FastVectorEnv(1, 0, EnvConfig(settings=SimSettings(dt_s=0.5)))


def test_same_seed_same_run_other_seed_other_traffic():
    def digest(seed):
        out = run_random(FastVectorEnv(2, seed), 300, seed=1)
        return [(s.batch.callsigns if i else s.callsigns, (s.batch.ownship if i else s.ownship).tobytes())
                for i, (s, _) in enumerate(out)]
    assert digest(5) == digest(5)
    assert digest(5) != digest(6)
    env = FastVectorEnv(2, 5)
    first = env.reset()
    env.step(np.zeros(len(first.callsigns), np.int64))
    again = env.reset()
    assert same_batch(first, again), "reset() replays the worker seeds, as VectorEnv's reset does"


def test_plans_are_the_bluesky_envs_plans():
    """Worker seed k draws the episode seeds of SeparationEnv(seed=worker_seed), episode after episode."""
    env = FastVectorEnv(3, 42, EnvConfig(max_episode_s=100.0))
    draws = [np.random.default_rng(s) for s in env.seeds]

    def check(k):
        episode_seed = int(draws[k].integers(2**31))
        want = airspace.generate("training", np.random.default_rng(episode_seed), seed=episode_seed)
        got = env.plans[k]
        assert [(f.callsign, f.spawn_time_s, f.desired_cas_mps) for f in got.flights] == \
               [(f.callsign, f.spawn_time_s, f.desired_cas_mps) for f in want.flights]
        assert all(np.array_equal(a.waypoints_m, b.waypoints_m) for a, b in zip(got.flights, want.flights, strict=True))

    batch = env.reset()
    for k in range(3):
        check(k)
    n_checked = 0
    while n_checked < 6:
        step = env.step(np.full(len(batch.callsigns), HOLD))
        for ep in step.episodes:
            check(ep["env"])
            n_checked += 1
        batch = step.batch


def test_episodes_end_by_time_limit_and_restart():
    env = FastVectorEnv(2, 9, EnvConfig(max_episode_s=240.0))
    batch = env.reset()
    seen = []
    for _ in range(800):
        prev = batch
        step = env.step(np.full(len(prev.callsigns), HOLD))
        batch = step.batch
        for ep in step.episodes:
            seen.append(ep)
            k = ep["env"]
            rows = prev.env_index == k
            assert ep["sim_time_s"] == 240.0 and ep["episode"] == int(prev.episode[rows][0])
            assert ep["env_seed"] == env.seeds[k] and (batch.episode[batch.env_index == k] == ep["episode"] + 1).all()
            assert step.truncated[rows].all() and not step.terminated[rows].any()
            fin = step.final.env_index == k
            assert step.final.callsigns == [cs for cs, r in zip(prev.callsigns, step.truncated, strict=True) if r]
            assert (step.final.episode[fin] == ep["episode"]).all()
            assert env.time_s[k] < 240.0
        if not step.episodes:
            assert not step.truncated.any()
    assert len(seen) >= 4 and {ep["env"] for ep in seen} == {0, 1}
    assert set(seen[0]) >= {"nmacs", "los_time_s", "speed_adherence", "speed_adherence_strict", "density",
                            "aircraft", "sim_time_s", "removed_destination", "removed_eta", "removed_nmac",
                            "env_seed", "episode", "env"}


def one_route_plan(*flights) -> airspace.EpisodePlan:
    """Flights (spawn s, waypoints in NM, CAS kt) in plan order."""
    fl = tuple(airspace.Flight(airspace.callsign(k), t, np.array(wps, float) * NM_TO_M, cas * KT_TO_MPS)
               for k, (t, wps, cas) in enumerate(flights))
    return airspace.EpisodePlan(case="training", seed=0, index=0, routes=tuple(f.waypoints_m for f in fl), flights=fl)


def fly(env, plan, policy, max_steps=20000):
    """Run one episode of ``plan`` with ``policy(callsign, time) -> action``; its removals and last step."""
    batch = env.reset(plans=[plan])
    removals, spawn = [], {}
    for _ in range(max_steps):
        for cs in batch.callsigns:
            spawn.setdefault(cs, env.time_s[0])
        step = env.step(np.array([policy(cs, env.time_s[0]) for cs in batch.callsigns], np.int64))
        removals += env.removals
        if step.episodes:
            return removals, spawn, step
        batch = step.batch
    raise AssertionError("the episode did not end")


def test_each_removal_rule():
    env = FastVectorEnv(1, 0, EnvConfig(rules=EpisodeRules(eta_buffer_s=60.0)))
    # Destination: 20 NM at 100 kt on HOLD: LNAV goes off in the step after the waypoint is passed.
    removals, spawn, step = fly(env, one_route_plan((0.5, [[0, 0], [20, 0]], 100)), lambda cs, t: HOLD)
    (_, cs, cause, t), = removals
    tas = fastsim.cas_to_tas(np.array([100 * fastsim.BLUESKY_KT_MPS]), fastsim.atmosphere(1500 * FT_TO_M))[0]
    assert cause == "destination" and spawn[cs] == 2.0  # due at 0.5 s, created in the step from 1 s
    assert t == 1.0 + np.floor(20 * NM_TO_M / tas) + 2.0  # past the waypoint after ceil(d / v) s, then one more
    assert step.terminated.all() and not step.truncated.any()
    assert step.episodes[0]["removed_destination"] == 1 and step.episodes[0]["aircraft"] == 1
    # Deadline: slowed to a hover, removed at first seen + route / desired TAS + 60 s.
    removals, spawn, _ = fly(env, one_route_plan((0.0, [[0, 0], [20, 0]], 100)), lambda cs, t: DECREASE)
    (_, _, cause, t), = removals
    assert cause == "eta" and 0.0 < t - (20 * NM_TO_M / tas + 60.0) <= 1.0  # first integer past the deadline
    # NMAC: head-on on one line, both removed in the same second, the pair counted once.
    removals, _, step = fly(env, one_route_plan((0.0, [[-10, 0], [10, 0]], 100), (0.0, [[10, 0], [-10, 0]], 100)),
                            lambda cs, t: HOLD)
    assert [(c, cause) for _, c, cause, _ in removals] == [("AC000", "nmac"), ("AC001", "nmac")]
    assert removals[0][3] == removals[1][3] and step.episodes[0]["nmacs"] == 1
    assert step.episodes[0]["los_time_s"] > 0.0


def test_no_advisory_keeps_the_selected_speed():
    """NO_ADVISORY rows get no speed command (the plugin's policy none): the CAS stays the created one, exactly."""
    env = FastVectorEnv(1, 0)
    plan = one_route_plan((0.0, [[0, 0], [3, 0]], 100), (0.0, [[0, 5], [3, 5]], 80))
    removals, _, step = fly(env, plan, lambda cs, t: fastsim.NO_ADVISORY if cs == "AC000" else DECREASE)
    assert step.episodes[0]["removed_destination"] == 1 and step.episodes[0]["removed_eta"] == 1
    batch = env.reset(plans=[plan])
    created = float(format(100.0, ".4f")) * fastsim.BLUESKY_KT_MPS
    for _ in range(50):
        assert env.snapshot(0).cas_mps[0] == pytest.approx(created, abs=1e-12)
        batch = env.step(np.full(len(batch.callsigns), fastsim.NO_ADVISORY)).batch
    assert env._selspd[0, 0] == created and env._selspd[0, 1] == float(format(80.0, ".4f")) * fastsim.BLUESKY_KT_MPS
    with pytest.raises(ValueError, match="NO_ADVISORY"):
        env.step(np.full(len(batch.callsigns), -2))


def test_case_c_early_termination_removes_aircraft_stopped_in_los_only_when_on():
    # Head-on, 5.5 NM apart, both slowing to a hover: they stop about 4.7 NM apart, in LoS and short of NMAC.
    plan = one_route_plan((0.0, [[-2.75, 0], [10, 0]], 100), (0.0, [[2.75, 0], [-10, 0]], 100))
    on = FastVectorEnv(1, 0, EnvConfig(rules=EpisodeRules(remove_stopped_in_los=True, eta_buffer_s=60.0)))
    removals, _, step = fly(on, plan, lambda cs, t: DECREASE)
    assert sorted((c, cause) for _, c, cause, _ in removals) == [("AC000", "stopped_in_los"),
                                                                 ("AC001", "stopped_in_los")]
    assert removals[0][3] == removals[1][3] and step.episodes[0]["removed_stopped_in_los"] == 2
    assert step.episodes[0]["nmacs"] == 0 and step.episodes[0]["los_time_s"] > 0.0
    # Off (the default): they hover in LoS until their deadline.
    off = FastVectorEnv(1, 0, EnvConfig(rules=EpisodeRules(eta_buffer_s=60.0)))
    removals, _, step = fly(off, plan, lambda cs, t: DECREASE)
    assert {cause for _, _, cause, _ in removals} == {"eta"} and step.episodes[0]["removed_stopped_in_los"] == 0


def test_speed_response_measured_in_bluesky():
    """The EC35 numbers read off BlueSky 1.1.1 at 1500 ft (the slow tests fly it live): CAS/TAS, the 3.5 m/s^2
    limit, hover, vmax on TAS, a selected speed read as Mach. Created at 100 kt by CRE (BlueSky's knot), then
    selected speeds in SI knots, as the probe that measured these did."""
    atm = fastsim.atmosphere(1500 * FT_TO_M)
    kts = KT_TO_MPS
    cas = np.array([100.0 * fastsim.BLUESKY_KT_MPS, 60.0 * kts, 0.0])
    assert fastsim.cas_to_tas(cas, atm) / KT_TO_MPS == pytest.approx([102.2147, 61.3351, 0.0], abs=1e-3)
    route = fastsim.leg(np.zeros(1), np.zeros(1), np.zeros(1), np.ones(1))
    state = (np.zeros(1), np.zeros(1), np.array([90.0]), fastsim.cas_to_tas(cas[:1], atm), np.array([True]))
    seen = []
    for target in [60.0 * kts] * 8 + [0.0] * 20 + [1.0] * 2 + [139.9 * kts] * 25:
        out = fastsim.fly_second(*state, np.array([target]), route, atm)
        state = (out.lat_deg, out.lon_deg, out.hdg_deg, out.tas_mps, out.lnav)
        seen.append(out.cas_mps[0] / KT_TO_MPS)
    assert seen[0] == pytest.approx(93.3420, abs=1e-3) and seen[5] == pytest.approx(60.0576, abs=1e-3)
    assert seen[6] == pytest.approx(60.0, abs=1e-9), "the target is reached exactly, no first-order tail"
    assert seen[16] == pytest.approx(0.1017, abs=1e-3) and seen[17] == 0.0 and seen[27] == 0.0, "hover at 0"
    assert seen[28] == pytest.approx(6.6550, abs=1e-3), "1 m/s read as Mach 1: full acceleration, 3.5 m/s^2 TAS"
    assert seen[-1] == pytest.approx(136.8478, abs=1e-3), "vmax applies to TAS"
    assert (fastsim.outside_mach_band(np.array([0.05, 0.5, 1.5, 2.0, 3.0])) == [0.05, 0.0, 2.0, 2.0, 3.0]).all()


@pytest.mark.slow
def test_a_trained_policy_flies_the_same_in_closed_loop():
    """The shipped policy choosing every advisory from what each backend shows it: the same advisories
    every aircraft-second of 1500 s of a training-sector episode, positions to a micrometre."""
    repo = Path(__file__).resolve().parent.parent
    res = subprocess.run([sys.executable, "experiments/closed_loop_backends.py", "checkpoints/transformer-1/policy",
                          "--episodes", "1", "--seed", "7", "--max-steps", "1500"],
                         cwd=repo, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    row = [c.strip() for c in res.stdout.strip().splitlines()[-1].strip("|").split("|")]
    print("\n" + res.stdout)
    assert row[0] == "7" and int(row[1]) == 1500
    assert row[2] == "none" and row[3] == "1.0000", "the policy told the backends apart"
    assert float(row[4]) < 1e-6
