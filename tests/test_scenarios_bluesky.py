"""The committed .scn files fly in a real, stock BlueSky: aircraft appear at their spawn times, follow their
waypoints at their desired CAS and leave the route end.

BlueSky is a process-wide singleton, so it runs in a subprocess (tests/bluesky_scripts/fly_scn.py) that loads each file
with ``IC``, steps at ``DT 1`` and prints what it saw as JSON; the checks against the plan happen here.
Its workdir (navdata cache, output, settings) lives in tmp_path.
"""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from marl_sa.core import airspace as A
from marl_sa.core.geo import latlon_to_enu
from marl_sa.core.units import KT_TO_MPS

REPO = Path(__file__).resolve().parents[1]

SAMPLE_S = 10
AFTER_FINISH_S = 60
# Fly-by turns cut corners: an arc of radius r tangent to both legs of a turn by D stays within
# r (1 - cos(D / 2)) of them, and an EC35 at 110 to 120 kt turns on r of about 0.9 km. Straight legs are
# flown within a metre. Measured on 12 committed episodes per case (443 aircraft, sampled every 10 s):
# training 0.2 m, a and b 45 m (the 45 deg turns at the merge), c 511 m.
XTRACK_LIMIT_M = {"training": 50.0, "a": 150.0, "b": 150.0, "c": 3000.0}


def scn_path(plan):
    return REPO / "scenarios" / plan.case / A.scn_filename(plan.case, plan.seed, plan.index)


def fly(tmp_path, plans, timeout_s=600):
    """Fly each plan's committed .scn in one BlueSky subprocess; return (results, BlueSky init time)."""
    jobs = [
        dict(path=str(scn_path(plan)), max_sim_s=A.expected_duration_s(plan) + AFTER_FINISH_S + 300,
             sample_s=SAMPLE_S, after_finish_s=AFTER_FINISH_S)
        for plan in plans
    ]
    (tmp_path / "bluesky").mkdir()
    script = REPO / "tests" / "bluesky_scripts" / "fly_scn.py"
    arg = json.dumps(dict(workdir=str(tmp_path / "bluesky"), jobs=jobs))
    proc = subprocess.run([sys.executable, str(script), arg], capture_output=True, text=True, cwd=tmp_path,
                          timeout=timeout_s)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    out = json.loads(line[len("RESULT "):])
    return out["results"], out["init_s"]


def cross_track_m(points_m, waypoints_m):
    """Distance of each point (P, 2) to the polyline (W, 2), its first and last legs extended: an aircraft
    passes its last waypoint by up to a step's flight before BlueSky switches LNAV off (measured apart)."""
    best = np.full(len(points_m), np.inf)
    n_legs = len(waypoints_m) - 1
    for k, (a, b) in enumerate(zip(waypoints_m[:-1], waypoints_m[1:], strict=True)):
        ab = b - a
        lo, hi = (-np.inf if k == 0 else 0.0), (np.inf if k == n_legs - 1 else 1.0)
        s = np.clip(((points_m - a) @ ab) / (ab @ ab), lo, hi)
        best = np.minimum(best, np.hypot(*(points_m - (a + s[:, None] * ab)).T))
    return best


def check_flown(plan, result):
    """Assert what BlueSky did matches the plan; return measurements for the report."""
    seen = result["aircraft"]
    complaints = [e for e in result["echoes"] if re.search(r"error|unknown|not found|usage", e, re.I)]
    assert not complaints, f"BlueSky rejected a command of {result['path']}: {complaints[:3]}"
    assert sorted(seen) == sorted(plan.callsigns), "every planned aircraft, and only those, appeared"
    lag, xtrack, finish_err, cas_err = [], [], [], []

    def enu(lat, lon):
        return np.array(latlon_to_enu(lat, lon, plan.centre_lat_deg, plan.centre_lon_deg))

    for f in plan.flights:
        rec = seen[f.callsign]
        lag.append(rec["appear_s"] - f.spawn_time_s)
        # commands at time t run at the first step starting at or after t; the step then adds DT = 1 s
        assert 0.0 < lag[-1] <= 2.0, (f.callsign, f.spawn_time_s, rec["appear_s"])
        assert rec["lnav_at_spawn"] and rec["nwp"] == len(f.waypoints_m) - 1
        track = np.array(rec["track"])
        pts = np.stack([enu(lat, lon) for _, lat, lon in track])
        xtrack.append(float(cross_track_m(pts, f.waypoints_m).max()))
        assert xtrack[-1] < XTRACK_LIMIT_M[plan.case], (f.callsign, xtrack[-1])
        switched_to = [s[1] for s in rec["wp_switch"]]
        assert switched_to == list(range(1, len(f.waypoints_m) - 1)), "waypoints flown in order"
        cas_err.append(float(np.max(np.abs(np.array(rec["cas_kt"]) * KT_TO_MPS - f.desired_cas_mps))))
        assert cas_err[-1] < 0.05 * KT_TO_MPS, "holds its CAS: ADDWPT set no speed"
        np.testing.assert_allclose(rec["alt_ft"], plan.alt_m / 0.3048, atol=0.01)
        assert "finish_s" in rec, f"{f.callsign} never passed its last waypoint"
        finish_err.append(float(np.hypot(*(enu(*rec["finish_pos"]) - f.waypoints_m[-1]))))
        assert finish_err[-1] < 500.0, (f.callsign, finish_err[-1])
        assert rec["finish_s"] <= f.spawn_time_s + f.nominal_duration_s + 10.0  # TAS > CAS: a little early
        after_m = enu(*rec["after_pos"])
        assert np.hypot(*after_m) > plan.sector_radius_m, "left the sector past its destination"
    return dict(case=plan.case, index=plan.index, n=len(plan.flights), spawn_lag_s=[min(lag), max(lag)],
                max_xtrack_m=max(xtrack), max_finish_err_m=max(finish_err),
                max_cas_err_kt=max(cas_err) / KT_TO_MPS, sim_s=result["end_sim_s"], steps=result["steps"],
                wall_s=round(result["wall_s"], 2))


def committed_plans(pick):
    """One committed episode per case, chosen by ``pick(plans)``; checks it matches its file."""
    chosen = []
    for case in A.CASES:
        files = sorted((REPO / "scenarios" / case).glob("*.scn"))
        assert files, "no committed scenarios: see scenarios/README.md"
        plans = []
        for path in files:
            meta = A.parse_scn_header(path.read_text())
            plans.append(A.plan_episode(meta["case"], meta["seed"], meta["index"]))
        plan = pick(plans)
        assert A.to_scn(plan) == scn_path(plan).read_text(), "stale committed file: regenerate"
        chosen.append(plan)
    return chosen


def shortest_with_two_or_more(plans):
    return min((p for p in plans if len(p.flights) >= 2), key=A.expected_duration_s)


def busiest(plans):
    return max(plans, key=lambda p: (len(p.flights), -p.index))


def fly_and_check(tmp_path, pick) -> None:
    """Fly the committed plans ``pick`` chooses in BlueSky, check each, and print what was checked."""
    plans = committed_plans(pick)
    results, init_s = fly(tmp_path, plans)
    report = [check_flown(plan, result) for plan, result in zip(plans, results, strict=True)]
    print(f"\nBlueSky init {init_s:.1f} s", *(json.dumps(r) for r in report), sep="\n")


@pytest.mark.slow
@pytest.mark.bluesky
def test_committed_scenarios_fly_in_bluesky(tmp_path):
    fly_and_check(tmp_path, shortest_with_two_or_more)


@pytest.mark.slow
@pytest.mark.bluesky
def test_busiest_committed_scenarios_fly_in_bluesky(tmp_path):
    fly_and_check(tmp_path, busiest)
