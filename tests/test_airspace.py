"""Route geometry, spawn plans, .scn writing and the scenarios CLI (pure and fast: no BlueSky)."""

import dataclasses
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_sa.core import airspace as A
from marl_sa.core.geo import bearing_deg, latlon_to_enu
from marl_sa.core.units import FT_TO_M, KT_TO_MPS, NM_TO_M

REPO = Path(__file__).resolve().parents[1]
R_M = 30.0 * NM_TO_M
N_EPISODES = 1000  # per case for the distribution checks
seeds = st.integers(min_value=0, max_value=2**32 - 1)


def plans(case, n=N_EPISODES, seed=12345):
    return [A.plan_episode(case, seed, k) for k in range(n)]


@pytest.fixture(scope="module")
def all_plans():
    return {case: plans(case) for case in A.CASES}


def radius(p):
    return float(np.hypot(*np.asarray(p)))


def unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.hypot(*v)


def angle_between_deg(u, v):
    return math.degrees(math.acos(np.clip(unit(u) @ unit(v), -1.0, 1.0)))


def math_angle_deg(p):
    return math.degrees(math.atan2(p[1], p[0])) % 360.0


# ---------- geometry the paper states ----------------------------------------------------------------


@settings(max_examples=200, deadline=None, database=None)
@given(seed=seeds)
def test_training_routes_are_diameters_with_5nm_endpoint_rule(seed):
    plan = A.generate("training", np.random.default_rng(seed))
    assert len(plan.routes) == 2
    ends = []
    for route in plan.routes:
        assert route.shape == (2, 2)
        for p in route:
            assert radius(p) == pytest.approx(R_M, abs=1e-6)
        np.testing.assert_allclose(route.mean(axis=0), 0.0, atol=1e-6)  # through the centre
        assert A.Flight("X", 0.0, route, 1.0).route_length_m == pytest.approx(60 * NM_TO_M)
        ends.extend(route)
    theta = angle_between_deg(plan.routes[0][1] - plan.routes[0][0], plan.routes[1][1] - plan.routes[1][0])
    assert 0.0 <= theta <= 180.0
    # the drawn theta is between the route axes, the track angle is theta or 180 - theta
    drawn = plan.params["theta_deg"]
    assert min(theta, 180 - theta) == pytest.approx(min(drawn, 180 - drawn))
    for i in range(4):
        for j in range(i + 1, 4):
            assert np.hypot(*(ends[i] - ends[j])) >= 5 * NM_TO_M - 1e-6


def test_training_angles_and_directions_cover_their_ranges(all_plans):
    theta = np.array([p.params["theta_deg"] for p in all_plans["training"]])
    theta_min = math.degrees(2 * math.asin(2.5 / 30))
    assert theta.min() >= theta_min - 1e-9 and theta.max() <= 180 - theta_min + 1e-9
    assert theta.min() < theta_min + 2 and theta.max() > 178 - theta_min  # reaches the ends
    counts, _ = np.histogram(theta, bins=8, range=(theta_min, 180 - theta_min))
    assert counts.min() > 0.6 * N_EPISODES / 8  # uniform, loosely
    rot = np.array([p.params["rotation_deg"] for p in all_plans["training"]])
    assert np.histogram(rot, bins=12, range=(0, 360))[0].min() > 0.5 * N_EPISODES / 12
    # each route is flown both ways across episodes: route 0 starts at its axis angle or opposite
    flips = [
        round(((math_angle_deg(p.routes[0][0]) - p.params["rotation_deg"]) % 360.0) / 180.0) % 2
        for p in all_plans["training"]
    ]
    assert 0.4 < np.mean(flips) < 0.6


@settings(max_examples=200, deadline=None, database=None)
@given(seed=seeds)
def test_case_a_three_inbound_routes_merge_at_centre(seed):
    plan = A.generate("a", np.random.default_rng(seed))
    check_merge(plan.routes[:3])
    assert len(plan.routes) == 3


def check_merge(inbound):
    exit_m = inbound[0][-1]
    offsets = []
    for route in inbound:
        assert route.shape == (3, 2)
        assert radius(route[0]) == pytest.approx(R_M, abs=1e-6)
        np.testing.assert_allclose(route[1], 0.0, atol=1e-6)  # merge point at the sector centre
        np.testing.assert_allclose(route[2], exit_m, atol=1e-6)  # one shared outbound leg
        # signed angle (counter-clockwise) of the inbound track relative to the outbound track
        out, inb = unit(exit_m), unit(route[1] - route[0])
        offsets.append(math.degrees(math.atan2(out[0] * inb[1] - out[1] * inb[0], out @ inb)))
    assert radius(exit_m) == pytest.approx(R_M, abs=1e-6)
    np.testing.assert_allclose(sorted(offsets), sorted(A.MERGE_INBOUND_OFFSETS_DEG), atol=1e-6)


@settings(max_examples=200, deadline=None, database=None)
@given(seed=seeds)
def test_case_b_crossing_cuts_outbound_leg_halfway_at_right_angles(seed):
    plan = A.generate("b", np.random.default_rng(seed))
    assert len(plan.routes) == 4
    check_merge(plan.routes[:3])
    cross = plan.routes[3]
    exit_m = plan.routes[0][-1]
    for p in cross:
        assert radius(p) == pytest.approx(R_M, abs=1e-6)
    # intersection of the crossing chord with the outbound leg (centre -> exit)
    d = cross[1] - cross[0]
    t, s = np.linalg.solve(np.column_stack([exit_m, -d]), cross[0])
    assert t == pytest.approx(A.CROSSING_FRACTION) and 0.0 < s < 1.0
    assert angle_between_deg(d, exit_m) == pytest.approx(90.0)
    # flown from the right of outbound traffic to its left
    assert exit_m[0] * d[1] - exit_m[1] * d[0] > 0


def test_structured_cases_rotation_covers_0_to_360(all_plans):
    for case in ("a", "b"):
        rot = np.array([p.params["rotation_deg"] for p in all_plans[case]])
        # the recorded rotation is the outbound leg's direction
        exit_deg = np.array([math_angle_deg(p.routes[0][-1]) for p in all_plans[case]])
        np.testing.assert_allclose((exit_deg - rot + 180) % 360 - 180, 0.0, atol=1e-6)
        assert np.histogram(rot, bins=12, range=(0, 360))[0].min() > 0.5 * N_EPISODES / 12


@settings(max_examples=200, deadline=None, database=None)
@given(seed=seeds)
def test_case_c_routes_boundary_interior_boundary(seed):
    plan = A.generate("c", np.random.default_rng(seed))
    assert len(plan.routes) == len(plan.flights)
    for f in plan.flights:
        w = f.waypoints_m
        assert w.shape == (3, 2)
        assert radius(w[0]) == pytest.approx(R_M, abs=1e-6)
        assert radius(w[2]) == pytest.approx(R_M, abs=1e-6)
        assert radius(w[1]) <= R_M + 1e-6
        assert np.hypot(*(w[2] - w[0])) >= 5 * NM_TO_M - 1e-6
        np.testing.assert_array_equal(plan.routes[f.route_index], w)


def test_case_c_interior_waypoint_uniform_over_area(all_plans):
    r = np.array([radius(f.waypoints_m[1]) for p in all_plans["c"] for f in p.flights])
    assert abs(np.mean(r < R_M / math.sqrt(2)) - 0.5) < 0.05  # half the area lies inside R / sqrt 2


# ---------- traffic: N, speeds, spacing, callsigns -----------------------------------------------------


@pytest.mark.parametrize("case, n_max", [("training", 20), ("a", 20), ("b", 20), ("c", 10)])
def test_number_of_aircraft_uniform(all_plans, case, n_max):
    n = np.array([len(p.flights) for p in all_plans[case]])
    assert n.min() == 1 and n.max() == n_max
    counts = np.bincount(n, minlength=n_max + 1)[1:]
    assert counts.min() > 0.4 * N_EPISODES / n_max
    assert all(p.params["n_aircraft"] == len(p.flights) for p in all_plans[case])


def test_desired_speeds(all_plans):
    for case in ("training", "c"):
        kt = np.array([f.desired_cas_mps / KT_TO_MPS for p in all_plans[case] for f in p.flights])
        assert kt.min() >= 60 and kt.max() <= 120
        assert kt.min() < 61 and kt.max() > 119 and abs(kt.mean() - 90) < 2
    for case in ("a", "b"):
        assert {f.desired_cas_mps for p in all_plans[case] for f in p.flights} == {110 * KT_TO_MPS}


def spawn_streams(plan):
    """Spawn times grouped the way spacing applies: per route (training, a, b) or the whole sector (c)."""
    if plan.case == "c":
        return [[f.spawn_time_s for f in plan.flights]]
    streams = {}
    for f in plan.flights:
        streams.setdefault(f.route_index, []).append(f.spawn_time_s)
    return list(streams.values())


@pytest.mark.parametrize("case", A.CASES)
def test_spawn_spacing(all_plans, case):
    firsts, gaps = [], []
    for plan in all_plans[case]:
        for times in spawn_streams(plan):
            assert times == sorted(times)
            firsts.append(times[0])
            gaps.extend(np.diff(times))
    firsts, gaps = np.array(firsts), np.array(gaps)
    assert firsts.min() >= 0 and firsts.max() <= 60
    assert gaps.min() >= 60 and gaps.max() <= 1200
    # uniform on [60, 1200]: quartiles at 345, 630, 915 s
    np.testing.assert_allclose(np.quantile(gaps, [0.25, 0.5, 0.75]), [345, 630, 915], atol=40)


@pytest.mark.parametrize("case", ["training", "a", "b"])  # case c: one route per aircraft
def test_route_choice_uniform(all_plans, case):
    idx = np.array([f.route_index for p in all_plans[case] for f in p.flights])
    counts = np.bincount(idx)
    assert len(counts) == len(all_plans[case][0].routes)
    assert counts.min() > 0.85 * counts.mean()


@pytest.mark.parametrize("case", A.CASES)
def test_no_spawn_on_top_of_a_nominal_flight(all_plans, case):
    for plan in all_plans[case][:300]:
        for new in plan.flights:
            for old in plan.flights:
                in_flight = old.spawn_time_s <= new.spawn_time_s < old.spawn_time_s + old.nominal_duration_s
                if old is new or not in_flight:
                    continue
                gap_m = np.hypot(*(old.nominal_position_m(new.spawn_time_s) - new.waypoints_m[0]))
                assert gap_m >= A.C_SPAWN_CLEARANCE_M - 1e-6, (plan.index, old.callsign, new.callsign)


@pytest.mark.parametrize("case", A.CASES)
def test_callsigns_and_order(all_plans, case):
    possible = A.possible_callsigns(case)
    assert len(possible) == A.MAX_AIRCRAFT[case] and len(set(possible)) == len(possible)
    for plan in all_plans[case][:200]:
        assert plan.callsigns == possible[: len(plan.flights)]  # AC000.. in spawn order
        times = [f.spawn_time_s for f in plan.flights]
        assert times == sorted(times)
        assert all(abs(t * 100 - round(t * 100)) < 1e-6 for t in times)  # whole centiseconds
        for f in plan.flights:
            assert f.actype == "EC35"
            np.testing.assert_array_equal(f.waypoints_m, plan.routes[f.route_index])
        assert plan.alt_m == pytest.approx(1500 * FT_TO_M)
        assert plan.sector_radius_m == pytest.approx(R_M)


def test_plans_are_read_only():
    plan = A.plan_episode("training", 0, 0)
    with pytest.raises(ValueError):
        plan.flights[0].waypoints_m[0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.case = "a"


def test_expected_duration_covers_every_nominal_flight(all_plans):
    for case in A.CASES:
        for plan in all_plans[case][:200]:
            d = A.expected_duration_s(plan)
            assert all(f.spawn_time_s + f.nominal_duration_s <= d + 1e-9 for f in plan.flights)
            assert d == pytest.approx(
                plan.flights[-1].spawn_time_s
                + max(f.route_length_m for f in plan.flights) / min(f.desired_cas_mps for f in plan.flights)
            )


def test_point_along():
    w = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0]])
    np.testing.assert_allclose(A.point_along(w, -1.0), [0, 0])
    np.testing.assert_allclose(A.point_along(w, 4.0), [4, 0])
    np.testing.assert_allclose(A.point_along(w, 10.0), [10, 0])
    np.testing.assert_allclose(A.point_along(w, 12.0), [10, 2])
    np.testing.assert_allclose(A.point_along(w, 99.0), [10, 5])


# ---------- determinism ----------------------------------------------------------------------------


@pytest.mark.parametrize("case", A.CASES)
def test_same_seed_same_plan(case):
    assert A.to_scn(A.plan_episode(case, 7, 3)) == A.to_scn(A.plan_episode(case, 7, 3))
    g1 = A.generate(case, np.random.default_rng(99))
    g2 = A.generate(case, np.random.default_rng(99))
    assert A.to_scn(g1) == A.to_scn(g2)
    assert A.to_scn(A.plan_episode(case, 7, 3)) != A.to_scn(A.plan_episode(case, 7, 4))
    assert A.to_scn(A.plan_episode(case, 7, 3)) != A.to_scn(A.plan_episode(case, 8, 3))


def test_cases_draw_independent_streams():
    n = {case: [len(A.plan_episode(case, 0, k).flights) for k in range(50)] for case in ("training", "a")}
    assert n["training"] != n["a"]


def test_unknown_case_raises():
    with pytest.raises(ValueError, match="unknown case"):
        A.generate("d", np.random.default_rng(0))


# ---------- .scn writing and reading back -------------------------------------------------------------

TS = r"(\d{2}):(\d{2}):(\d{2})\.(\d{2})>"


def parse_commands(text):
    """(time_s, command, args) for every non-comment line."""
    out = []
    for line in text.splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        m = re.match(TS + r"(.*)$", line)
        assert m, line
        h, mi, s, cs, rest = m.groups()
        words = rest.split()
        out.append((int(h) * 3600 + int(mi) * 60 + int(s) + int(cs) / 100, words[0], words[1:]))
    return out


@pytest.mark.parametrize("case", A.CASES)
@pytest.mark.parametrize("centre", [(0.0, 0.0), (52.3, 4.76)])
def test_to_scn_round_trip(case, centre):
    plan = A.plan_episode(case, 3, 11)
    plan = dataclasses.replace(plan, centre_lat_deg=centre[0], centre_lon_deg=centre[1])
    text = A.to_scn(plan)
    meta = A.parse_scn_header(text)
    assert (meta["case"], meta["seed"], meta["index"]) == (case, 3, 11)
    assert meta["generator_version"] == A.GENERATOR_VERSION
    assert meta["n_aircraft"] == len(plan.flights)
    assert (meta["centre_lat_deg"], meta["centre_lon_deg"]) == centre
    cmds = parse_commands(text)
    assert {c for _, c, _ in cmds} == {"CRE", "ADDWPT", "LNAV", "VNAV"}  # no simulator settings
    by_acid = {}
    for t, c, args in cmds:
        by_acid.setdefault(args[0], []).append((t, c, args[1:]))
    assert list(by_acid) == list(plan.callsigns)
    for f in plan.flights:
        lines = by_acid[f.callsign]
        assert all(t == pytest.approx(f.spawn_time_s, abs=1e-9) for t, _, _ in lines)
        assert [c for _, c, _ in lines] == ["CRE"] + ["ADDWPT"] * (len(f.waypoints_m) - 1) + ["LNAV", "VNAV"]
        actype, lat, lon, hdg, alt_ft, cas_kt = lines[0][2]
        assert actype == f.actype
        e, n = latlon_to_enu(float(lat), float(lon), *centre)
        np.testing.assert_allclose([e, n], f.waypoints_m[0], atol=0.01)  # 1e-8 deg is about 1 mm
        hdg_deg = float(bearing_deg(*(f.waypoints_m[1] - f.waypoints_m[0])))
        assert float(hdg) == pytest.approx(hdg_deg, abs=1e-4)
        assert float(alt_ft) * FT_TO_M == pytest.approx(plan.alt_m, abs=0.01)
        assert float(cas_kt) * KT_TO_MPS == pytest.approx(f.desired_cas_mps, abs=1e-4)
        for (_, _, (wlat, wlon)), w in zip(lines[1:-2], f.waypoints_m[1:], strict=True):
            np.testing.assert_allclose(latlon_to_enu(float(wlat), float(wlon), *centre), w, atol=0.01)
        assert lines[-2][2] == ["ON"] and lines[-1][2] == ["OFF"]


def test_header_rejects_foreign_files():
    text = "# two aircraft head-on\n# seed: 3\n00:00:00.00>CRE KL1 B744 52 4 0 FL100 250\n"
    with pytest.raises(ValueError, match="not a marl-sa scenario"):
        A.parse_scn_header(text)


def test_timestamps_past_an_hour():
    f = A.Flight("AC000", 3 * 3600 + 25 * 60 + 7.25, np.array([[R_M, 0.0], [-R_M, 0.0]]), 50.0)
    plan = A.EpisodePlan(case="training", seed=0, index=0, routes=(f.waypoints_m,), flights=(f,))
    assert "\n03:25:07.25>CRE AC000 EC35 " in A.to_scn(plan)


# ---------- the committed scenario set ---------------------------------------------------------------


@pytest.mark.parametrize("case", A.CASES)
def test_committed_set_matches_generator(case):
    folder = REPO / "scenarios" / case
    files = sorted(folder.glob("*.scn"))
    assert len(files) == 50, f"regenerate: see scenarios/README.md ({folder})"
    for k in range(50):
        path = folder / A.scn_filename(case, 0, k)
        assert path.read_text() == A.to_scn(A.plan_episode(case, 0, k)), f"{path} is stale: regenerate it"


# ---------- CLI -------------------------------------------------------------------------------------


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "marl_sa.scenarios", *args], capture_output=True, text=True,
                          cwd=cwd or REPO, timeout=60)


def test_cli_writes_deterministic_files(tmp_path):
    r1 = run_cli("--case", "b", "--episodes", "3", "--seed", "5", "--out", str(tmp_path / "one"))
    r2 = run_cli("--case", "b", "--episodes", "3", "--seed", "5", "--out", str(tmp_path / "two"))
    assert r1.returncode == 0 and r2.returncode == 0, r1.stderr + r2.stderr
    names = sorted(p.name for p in (tmp_path / "one").iterdir())
    assert names == ["b_5_0.scn", "b_5_1.scn", "b_5_2.scn"]
    for name in names:
        one, two = (tmp_path / "one" / name).read_bytes(), (tmp_path / "two" / name).read_bytes()
        assert one == two
        assert one.decode() == A.to_scn(A.plan_episode("b", 5, int(name[-5])))


def test_cli_help():
    r = run_cli("--help")
    assert r.returncode == 0 and "--episodes" in r.stdout and "--out" in r.stdout


@pytest.mark.parametrize(
    "args, says",
    [
        (["--case", "d", "--episodes", "2"], "invalid choice"),
        (["--case", "a", "--episodes", "0"], "--episodes"),
        (["--case", "a", "--episodes", "-3"], "--episodes"),
        (["--case", "a", "--episodes", "two"], "--episodes"),
        (["--case", "a", "--episodes", "2", "--seed", "-1"], "--seed"),
        (["--case", "a"], "--episodes"),
    ],
)
def test_cli_bad_arguments_exit_2_with_one_line(tmp_path, args, says):
    r = run_cli(*args, "--out", str(tmp_path / "out"))
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and says in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()


def test_cli_out_not_a_directory(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out in (afile, afile / "below"):
        r = run_cli("--case", "a", "--episodes", "2", "--out", str(out))
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "--out" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr


@pytest.mark.skipif(not hasattr(__import__("os"), "geteuid") or __import__("os").geteuid() == 0,
                    reason="root can write to read-only folders")
def test_cli_out_unwritable(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        r = run_cli("--case", "a", "--episodes", "2", "--out", str(ro))
    finally:
        ro.chmod(0o700)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--out" in r.stderr
