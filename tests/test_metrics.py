"""Separation masks and episode metrics on constructed snapshots with hand counts."""

import math

import numpy as np
import pytest

from marl_sa.core.metrics import (
    ADHERENCE_MARGIN_MPS,
    ADHERENCE_TOL_MPS,
    EpisodeMetrics,
    StepEvents,
    adherent,
    adherent_strict,
    separation_masks,
)
from marl_sa.core.units import FT_TO_M, H_NMAC_M, H_PZ_M, KT_TO_MPS, R_NMAC_M, R_PZ_M
from marl_sa.envs import fastsim


def test_adherence_tolerance_is_ten_knots():
    assert ADHERENCE_TOL_MPS == pytest.approx(10.0 * 1852.0 / 3600.0)


def ten_knot_deviations_mps() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(cas, desired) in m/s held exactly 10 kt apart, as the policies hold them, 10 kt slow or fast, each
    through another float path: our knot, BlueSky's (0.514444 m/s), the two mixed, two 5 kt advisory steps,
    BlueSky's CAS->TAS->CAS round trip."""
    kt_bs = fastsim.BLUESKY_KT_MPS
    atm = fastsim.atmosphere(1500 * FT_TO_M)

    def round_trip(cas_mps):
        return fastsim.tas_to_cas(fastsim.cas_to_tas(cas_mps, atm), atm)

    desired_kt = np.arange(20.0, 137.0)  # every whole-knot desired CAS an EC35 flies
    paths = {
        "our knot": (desired_kt * KT_TO_MPS, (desired_kt - 10) * KT_TO_MPS),
        "BlueSky knot": (desired_kt * kt_bs, (desired_kt - 10) * kt_bs),
        "ours - BlueSky's": (desired_kt * KT_TO_MPS, (desired_kt - 10) * kt_bs),
        "BlueSky's - ours": (desired_kt * kt_bs, (desired_kt - 10) * KT_TO_MPS),
        "two advisory steps": (desired_kt * kt_bs, desired_kt * kt_bs - 5 * KT_TO_MPS - 5 * KT_TO_MPS),
        "TAS round trip": (round_trip(desired_kt * kt_bs), round_trip(desired_kt * kt_bs - 2 * 5 * KT_TO_MPS)),
    }
    below = {f"{name}, 10 kt slow": (lo, hi) for name, (hi, lo) in paths.items()}
    return below | {f"{name}, 10 kt fast": (hi, lo) for name, (hi, lo) in paths.items()}


def test_ten_knots_off_is_adherent_and_not_strictly_whatever_the_float_path():
    seen_both_sides = set()
    for name, (cas, desired) in ten_knot_deviations_mps().items():
        deviation = cas - desired
        seen_both_sides |= set(np.sign(np.abs(deviation) - ADHERENCE_TOL_MPS))
        # Signed as the ownship feature holds it, absolute as the controller does, float32 as a training batch.
        for dev in (deviation, np.abs(deviation), deviation.astype(np.float32)):
            assert adherent(dev).all(), name
            assert not adherent_strict(dev).any(), name
        # What an episode reports, through the same float path.
        m = EpisodeMetrics()
        m.update([f"A{k}" for k in range(cas.size)], np.arange(cas.size * 2.0).reshape(-1, 2) * 1e6, None,
                 cas, desired)
        row = m.as_row()
        assert (row["speed_adherence"], row["speed_adherence_strict"]) == (1.0, 0.0), name
    assert seen_both_sides >= {-1.0, 1.0}, "the paths land on both sides of the bare 10 kt"


def test_adherence_boundary_margin():
    tol = ADHERENCE_TOL_MPS
    assert 1e-4 < ADHERENCE_MARGIN_MPS < 0.01 * KT_TO_MPS  # above BlueSky's knot rounding, far below a knot
    dev = np.array([0.0, tol - 2 * ADHERENCE_MARGIN_MPS, tol, tol + 2 * ADHERENCE_MARGIN_MPS, 20 * KT_TO_MPS])
    np.testing.assert_array_equal(adherent(dev), [True, True, True, False, False])
    np.testing.assert_array_equal(adherent_strict(dev), [True, True, False, False, False])
    np.testing.assert_array_equal(adherent(-dev), adherent(dev))
    np.testing.assert_array_equal(adherent_strict(-dev), adherent_strict(dev))


def test_separation_masks_horizontal_rule():
    pos = [[0.0, 0.0], [R_PZ_M, 0.0], [0.0, R_NMAC_M], [0.0, -R_PZ_M - 1.0]]
    los, nmac = separation_masks(pos)
    # 0-1 exactly on the 5 NM boundary (inside), 0-2 exactly at the NMAC radius (inside), 0-3 just out.
    assert los[0, 1] and los[0, 2] and not los[0, 3]
    assert nmac[0, 2] and not nmac[0, 1]
    assert not los[1, 2]  # sqrt(9260^2 + 152.4^2) = 9261.25 m
    for mask in (los, nmac):
        np.testing.assert_array_equal(mask, mask.T)
        assert not mask.diagonal().any()


def test_separation_masks_vertical_rule():
    pos = np.zeros((4, 2))
    alt_m = [0.0, H_PZ_M, H_PZ_M - 0.01, H_NMAC_M]
    los, nmac = separation_masks(pos, alt_m)
    # Exactly h_pz apart vertically is separated; just under is a LoS; NMAC needs |dz| < h_nmac.
    assert not los[0, 1] and los[0, 2] and los[0, 3]
    assert not nmac[0, 3] and not nmac[0, 2] and nmac[1, 2]
    np.testing.assert_array_equal(los, los.T)
    assert not los.diagonal().any() and not nmac.diagonal().any()


def test_separation_masks_empty():
    los, nmac = separation_masks(np.zeros((0, 2)), np.zeros(0))
    assert los.shape == (0, 0) and nmac.shape == (0, 0)


def _snapshot(layout):
    """(callsigns, pos_m) from a dict callsign -> (east_m, north_m), in the dict's order."""
    return list(layout), np.array(list(layout.values()), dtype=float).reshape(-1, 2)


def test_episode_metrics_hand_count():
    m = EpisodeMetrics()
    far = 100000.0
    events = []
    for t in range(10):
        # A and B in LoS (5 km apart) for updates 0..6: exactly 7 updates. C and D in NMAC (50 m apart)
        # in updates 3, 4, 5: one NMAC pair, and three updates of LoS for that pair too. E joins at 2.
        layout = {"A": (0.0, 0.0), "B": (5000.0 if t < 7 else 20000.0, 0.0)}
        layout["C"] = (far, 0.0)
        layout["D"] = (far + (50.0 if 3 <= t <= 5 else 30000.0), 0.0)
        if t >= 2:
            layout["E"] = (-far, 0.0)
        callsigns, pos = _snapshot(layout)
        # The callsign order (hence BlueSky's indices) changes every update.
        order = np.random.default_rng(t).permutation(len(callsigns))
        callsigns = [callsigns[k] for k in order]
        pos = pos[order]
        # Adherence: A always 5 kt off (adheres), B 20 kt off (never), the others exactly on speed.
        # D hovers (2 m/s, under 5 kt) at its desired speed.
        desired = {"A": 30.0, "B": 30.0, "C": 25.0, "D": 2.0, "E": 40.0}
        offset_kt = {"A": 5.0, "B": 20.0, "C": 0.0, "D": 0.0, "E": 0.0}
        cas = [desired[c] + offset_kt[c] * KT_TO_MPS for c in callsigns]
        events.append(m.update(callsigns, pos, None, cas, [desired[c] for c in callsigns]))

    assert events[0] == StepEvents([("A", "B")], [])
    assert events[4] == StepEvents([("A", "B"), ("C", "D")], [("C", "D")])
    assert events[8] == StepEvents([], [])
    m.record_removal("C", "nmac")
    m.record_removal("D", "nmac")
    m.record_removal("D", "nmac")  # reported twice, still one aircraft
    m.record_removal("A", "destination")
    m.record_removal("E", "left_sector")

    row = m.as_row()
    aircraft_s = 2 * 4 + 8 * 5  # 4 aircraft in updates 0, 1 and 5 afterwards
    assert row == {
        "nmacs": 1,
        "los_time_s": 7.0 + 3.0,
        "speed_adherence": (aircraft_s - 10) / aircraft_s,  # only B misses, in all 10 updates
        "speed_adherence_strict": (aircraft_s - 10) / aircraft_s,  # no one on the 10 kt boundary
        "density": 5,
        "aircraft": 5,
        "sim_time_s": 10.0,
        "hover_share": 10 / aircraft_s,  # D in all 10 updates
        "removed_destination": 1,
        "removed_eta": 0,
        "removed_nmac": 2,
        "removed_stopped_in_los": 0,
        "removed_left_sector": 1,
    }
    assert list(row)[:12] == [
        "nmacs",
        "los_time_s",
        "speed_adherence",
        "speed_adherence_strict",
        "density",
        "aircraft",
        "sim_time_s",
        "hover_share",
        "removed_destination",
        "removed_eta",
        "removed_nmac",
        "removed_stopped_in_los",
    ]


def test_episode_metrics_weights_by_dt_and_uses_altitude():
    m = EpisodeMetrics()
    callsigns = ["X", "Y", "Z"]
    pos = np.zeros((3, 2))
    # X and Y 100 m apart vertically: LoS, no NMAC. Z 1000 m above both: separated.
    alt_m = [0.0, 100.0, 1100.0]
    m.update(callsigns, pos, alt_m, [10.0, 10.0, 10.0], [10.0, 20.0, 10.0], dt_s=0.5)
    m.update(callsigns, pos, alt_m, [10.0, 10.0, 10.0], [10.0, 10.0, 10.0], dt_s=2.0)
    row = m.as_row()
    assert row["los_time_s"] == 2.5
    assert row["nmacs"] == 0
    assert row["sim_time_s"] == 2.5
    # 20 m/s desired at 10 m/s is 19 kt off: 0.5 of 7.5 aircraft-seconds miss.
    assert row["speed_adherence"] == pytest.approx(7.0 / 7.5)


def test_episode_metrics_empty():
    m = EpisodeMetrics()
    row = m.as_row()
    shares = ("speed_adherence", "speed_adherence_strict", "hover_share")
    assert all(math.isnan(row[k]) for k in shares)
    assert {k: v for k, v in row.items() if k not in shares} == {
        "nmacs": 0,
        "los_time_s": 0.0,
        "density": 0,
        "aircraft": 0,
        "sim_time_s": 0.0,
        "removed_destination": 0,
        "removed_eta": 0,
        "removed_nmac": 0,
        "removed_stopped_in_los": 0,
    }
    assert m.update([], np.zeros((0, 2)), None, [], []) == StepEvents([], [])
    assert math.isnan(m.as_row()["speed_adherence"])
    assert m.as_row()["sim_time_s"] == 1.0


def test_episode_metrics_rejects_duplicate_callsigns_and_bad_shapes():
    m = EpisodeMetrics()
    with pytest.raises(ValueError):
        m.update(["A", "A"], np.zeros((2, 2)), None, [0.0, 0.0], [0.0, 0.0])
    with pytest.raises(ValueError):
        m.update(["A", "B"], np.zeros((3, 2)), None, [0.0, 0.0], [0.0, 0.0])
