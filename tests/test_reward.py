"""The paper's reward, branch by branch, and the time to loss of separation, on constructed snapshots."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_sa.core.reward import RewardConfig, reward, time_to_los_s
from marl_sa.core.units import H_NMAC_M, H_PZ_M, R_NMAC_M, R_PZ_M

V_MAX_MPS = 70.0


# --- time to loss of separation -------------------------------------------------------------------------


def test_head_on_entry_time():
    # 20 km apart, closing at 100 m/s: the 9260 m circle is reached after (20000 - 9260) / 100 s.
    pos = [[0.0, 0.0], [0.0, 20000.0]]
    vel = [[0.0, 50.0], [0.0, -50.0]]
    t = time_to_los_s(pos, vel, R_PZ_M)
    assert t[0, 1] == pytest.approx(107.4, rel=1e-12)
    assert t[1, 0] == t[0, 1]
    assert np.all(np.isinf(np.diag(t)))


def test_offset_crossing_entry_time():
    # The intruder passes 5 km abeam: it enters the circle when its along-track offset is
    # sqrt(9260^2 - 5000^2) m, closing at 100 m/s from 30 km.
    t = time_to_los_s([[0.0, 0.0], [5000.0, 30000.0]], [[0.0, 0.0], [0.0, -100.0]], R_PZ_M)
    expected = (30000.0 - np.sqrt(R_PZ_M**2 - 5000.0**2)) / 100.0
    assert t[0, 1] == pytest.approx(expected, rel=1e-12)


def test_never_entering_pairs_are_inf():
    pos = [[0.0, 0.0], [0.0, 20000.0]]
    diverging = time_to_los_s(pos, [[0.0, -50.0], [0.0, 50.0]], R_PZ_M)
    parallel = time_to_los_s(pos, [[30.0, 40.0], [30.0, 40.0]], R_PZ_M)
    hovering = time_to_los_s(pos, np.zeros((2, 2)), R_PZ_M)
    passing_wide = time_to_los_s([[0.0, 0.0], [10000.0, 30000.0]], [[0.0, 0.0], [0.0, -100.0]], R_PZ_M)
    for t in (diverging, parallel, hovering, passing_wide):
        np.testing.assert_array_equal(t, np.full((2, 2), np.inf))


def test_negligible_relative_speed_never_enters():
    # 1 m outside, closing at 1e-278 m/s: the squares underflow; the pair is treated as still.
    t = time_to_los_s([[0.0, 0.0], [0.0, R_PZ_M + 1.0]], [[0.0, 0.0], [0.0, -1e-278]], R_PZ_M)
    assert t[0, 1] == np.inf
    slow = time_to_los_s([[0.0, 0.0], [0.0, R_PZ_M + 1.0]], [[0.0, 0.0], [0.0, -1e-6]], R_PZ_M)
    assert slow[0, 1] == pytest.approx(1e6)


def test_already_inside_is_zero_even_when_diverging():
    t = time_to_los_s([[0.0, 0.0], [0.0, 5000.0]], [[0.0, -50.0], [0.0, 50.0]], R_PZ_M)
    np.testing.assert_array_equal(t, [[np.inf, 0.0], [0.0, np.inf]])
    on_boundary = time_to_los_s([[0.0, 0.0], [R_PZ_M, 0.0]], np.zeros((2, 2)), R_PZ_M)
    assert on_boundary[0, 1] == 0.0


def test_vertical_separation_removes_the_conflict():
    pos = [[0.0, 0.0], [0.0, 20000.0]]
    vel = [[0.0, 50.0], [0.0, -50.0]]
    apart = time_to_los_s(pos, vel, R_PZ_M, alt_m=[0.0, H_PZ_M], h_pz_m=H_PZ_M)
    close = time_to_los_s(pos, vel, R_PZ_M, alt_m=[0.0, H_PZ_M - 1.0], h_pz_m=H_PZ_M)
    np.testing.assert_array_equal(apart, np.full((2, 2), np.inf))
    assert close[0, 1] == pytest.approx(107.4)
    inside_but_above = time_to_los_s([[0.0, 0.0], [0.0, 100.0]], np.zeros((2, 2)), R_PZ_M, [0.0, 500.0])
    assert inside_but_above[0, 1] == np.inf


def test_time_to_los_empty_and_single():
    assert time_to_los_s(np.zeros((0, 2)), np.zeros((0, 2)), R_PZ_M).shape == (0, 0)
    np.testing.assert_array_equal(time_to_los_s([[1.0, 2.0]], [[3.0, 4.0]], R_PZ_M), [[np.inf]])


_coord = st.floats(-1e5, 1e5, allow_nan=False)
_speed = st.floats(-150.0, 150.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(_coord, _coord, _speed, _speed), min_size=0, max_size=6),
    st.booleans(),
)
def test_time_to_los_is_the_first_entry(rows, duplicate_first):
    if duplicate_first and rows:
        rows = rows + [rows[0]]
    a = np.array(rows, dtype=float).reshape(-1, 4)
    pos, vel = a[:, :2], a[:, 2:]
    t = time_to_los_s(pos, vel, R_PZ_M)
    assert np.all(t >= 0.0) and not np.any(np.isnan(t))
    np.testing.assert_array_equal(t, t.T)
    i, j = np.nonzero(np.isfinite(t))
    p = pos[j] - pos[i] + (vel[j] - vel[i]) * t[i, j, None]
    # At the entry time the pair is on the circle (or inside, for t = 0) ...
    assert np.all(np.hypot(p[:, 0], p[:, 1]) <= R_PZ_M * (1 + 1e-9))
    # ... and a little before it, still outside (a relative step: relative speeds can be tiny).
    later = t[i, j] > 0.0
    q = pos[j] - pos[i] + (vel[j] - vel[i]) * (t[i, j, None] * (1.0 - 1e-6))
    assert np.all(np.hypot(q[later, 0], q[later, 1]) >= R_PZ_M * (1 - 1e-9))


# --- reward branches ------------------------------------------------------------------------------------


def test_no_conflict_rewards_proximity_to_desired_speed():
    # Two aircraft 40 km apart flying away from each other.
    pos = [[0.0, 0.0], [0.0, 40000.0]]
    vel = [[0.0, -30.0], [0.0, 35.0]]
    out = reward(pos, vel, [30.0, 35.0], [35.0, 35.0], V_MAX_MPS)
    np.testing.assert_allclose(out.reward, [1.0 - 5.0 / 70.0, 1.0])
    np.testing.assert_array_equal(out.in_conflict, [False, False])
    np.testing.assert_array_equal(out.min_tlos_s, [np.inf, np.inf])


def test_speed_term_per_aircraft_limits_and_clip():
    pos = [[0.0, 0.0], [0.0, 40000.0], [40000.0, 0.0]]
    out = reward(pos, np.zeros((3, 2)), [0.0, 10.0, 50.0], [100.0, 20.0, 50.0], np.array([70.0, 40.0, 60.0]))
    np.testing.assert_allclose(out.reward, [0.0, 0.75, 1.0])
    cfg = RewardConfig(alpha_v=0.5, v_min_mps=20.0)
    out = reward(pos, np.zeros((3, 2)), [30.0, 30.0, 30.0], [40.0, 30.0, 35.0], 60.0, cfg)
    np.testing.assert_allclose(out.reward, [0.5 * 0.75, 0.5, 0.5 * (1.0 - 5.0 / 40.0)])


def test_speed_term_without_a_speed_range_is_finite():
    out = reward([[0.0, 0.0], [0.0, 40000.0]], np.zeros((2, 2)), [10.0, 0.0], [10.0, 5.0], 0.0)
    np.testing.assert_array_equal(out.reward, [1.0, 0.0])


def test_conflict_before_los_penalises_time_to_intrusion():
    # Head-on, 20 km apart, closing at 100 m/s: tLoS = 107.4 s within L = 120 s, not yet in LoS.
    pos = [[0.0, 0.0], [0.0, 20000.0]]
    vel = [[0.0, 50.0], [0.0, -50.0]]
    out = reward(pos, vel, [50.0, 50.0], [50.0, 50.0], V_MAX_MPS)
    np.testing.assert_allclose(out.reward, [-(120.0 - 107.4) / 120.0] * 2)
    np.testing.assert_array_equal(out.in_conflict, [True, True])
    np.testing.assert_array_equal(out.in_los, [False, False])
    np.testing.assert_allclose(out.min_tlos_s, [107.4, 107.4])
    # Beyond the look-ahead: 30 km apart is 207.4 s away, no conflict.
    far = reward([[0.0, 0.0], [0.0, 30000.0]], vel, [50.0, 50.0], [50.0, 50.0], V_MAX_MPS)
    np.testing.assert_array_equal(far.in_conflict, [False, False])
    np.testing.assert_allclose(far.reward, [1.0, 1.0])


def test_los_adds_the_distance_penalty():
    # 5 km apart (inside 5 NM): tLoS = 0, so the conflict term is -1, and the LoS term is the distance
    # into the zone normalised by r_pz - r_nmac.
    out = reward([[0.0, 0.0], [3000.0, 4000.0]], np.zeros((2, 2)), [20.0, 20.0], [20.0, 20.0], V_MAX_MPS)
    expected = -1.0 - (R_PZ_M - 5000.0) / (R_PZ_M - R_NMAC_M)
    np.testing.assert_allclose(out.reward, [expected, expected])
    np.testing.assert_array_equal(out.in_los, [True, True])
    np.testing.assert_array_equal(out.in_conflict, [True, True])
    np.testing.assert_array_equal(out.min_tlos_s, [0.0, 0.0])


def test_conflict_uses_the_nearest_and_the_soonest_intruder():
    # Aircraft 0 hovers; 1 is 8 km east, hovering (in LoS); 2 approaches from 20 km north at 100 m/s.
    pos = [[0.0, 0.0], [8000.0, 0.0], [0.0, 20000.0]]
    vel = [[0.0, 0.0], [0.0, 0.0], [0.0, -100.0]]
    cfg = RewardConfig(alpha_conflict=2.0, alpha_los=3.0)
    out = reward(pos, vel, [20.0] * 3, [20.0] * 3, V_MAX_MPS, cfg)
    d_hat_0 = (R_PZ_M - 8000.0) / (R_PZ_M - R_NMAC_M)
    assert out.reward[0] == pytest.approx(-2.0 * 1.0 - 3.0 * d_hat_0)
    # Aircraft 2 sees 0 in 107.4 s and 1 (offset 8 km) later; neither is within 5 NM yet.
    t_2_s = (20000.0 - R_PZ_M) / 100.0
    assert out.min_tlos_s[2] == pytest.approx(t_2_s)
    assert out.reward[2] == pytest.approx(-2.0 * (120.0 - t_2_s) / 120.0)


def test_nmac_overrides_everything():
    pos = [[0.0, 0.0], [100.0, 0.0], [50000.0, 0.0]]
    out = reward(pos, np.zeros((3, 2)), [20.0] * 3, [20.0] * 3, V_MAX_MPS)
    np.testing.assert_array_equal(out.reward, [-100.0, -100.0, 1.0])
    np.testing.assert_array_equal(out.in_nmac, [True, True, False])
    coincident = reward([[5.0, 5.0], [5.0, 5.0]], np.zeros((2, 2)), [0.0, 0.0], [0.0, 0.0], V_MAX_MPS)
    np.testing.assert_array_equal(coincident.reward, [-100.0, -100.0])
    cfg = RewardConfig(nmac_penalty=7.0)
    assert reward(pos, np.zeros((3, 2)), [20.0] * 3, [20.0] * 3, V_MAX_MPS, cfg).reward[0] == -7.0


def test_altitude_decides_nmac_and_los():
    pos = [[0.0, 0.0], [100.0, 0.0]]  # within the NMAC radius horizontally
    zero = np.zeros((2, 2))
    # 100 m apart vertically: more than 100 ft (no NMAC), less than 1000 ft (LoS); d_hat clips at 1.
    los = reward(pos, zero, [20.0] * 2, [20.0] * 2, V_MAX_MPS, alt_m=[300.0, 400.0])
    np.testing.assert_array_equal(los.in_nmac, [False, False])
    np.testing.assert_array_equal(los.in_los, [True, True])
    np.testing.assert_array_equal(los.reward, [-2.0, -2.0])
    # The distance penalty counts only intruders inside the vertical zone: 0 has one 1 km away at the
    # same altitude and one 100 m away 2 km above.
    three = reward(
        [[0.0, 0.0], [1000.0, 0.0], [100.0, 0.0]],
        np.zeros((3, 2)),
        [20.0] * 3,
        [20.0] * 3,
        V_MAX_MPS,
        alt_m=[0.0, 0.0, 2000.0],
    )
    assert three.reward[0] == pytest.approx(-1.0 - (R_PZ_M - 1000.0) / (R_PZ_M - R_NMAC_M))
    assert three.reward[2] == pytest.approx(1.0)
    # Exactly h_nmac apart is not an NMAC; just under it is.
    at_h_nmac = reward(pos, zero, [20.0] * 2, [20.0] * 2, V_MAX_MPS, alt_m=[0.0, H_NMAC_M])
    assert not at_h_nmac.in_nmac.any()
    under = reward(pos, zero, [20.0] * 2, [20.0] * 2, V_MAX_MPS, alt_m=[0.0, H_NMAC_M - 0.01])
    np.testing.assert_array_equal(under.reward, [-100.0, -100.0])
    # 400 m apart vertically: separated, the speed reward.
    clear = reward(pos, zero, [20.0] * 2, [30.0] * 2, V_MAX_MPS, alt_m=[300.0, 700.0])
    np.testing.assert_array_equal(clear.in_los, [False, False])
    np.testing.assert_allclose(clear.reward, [1.0 - 10.0 / 70.0] * 2)


def test_no_aircraft_and_one_aircraft():
    out = reward(np.zeros((0, 2)), np.zeros((0, 2)), [], [], V_MAX_MPS)
    assert out.reward.shape == (0,) and out.min_tlos_s.shape == (0,)
    out = reward([[0.0, 0.0]], [[0.0, 0.0]], [35.0], [42.0], V_MAX_MPS)
    np.testing.assert_allclose(out.reward, [0.9])
    assert out.min_tlos_s[0] == np.inf and not out.in_conflict[0]


def test_config_defaults_and_validation():
    cfg = RewardConfig()
    assert (cfg.lookahead_s, cfg.alpha_v, cfg.alpha_conflict, cfg.alpha_los, cfg.nmac_penalty) == (
        120.0,
        1.0,
        1.0,
        1.0,
        100.0,
    )
    assert (cfg.r_pz_m, cfg.r_nmac_m, cfg.h_pz_m, cfg.h_nmac_m, cfg.v_min_mps) == (
        R_PZ_M,
        R_NMAC_M,
        H_PZ_M,
        H_NMAC_M,
        0.0,
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.alpha_v = 2.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        RewardConfig(lookahead_s=0.0)
    with pytest.raises(ValueError):
        RewardConfig(r_pz_m=100.0, r_nmac_m=100.0)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(_coord, _coord, _speed, _speed, st.floats(0.0, 80.0)), min_size=0, max_size=6),
    st.booleans(),
)
def test_reward_is_finite_and_bounded(rows, duplicate_first):
    if duplicate_first and rows:
        rows = rows + [rows[0]]
    a = np.array(rows, dtype=float).reshape(-1, 5)
    out = reward(a[:, :2], a[:, 2:4], a[:, 4], np.full(len(a), 40.0), V_MAX_MPS)
    assert np.all(np.isfinite(out.reward))
    nmac = out.reward == -100.0
    np.testing.assert_array_equal(nmac, out.in_nmac)
    rest = out.reward[~nmac]
    assert np.all((rest >= -2.0) & (rest <= 1.0))
    assert np.all(out.in_conflict[out.in_los])
    np.testing.assert_array_equal(out.reward[~out.in_conflict & ~nmac] >= 0.0, True)
