"""The probes' pure parts: the standoff probe's rules for whom a hovering aircraft waits on
(experiments/probe_standoffs.py), and the spawn-gap probe's gap and table (experiments/probe_spawn_gaps.py)."""

import importlib.util
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd

from marl_sa.core.units import NM_TO_M

REPO = Path(__file__).resolve().parents[1]


def load_script(name: str):
    """experiments/NAME.py as a module (experiments/ is not a package)."""
    spec = importlib.util.spec_from_file_location(name, REPO / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_closure_finds_a_90_degree_standoff_that_the_cone_ahead_misses():
    probe = load_script("probe_standoffs")
    # A 1 NM before a 90-deg crossing eastbound, B 4.95 NM before it northbound (5.05 NM apart): flying on,
    # each would enter the other's protection zone. C trails A by 6 NM; D is 8 NM past the crossing.
    pos_nm = np.array([[-1.0, 0.0], [0.0, -4.95], [-7.0, 0.0], [7.0, 0.0]])
    hdg_deg = np.array([90.0, 0.0, 90.0, 90.0])
    pos_m = pos_nm * NM_TO_M
    # Within 60 deg, A sees nothing ahead (B is 79 deg off its nose), so the pair reads as a queue.
    assert probe.nearest_ahead(pos_m, hdg_deg).tolist() == [-1, 0, 0, -1]
    # By closure it is a cycle of two, with C waiting on A and D on nobody.
    assert probe.first_closure(pos_m, hdg_deg).tolist() == [1, 0, 0, -1]


def test_closure_looks_only_7_nm_along_track_and_only_at_aircraft_it_closes_on():
    probe = load_script("probe_standoffs")
    far = np.array([[0.0, 0.0], [0.0, 12.5]]) * NM_TO_M  # B's zone begins 7.5 NM up A's track
    assert probe.first_closure(far, np.array([0.0, 0.0])).tolist() == [-1, -1]
    near = np.array([[0.0, 0.0], [0.0, 11.5]]) * NM_TO_M  # 6.5 NM
    assert probe.first_closure(near, np.array([0.0, 0.0])).tolist() == [1, -1]  # B flies away from A
    abeam = np.array([[0.0, 0.0], [5.5, 0.0]]) * NM_TO_M  # parallel tracks 5.5 NM apart never close to 5 NM
    assert probe.first_closure(abeam, np.array([0.0, 0.0])).tolist() == [-1, -1]


def test_the_spawn_gap_is_between_two_routes_first_aircraft_only():
    probe = load_script("probe_spawn_gaps")
    flights = [SimpleNamespace(route_index=r, spawn_time_s=t) for r, t in [(0, 10.0), (0, 11.0), (1, 12.5), (2, 50.0)]]
    # Route 0's second aircraft, 1.5 s before route 1's first, does not count: only the first spawns do.
    assert probe.first_spawn_gap_s(SimpleNamespace(flights=flights)) == 2.5
    assert probe.first_spawn_gap_s(SimpleNamespace(flights=flights[:2])) == math.inf


def test_the_gap_table_counts_episodes_with_an_nmac_per_bin():
    probe = load_script("probe_spawn_gaps")
    rows = pd.DataFrame({"gap_s": [0.5, 0.7, 4.0, math.inf], "nmacs": [1, 0, 0, 2]})
    table = probe.gap_table(rows)
    assert table["episodes"].tolist() == [2, 0, 0, 1, 0, 0, 1]
    assert table["with_nmac"].tolist() == [1, 0, 0, 0, 0, 0, 1]
    assert table["share"].iloc[0] == 0.5 and math.isnan(table["share"].iloc[1])
