"""The paper's features against hand-computed geometry, and their invariances."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from marl_sa.core.engine import EpisodeRules
from marl_sa.core.features import Screen, observe, observe_within
from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM, Intruder
from marl_sa.core.units import R_NMAC_M, R_PZ_M


def _vel(heading_deg, speed_mps):
    """Ground velocity (east, north) of aircraft flying `heading_deg` (compass) at `speed_mps`."""
    h = np.radians(np.asarray(heading_deg, dtype=float))
    s = np.asarray(speed_mps, dtype=float)
    return np.stack([s * np.sin(h), s * np.cos(h)], axis=-1)


def _pair(own_pos, own_hdg, own_vel, int_pos, int_vel=(0.0, 0.0), int_hdg=0.0):
    """Intruder row of aircraft 0 (the ownship) against aircraft 1."""
    pos = np.array([own_pos, int_pos], dtype=float)
    vel = np.array([own_vel, int_vel], dtype=float)
    _, intruders = observe(pos, vel, [own_hdg, int_hdg], [30.0, 30.0], [30.0, 30.0])
    return intruders[0, 0]


def _row(d_m, sin_b, cos_b, v_r, v_t):
    return np.array([d_m - R_NMAC_M, d_m - R_PZ_M, sin_b, cos_b, float(d_m <= R_PZ_M), v_r, v_t])


# --- hand-computed geometry -----------------------------------------------------------------------------


def test_dead_ahead_closing_from_behind():
    # Ownship flies north at 50 m/s towards a hovering intruder 20 km north: closing at 50 m/s.
    row = _pair((0.0, 0.0), 0.0, (0.0, 50.0), (0.0, 20000.0))
    np.testing.assert_allclose(row, _row(20000.0, 0.0, 1.0, -50.0, 0.0), atol=1e-12)


def test_abeam_left_and_right():
    # Heading north: west is on the left (sin = +1), east on the right (sin = -1).
    left = _pair((0.0, 0.0), 0.0, (0.0, 40.0), (-5000.0, 0.0))
    right = _pair((0.0, 0.0), 0.0, (0.0, 40.0), (5000.0, 0.0))
    # Relative velocity (0, -40); radial (-1, 0) has tangential (0, -1); radial (1, 0) has (0, 1).
    np.testing.assert_allclose(left, _row(5000.0, 1.0, 0.0, 0.0, 40.0), atol=1e-12)
    np.testing.assert_allclose(right, _row(5000.0, -1.0, 0.0, 0.0, -40.0), atol=1e-12)
    assert left[Intruder.LOS] == 1.0 and right[Intruder.LOS] == 1.0


def test_bearing_follows_heading_east():
    # Heading east (090): north is on the left, south on the right, east ahead, west behind.
    for int_pos, sin_b, cos_b in [
        ((0.0, 3000.0), 1.0, 0.0),
        ((0.0, -3000.0), -1.0, 0.0),
        ((3000.0, 0.0), 0.0, 1.0),
        ((-3000.0, 0.0), 0.0, -1.0),
    ]:
        row = _pair((0.0, 0.0), 90.0, (0.0, 0.0), int_pos)
        assert row[Intruder.SIN_BEARING] == pytest.approx(sin_b, abs=1e-12)
        assert row[Intruder.COS_BEARING] == pytest.approx(cos_b, abs=1e-12)


def test_bearing_at_45_degrees():
    # Heading 045 and an intruder due north: 45 deg to the left.
    row = _pair((100.0, 200.0), 45.0, (0.0, 0.0), (100.0, 1200.0))
    assert row[Intruder.SIN_BEARING] == pytest.approx(np.sqrt(0.5), abs=1e-12)
    assert row[Intruder.COS_BEARING] == pytest.approx(np.sqrt(0.5), abs=1e-12)
    assert row[Intruder.D_NMAC_M] == pytest.approx(1000.0 - R_NMAC_M, abs=1e-9)


def test_behind_diverging():
    # Intruder 12 km behind, flying south at 30 m/s while the ownship flies north at 50 m/s.
    row = _pair((0.0, 0.0), 0.0, (0.0, 50.0), (0.0, -12000.0), (0.0, -30.0), 180.0)
    np.testing.assert_allclose(row, _row(12000.0, 0.0, -1.0, 80.0, 0.0), atol=1e-12)
    assert row[Intruder.LOS] == 0.0


def test_head_on_closing_both_sides():
    pos = np.array([[0.0, 0.0], [0.0, 10000.0]])
    vel = np.array([[0.0, 50.0], [0.0, -50.0]])
    own, intruders = observe(pos, vel, [0.0, 180.0], [50.0, 50.0], [60.0, 45.0])
    # The deviation keeps its sign: 10 m/s below the desired speed, 5 m/s above.
    np.testing.assert_allclose(own, [[50.0, -10.0], [50.0, 5.0]])
    # Each sees the other dead ahead, closing at 100 m/s with no tangential motion.
    for i in range(2):
        np.testing.assert_allclose(intruders[i, 0], _row(10000.0, 0.0, 1.0, -100.0, 0.0), atol=1e-12)


def test_tangential_is_radial_turned_counter_clockwise():
    # Intruder due east flying north: relative velocity along (-radial_y, radial_x) = north, positive.
    row = _pair((0.0, 0.0), 0.0, (0.0, 0.0), (10000.0, 0.0), (0.0, 50.0))
    assert row[Intruder.V_RADIAL_MPS] == pytest.approx(0.0, abs=1e-12)
    assert row[Intruder.V_TANGENTIAL_MPS] == pytest.approx(50.0)
    # Diverging at an angle: relative velocity (30, 40) against radial (0.6, 0.8) is purely radial.
    row = _pair((0.0, 0.0), 0.0, (0.0, 0.0), (6000.0, 8000.0), (30.0, 40.0))
    assert row[Intruder.V_RADIAL_MPS] == pytest.approx(50.0)
    assert row[Intruder.V_TANGENTIAL_MPS] == pytest.approx(0.0, abs=1e-12)


def test_los_flag_boundary_is_inclusive():
    on_boundary = _pair((0.0, 0.0), 0.0, (0.0, 0.0), (R_PZ_M, 0.0))
    just_out = _pair((0.0, 0.0), 0.0, (0.0, 0.0), (R_PZ_M + 0.01, 0.0))
    assert on_boundary[Intruder.LOS] == 1.0 and on_boundary[Intruder.D_PZ_M] == 0.0
    assert just_out[Intruder.LOS] == 0.0


def test_coincident_aircraft_take_the_ownship_heading_as_radial():
    # Same position, ownship heading 030 at 40 m/s, intruder hovering: the intruder is "dead ahead" and
    # the relative velocity (-own velocity) is purely radial, closing at 40 m/s.
    pos = np.array([[500.0, -300.0], [500.0, -300.0]])
    vel = np.array([_vel(30.0, 40.0), [0.0, 0.0]])
    _, intruders = observe(pos, vel, [30.0, 200.0], [40.0, 0.0], [40.0, 0.0])
    assert np.all(np.isfinite(intruders))
    np.testing.assert_allclose(intruders[0, 0], _row(0.0, 0.0, 1.0, -40.0, 0.0), atol=1e-12)
    # The hovering one, heading 200, sees the other dead ahead too, moving 170 deg off its heading.
    rel = np.radians(30.0 - 200.0)
    np.testing.assert_allclose(
        intruders[1, 0], _row(0.0, 0.0, 1.0, 40.0 * np.cos(rel), -40.0 * np.sin(rel)), atol=1e-12
    )


def test_hovering_aircraft_have_zero_relative_velocity():
    pos = np.array([[0.0, 0.0], [3000.0, 4000.0]])
    _, intruders = observe(pos, np.zeros((2, 2)), [10.0, 250.0], [0.0, 0.0], [20.0, 20.0])
    assert np.all(np.isfinite(intruders))
    np.testing.assert_array_equal(intruders[:, 0, Intruder.V_RADIAL_MPS], [0.0, 0.0])
    np.testing.assert_array_equal(intruders[:, 0, Intruder.V_TANGENTIAL_MPS], [0.0, 0.0])
    np.testing.assert_allclose(intruders[:, 0, Intruder.D_NMAC_M], 5000.0 - R_NMAC_M)


def test_no_aircraft_and_one_aircraft():
    own, intruders = observe(np.zeros((0, 2)), np.zeros((0, 2)), [], [], [])
    assert own.shape == (0, OWNSHIP_DIM) and intruders.shape == (0, 0, INTRUDER_DIM)
    own, intruders = observe([[1.0, 2.0]], [[3.0, 4.0]], [90.0], [20.0], [25.0])
    np.testing.assert_array_equal(own, [[20.0, -5.0]])
    assert intruders.shape == (1, 0, INTRUDER_DIM)
    for n in (0, 1):
        batch = observe_within(np.zeros((n, 2)), np.zeros((n, 2)), [0.0] * n, [0.0] * n, [0.0] * n, Screen(1e5))
        assert batch.ownship.shape == (n, OWNSHIP_DIM) and batch.intruders.shape == (n, 0, INTRUDER_DIM)
        assert batch.mask.shape == (n, 0) and batch.index.shape == (n, 0)


def test_intruders_in_ascending_index_order():
    # Aircraft on a line 1 km apart, all heading east: aircraft i sees j at (j - i) km ahead or behind.
    n = 4
    pos = np.stack([np.arange(n) * 1000.0, np.zeros(n)], axis=1)
    _, intruders = observe(pos, np.zeros((n, 2)), [90.0] * n, [0.0] * n, [0.0] * n)
    for i in range(n):
        others = [j for j in range(n) if j != i]
        d_m = np.abs(np.array(others) - i) * 1000.0
        np.testing.assert_allclose(intruders[i, :, Intruder.D_NMAC_M], d_m - R_NMAC_M)
        np.testing.assert_allclose(intruders[i, :, Intruder.COS_BEARING], np.sign(np.array(others) - i))


def test_rejects_bad_shapes():
    with pytest.raises(ValueError):
        observe(np.zeros((3, 3)), np.zeros((3, 3)), [0.0] * 3, [0.0] * 3, [0.0] * 3)
    with pytest.raises(ValueError):
        observe(np.zeros((3, 2)), np.zeros((2, 2)), [0.0] * 3, [0.0] * 3, [0.0] * 3)
    with pytest.raises(ValueError):
        observe(np.zeros((3, 2)), np.zeros((3, 2)), [0.0] * 2, [0.0] * 3, [0.0] * 3)


# --- observe_within -------------------------------------------------------------------------------------


def _line_scene(n):
    pos = np.stack([np.arange(n) * 1000.0, np.zeros(n)], axis=1)
    return pos, np.zeros((n, 2)), [90.0] * n, [0.0] * n, [0.0] * n


def test_observe_within_range_mask_and_index():
    # Aircraft 0..4 on a line 1 km apart; within 1.5 km each sees only its neighbours.
    batch = observe_within(*_line_scene(5), Screen(1500.0))
    np.testing.assert_array_equal(batch.index, [[1, -1], [0, 2], [1, 3], [2, 4], [3, -1]])
    np.testing.assert_array_equal(batch.mask, batch.index >= 0)
    assert batch.intruders.dtype == np.float32 and batch.ownship.dtype == np.float32
    np.testing.assert_array_equal(batch.intruders[0, 1], np.zeros(INTRUDER_DIM, dtype=np.float32))
    assert batch.intruders[1, 0, Intruder.COS_BEARING] == -1.0 and batch.intruders[1, 1, Intruder.COS_BEARING] == 1.0


def test_observe_within_keeps_the_nearest_in_index_order():
    # From aircraft 2 (at 2 km) the others are 2, 1, 1, 2, 3 km away; the nearest three are 1, 3 and the
    # lower-index one of the two at 2 km (aircraft 0), listed in ascending index order.
    batch = observe_within(*_line_scene(6), Screen(1e6, max_intruders=3))
    assert batch.index.shape == (6, 3)
    np.testing.assert_array_equal(batch.index[2], [0, 1, 3])
    np.testing.assert_array_equal(batch.index[0], [1, 2, 3])
    np.testing.assert_array_equal(batch.index[5], [2, 3, 4])
    none = observe_within(*_line_scene(6), Screen(1e6, max_intruders=0))
    assert none.intruders.shape == (6, 0, INTRUDER_DIM)


def test_observe_within_vertical_filter():
    pos, vel, hdg, cas, des = _line_scene(3)
    alt_m = [0.0, 500.0, 100.0]
    batch = observe_within(pos, vel, hdg, cas, des, Screen(1e6, max_vertical_m=200.0), alt_m)
    np.testing.assert_array_equal(batch.index, [[2], [-1], [0]])
    # "Within" includes the boundary, horizontally and vertically.
    edge = observe_within(pos, vel, hdg, cas, des, Screen(1000.0, max_vertical_m=400.0), alt_m)
    np.testing.assert_array_equal(edge.index, [[-1], [2], [1]])
    # alt_m alone does not filter.
    assert observe_within(pos, vel, hdg, cas, des, Screen(1e6), alt_m).index.shape == (3, 2)
    with pytest.raises(ValueError):
        observe_within(pos, vel, hdg, cas, des, Screen(1e6, max_vertical_m=200.0))


def test_screen_refuses_a_negative_intruder_cap():
    with pytest.raises(ValueError, match="max_intruders"):
        Screen(1e6, max_intruders=-1)


def test_the_rules_screen_follows_the_rules():
    rules = EpisodeRules(max_vertical_m=300.0)
    assert rules.screen == Screen(rules.max_range_m, rules.reward.r_pz_m, rules.reward.r_nmac_m, 300.0)
    assert rules.screen is rules.screen
    assert replace(rules, max_range_m=1000.0).screen == replace(rules.screen, max_range_m=1000.0)


# --- properties -----------------------------------------------------------------------------------------

_coord = st.floats(-2e5, 2e5, allow_nan=False)
_speed = st.floats(-150.0, 150.0, allow_nan=False)


@st.composite
def scenes(draw, max_n=7):
    """Arbitrary traffic; some aircraft share a position (coincident) and some hover."""
    n = draw(st.integers(0, max_n))
    points = draw(st.lists(st.tuples(_coord, _coord), min_size=1, max_size=max(n, 1)))
    which = draw(st.lists(st.integers(0, len(points) - 1), min_size=n, max_size=n))
    pos = np.array([points[k] for k in which], dtype=float).reshape(n, 2)
    vel = np.array(draw(st.lists(st.tuples(_speed, _speed), min_size=n, max_size=n)), dtype=float)
    vel = vel.reshape(n, 2) * np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)), float)[:, None]
    heading = np.array(draw(st.lists(st.floats(-720.0, 720.0), min_size=n, max_size=n)), dtype=float)
    cas = np.array(draw(st.lists(st.floats(0.0, 80.0), min_size=n, max_size=n)), dtype=float)
    desired = np.array(draw(st.lists(st.floats(0.0, 80.0), min_size=n, max_size=n)), dtype=float)
    return pos, vel, heading, cas, desired


def _pair_distances(pos):
    return np.hypot(pos[None, :, 0] - pos[:, None, 0], pos[None, :, 1] - pos[:, None, 1])


@settings(max_examples=60, deadline=None)
@given(scenes())
def test_finite_for_arbitrary_traffic(scene):
    own, intruders = observe(*scene)
    n = scene[0].shape[0]
    assert own.shape == (n, OWNSHIP_DIM) and intruders.shape == (n, max(n - 1, 0), INTRUDER_DIM)
    assert np.all(np.isfinite(own)) and np.all(np.isfinite(intruders))
    # The bearing is a unit vector, also for coincident aircraft.
    np.testing.assert_allclose(
        intruders[..., Intruder.SIN_BEARING] ** 2 + intruders[..., Intruder.COS_BEARING] ** 2, 1.0, atol=1e-9
    )
    batch = observe_within(*scene, Screen(5e4, max_intruders=3))
    assert all(np.all(np.isfinite(a)) for a in batch)


@settings(max_examples=60, deadline=None)
@given(scenes(), st.floats(-np.pi, np.pi), _coord, _coord)
def test_invariant_to_rotating_and_translating_the_scene(scene, angle_rad, tx_m, ty_m):
    pos, vel, heading, cas, desired = scene
    d_m = _pair_distances(pos)
    # A rotation moves each point by rounding errors of ~1e-11 m: the bearing of aircraft closer than a
    # metre, or the LoS flag right on the boundary, is not a stable thing to compare.
    assume(np.all((d_m == 0.0) | (d_m > 1.0)))
    assume(np.all(np.abs(d_m - R_PZ_M) > 1e-6))
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    rot = np.array([[c, -s], [s, c]])
    moved = (
        pos @ rot.T + np.array([tx_m, ty_m]),
        vel @ rot.T,
        heading - np.degrees(angle_rad),  # counter-clockwise in math is anticlockwise on the compass
        cas,
        desired,
    )
    own0, int0 = observe(*scene)
    own1, int1 = observe(*moved)
    np.testing.assert_array_equal(own0, own1)
    np.testing.assert_allclose(int1, int0, rtol=1e-9, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(scenes())
def test_los_flag_agrees_with_distance(scene):
    _, intruders = observe(*scene)
    los = intruders[..., Intruder.LOS]
    assert set(np.unique(los)) <= {0.0, 1.0}
    np.testing.assert_array_equal(los == 1.0, intruders[..., Intruder.D_PZ_M] <= 0.0)
    n = scene[0].shape[0]
    if n > 1:
        d_m = _pair_distances(scene[0])[~np.eye(n, dtype=bool)].reshape(n, n - 1)
        clear = np.abs(d_m - R_PZ_M) > 1e-6
        np.testing.assert_array_equal((los == 1.0)[clear], (d_m <= R_PZ_M)[clear])
        np.testing.assert_allclose(intruders[..., Intruder.D_NMAC_M], d_m - R_NMAC_M, rtol=1e-12, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    scenes(),
    st.floats(0.0, 3e5),
    st.one_of(st.none(), st.floats(0.0, 3000.0)),
    st.lists(st.floats(0.0, 3000.0), min_size=7, max_size=7),
)
def test_observe_within_equals_observe_on_pairs_in_range(scene, max_range_m, max_vertical_m, alts):
    pos = scene[0]
    n = pos.shape[0]
    alt_m = np.array(alts[:n])
    d_m = _pair_distances(pos)
    dz_m = np.abs(alt_m[None, :] - alt_m[:, None])
    assume(np.all(np.abs(d_m - max_range_m) > 1e-6 * max(max_range_m, 1.0)))
    expected = (d_m <= max_range_m) & ~np.eye(n, dtype=bool)
    if max_vertical_m is not None:
        assume(np.all(np.abs(dz_m - max_vertical_m) > 1e-6))
        expected &= dz_m <= max_vertical_m

    own, intruders = observe(*scene)
    batch = observe_within(*scene, Screen(max_range_m, max_vertical_m=max_vertical_m), alt_m)
    np.testing.assert_array_equal(batch.ownship, own.astype(np.float32))
    assert batch.mask.shape[1] == (expected.sum(axis=1).max() if n else 0)
    for i in range(n):
        js = np.flatnonzero(expected[i])
        count = js.size
        np.testing.assert_array_equal(batch.index[i, :count], js)
        np.testing.assert_array_equal(batch.index[i, count:], -1)
        np.testing.assert_array_equal(batch.mask[i], np.arange(batch.mask.shape[1]) < count)
        slots = js - (js > i)  # observe's column of intruder j for ownship i
        np.testing.assert_array_equal(batch.intruders[i, :count], intruders[i, slots].astype(np.float32))
        np.testing.assert_array_equal(batch.intruders[i, count:], 0.0)


_SUBNORMAL_GAP_SCENE = (np.array([[0.0, 0.0], [0.0, 4.7e-212], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]),
                        np.zeros((5, 2)), np.zeros(5), np.zeros(5), np.zeros(5))


@settings(max_examples=60, deadline=None)
@given(scenes(), st.integers(0, 4))
@example(_SUBNORMAL_GAP_SCENE, 1)
def test_observe_within_keeps_the_nearest(scene, max_intruders):
    pos = scene[0]
    n = pos.shape[0]
    full = observe_within(*scene, Screen(1e6))
    kept = observe_within(*scene, Screen(1e6, max_intruders=max_intruders))
    assert kept.mask.shape[1] == min(max_intruders, max(n - 1, 0))
    d_m = _pair_distances(pos)
    for i in range(n):
        chosen = kept.index[i][kept.mask[i]]
        dropped = np.setdiff1d(full.index[i][full.mask[i]], chosen)
        assert chosen.size == min(max_intruders, n - 1)
        assert np.all(np.diff(chosen) > 0)
        if chosen.size and dropped.size:
            # The screen ranks squared distances, which cannot order distances under about 1e-154 m
            # (their squares underflow to 0); a nanometre is far below anything a position resolves.
            assert d_m[i, chosen].max() <= d_m[i, dropped].min() + 1e-9
