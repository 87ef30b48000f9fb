"""The shared pairwise geometry (`metrics.pairwise`) gives the plain calls' results to the bit."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_sa.core import features, metrics
from marl_sa.core.episode import EpisodeRules, EpisodeTracker
from marl_sa.core.reward import DEFAULT_REWARD_CONFIG, reward, time_to_los_s
from marl_sa.core.snapshot import Snapshot
from marl_sa.core.units import NM_TO_M


def _scene(seed: int, n: int, spread_m: float, layered: bool):
    """Random traffic with the awkward cases on purpose: a close pair, a coincident pair, equal velocities."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-spread_m, spread_m, (n, 2))
    vel = rng.uniform(-60.0, 60.0, (n, 2))
    if n >= 2:
        pos[1] = pos[0] + rng.uniform(-3000.0, 3000.0, 2)
    if n >= 4:
        pos[3] = pos[2]
        vel[3] = vel[0]
    alt = rng.choice([100.0, 150.0, 600.0], n) if layered else None
    heading = rng.uniform(0.0, 360.0, n)
    cas = rng.uniform(0.0, 70.0, n)
    desired = rng.uniform(0.0, 70.0, n)
    return pos, vel, alt, heading, cas, desired


def _assert_same(a, b):
    """Equal values, shapes and dtypes, -0.0 told from 0.0."""
    if isinstance(a, tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype
    assert a.tobytes() == b.tobytes()


scenes = st.tuples(
    st.integers(0, 2**31),
    st.sampled_from([0, 1, 2, 3, 4, 5, 8, 20]),
    st.sampled_from([2000.0, 20000.0, 90000.0]),
    st.booleans(),
)


@settings(max_examples=80, deadline=None)
@given(scenes)
def test_shared_geometry_gives_the_plain_results(scene):
    pos, vel, alt, heading, cas, desired = _scene(*scene)
    pairs = metrics.pairwise(pos, vel, alt)
    cfg = DEFAULT_REWARD_CONFIG

    _assert_same(metrics.separation_masks(pos, alt, pairs=pairs), metrics.separation_masks(pos, alt))
    _assert_same(time_to_los_s(pos, vel, cfg.r_pz_m, alt, pairs=pairs), time_to_los_s(pos, vel, cfg.r_pz_m, alt))
    _assert_same(tuple(reward(pos, vel, cas, desired, 77.0, alt_m=alt, pairs=pairs)),
                 tuple(reward(pos, vel, cas, desired, 77.0, alt_m=alt)))
    alt_or_zero = np.zeros(len(cas)) if alt is None else alt
    for screen in (features.Screen(1e9), features.Screen(15000.0),
                   features.Screen(15000.0, max_vertical_m=100.0, max_intruders=3),
                   features.Screen(60.0 * NM_TO_M, max_intruders=0)):
        _assert_same(
            tuple(features.observe_within(pos, vel, heading, cas, desired, screen, alt_or_zero, pairs=pairs)),
            tuple(features.observe_within(pos, vel, heading, cas, desired, screen, alt_or_zero)),
        )

    shared, plain = metrics.EpisodeMetrics(), metrics.EpisodeMetrics()
    callsigns = [f"AC{k}" for k in range(len(cas))]
    assert shared.update(callsigns, pos, alt, cas, desired, pairs=pairs) == plain.update(callsigns, pos, alt, cas,
                                                                                         desired)
    assert shared.as_row() == pytest.approx(plain.as_row(), nan_ok=True)


@settings(max_examples=40, deadline=None)
@given(scenes, st.integers(0, 2**31))
def test_subset_is_the_geometry_of_the_subset(scene, seed):
    pos, vel, alt, *_ = _scene(*scene)
    keep = np.random.default_rng(seed).random(len(pos)) < 0.6
    sub = metrics.pairwise(pos, vel, alt).subset(keep)
    direct = metrics.pairwise(pos[keep], vel[keep], None if alt is None else alt[keep])
    for name in ("rel", "d2_m2", "d_m", "dv2_m2ps2", "dz_m"):
        a, b = getattr(sub, name), getattr(direct, name)
        assert (a is None) == (b is None)
        if a is not None:
            _assert_same(a, b)


def _groups(seed: int, sizes, spread_m: float, layered: bool):
    """Several skies stacked environment-major, each its own _scene (one over another: they overlap)."""
    parts = [_scene(seed + g, n, spread_m, layered) for g, n in enumerate(sizes)]
    stacked = [None if parts[0][k] is None else np.concatenate([p[k] for p in parts]) for k in range(6)]
    group = np.repeat(np.arange(len(sizes)), sizes)
    return parts, stacked, group


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31), st.lists(st.sampled_from([0, 1, 2, 3, 5, 8]), min_size=1, max_size=5),
       st.sampled_from([2000.0, 20000.0]), st.booleans())
def test_grouped_geometry_gives_each_group_its_own_results(seed, sizes, spread_m, layered):
    """`pairwise_groups` of stacked skies: every consumer gives each sky what its own `pairwise` gives, to the
    bit; pairs across skies do not exist (the skies overlap here, so a cross pair would show)."""
    parts, (pos, vel, alt, heading, cas, desired), group = _groups(seed, sizes, spread_m, layered)
    pairs = metrics.pairwise_groups(pos, vel, alt, group)
    cfg = DEFAULT_REWARD_CONFIG
    starts = np.r_[0, np.cumsum(sizes)]
    width = max(sizes)
    assert pairs.d_m.shape == (len(pos), width) and pairs.cols.shape == (len(pos), width)

    los, nmac = metrics.separation_masks(pos, alt, pairs=pairs)
    t_los = time_to_los_s(pos, vel, cfg.r_pz_m, alt, pairs=pairs)
    terms = reward(pos, vel, cas, desired, 77.0, alt_m=alt, pairs=pairs)
    alt_or_zero = np.zeros(len(cas)) if alt is None else alt
    screens = [features.Screen(r, cfg.r_pz_m, cfg.r_nmac_m, v) for r, v in ((1e9, None), (15000.0, None),
                                                                            (15000.0, 100.0))]
    observed = [features.observe_pairs(pairs, heading, features.ownship_columns(cas, cas - desired), screen,
                                       alt_or_zero) for screen in screens]
    for g, (p, v, a, h, c, d) in enumerate(parts):
        rows, n = slice(starts[g], starts[g + 1]), sizes[g]
        own = metrics.pairwise(p, v, a)
        for grouped, square in ((los, metrics.separation_masks(p, a, pairs=own)[0]),
                                (nmac, metrics.separation_masks(p, a, pairs=own)[1]),
                                (t_los, time_to_los_s(p, v, cfg.r_pz_m, a))):
            _assert_same(np.ascontiguousarray(grouped[rows, :n]), square)
        assert not los[rows, n:].any() and not nmac[rows, n:].any() and np.isinf(t_los[rows, n:]).all()
        _assert_same(tuple(x[rows] for x in terms), tuple(reward(p, v, c, d, 77.0, alt_m=a)))
        for screen, obs in zip(screens, observed, strict=True):
            alone = features.observe_within(p, v, h, c, d, screen, np.zeros(n) if a is None else a)
            k = alone.mask.shape[1]
            _assert_same(obs.ownship[rows], alone.ownship)
            _assert_same(np.ascontiguousarray(obs.intruders[rows, :k]), alone.intruders)
            _assert_same(np.ascontiguousarray(obs.mask[rows, :k]), alone.mask)
            _assert_same(np.ascontiguousarray(obs.index[rows, :k]), np.where(alone.mask, alone.index + starts[g], -1))
            assert not obs.mask[rows, k:].any()

    # The metrics name each sky's own pairs, and a subset is the geometry of what it keeps.
    callsigns = [f"G{g}AC{k}" for g, n in enumerate(sizes) for k in range(n)]
    events = metrics.EpisodeMetrics().update(callsigns, pos, alt, cas, desired, pairs=pairs)
    alone = [metrics.EpisodeMetrics().update(callsigns[starts[g]:starts[g + 1]], p, a, c, d)
             for g, (p, _, a, _, c, d) in enumerate(parts)]
    assert events.los_pairs == sorted(x for e in alone for x in e.los_pairs)
    assert events.nmac_pairs == sorted(x for e in alone for x in e.nmac_pairs)
    keep = np.random.default_rng(seed).random(len(pos)) < 0.6
    sub = pairs.subset(keep)
    direct = metrics.pairwise_groups(pos[keep], vel[keep], None if alt is None else alt[keep], group[keep])
    for name in ("rel", "d2_m2", "d_m", "dv2_m2ps2", "dz_m", "cols", "self_flat"):
        a, b = getattr(sub, name), getattr(direct, name)
        assert (a is None) == (b is None)
        if a is not None:
            _assert_same(a, b)


def test_grouped_geometry_refuses_unsorted_groups():
    pos, vel, *_ = _scene(3, 4, 9000.0, False)
    with pytest.raises(ValueError, match="non-decreasing"):
        metrics.pairwise_groups(pos, vel, None, [0, 1, 0, 1])


def test_shared_arrays_are_read_only():
    pos, vel, alt, *_ = _scene(1, 5, 9000.0, True)
    pairs = metrics.pairwise(pos, vel, alt)
    los, nmac = metrics.separation_masks(pos, alt, pairs=pairs)
    assert metrics.separation_masks(pos, alt, pairs=pairs)[0] is los  # computed once per set of radii
    for a in (pairs.rel, pairs.d_m, pairs.d2_m2, pairs.dz_m, los, nmac):
        with pytest.raises(ValueError):
            a[0, ...] = 0


def test_pairs_of_other_traffic_are_refused():
    pos, vel, _, heading, cas, desired = _scene(2, 4, 9000.0, False)
    other = metrics.pairwise(pos[:3], vel[:3])
    with pytest.raises(ValueError, match="pairs"):
        reward(pos, vel, cas, desired, 77.0, pairs=other)
    with pytest.raises(ValueError, match="pairs"):
        features.observe_within(pos, vel, heading, cas, desired, features.Screen(1e9), pairs=other)
    with pytest.raises(ValueError, match="velocities"):
        reward(pos, vel, cas, desired, 77.0, pairs=metrics.pairwise(pos))


def _snapshot(t_s: float, callsigns, pos, vel, alt, lnav, active_wp, n_wp) -> Snapshot:
    n = len(callsigns)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    return Snapshot(time_s=t_s, callsigns=tuple(callsigns), actypes=("EC35",) * n, lat_deg=np.zeros(n),
                    lon_deg=np.zeros(n), pos_m=pos, alt_m=alt, vel_mps=vel,
                    heading_deg=np.degrees(np.arctan2(vel[:, 0], vel[:, 1])) % 360.0, cas_mps=speed,
                    tas_mps=speed, vmin_mps=np.zeros(n), vmax_mps=np.full(n, 77.0), lnav=lnav,
                    active_wp=active_wp, n_wp=n_wp, conf_pairs=(), los_pairs=(), centre_lat_deg=0.0,
                    centre_lon_deg=0.0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31), st.sampled_from([3, 4, 12]), st.sampled_from([None, 200.0]))
def test_controller_ticks_match_the_plain_calls(seed, n, max_vertical_m):
    """Second by second, with arrivals, ETA and NMAC removals and the cached per-aircraft rows."""
    rng = np.random.default_rng(seed)
    ctl = EpisodeTracker(EpisodeRules(max_vertical_m=max_vertical_m))
    ref = metrics.EpisodeMetrics()
    callsigns = [f"AC{k}" for k in range(n)]
    pos, vel = rng.uniform(-20000.0, 20000.0, (n, 2)), rng.uniform(-60.0, 60.0, (n, 2))
    pos[1] = pos[0] + 50.0  # an NMAC in the first second
    alt = rng.choice([150.0, 150.0, 600.0], n)
    lnav, active_wp, n_wp = np.ones(n, bool), np.zeros(n, np.int64), np.full(n, 3, np.int64)
    ctl.register("AC2", 40.0, float(rng.uniform(5.0, 40.0)))  # an ETA removal
    desired = {"AC2": 40.0}
    for t in range(30):
        snap = _snapshot(float(t), callsigns, pos.copy(), vel.copy(), alt.copy(), lnav.copy(), active_wp.copy(),
                         n_wp.copy())
        tick = ctl.update(snap, with_reward=True, route_remaining_m=lambda cs: 0.0 if cs == "AC3" else 1e6)
        want = np.array([desired.setdefault(cs, float(snap.cas_mps[k])) for k, cs in enumerate(callsigns)])
        h_min_m = min(ref.h_pz_m, ref.h_nmac_m, DEFAULT_REWARD_CONFIG.h_pz_m, DEFAULT_REWARD_CONFIG.h_nmac_m)
        vertical = alt if alt.size and alt.max() - alt.min() >= h_min_m else None
        assert tick.events == ref.update(callsigns, snap.pos_m, vertical, snap.cas_mps, want)
        terms = reward(snap.pos_m, snap.vel_mps, snap.cas_mps, want, snap.vmax_mps, alt_m=vertical)
        assert tick.rewards == dict(zip(callsigns, terms.reward.tolist(), strict=True))
        stay = np.array([cs not in tick.removed for cs in callsigns], dtype=bool)
        obs = features.observe_within(snap.pos_m[stay], snap.vel_mps[stay], snap.heading_deg[stay],
                                      snap.cas_mps[stay], want[stay],
                                      features.Screen(ctl.cfg.max_range_m, max_vertical_m=max_vertical_m), alt[stay])
        _assert_same((tick.ownship, tick.intruders, tick.mask), (obs.ownship, obs.intruders, obs.mask))
        _assert_same(tick.desired_cas_mps, want[stay])

        callsigns = [cs for cs, k in zip(callsigns, stay, strict=True) if k]
        pos, vel, alt = pos[stay] + 30.0 * vel[stay], vel[stay], alt[stay]
        lnav, active_wp, n_wp = lnav[stay], active_wp[stay], n_wp[stay]
        if "AC3" in callsigns and t == 5:  # AC3 passes its last waypoint: a destination removal next second
            k = callsigns.index("AC3")
            lnav[k], active_wp[k] = False, 2
        if t == 10:
            callsigns.append("NEW")
            pos = np.vstack([pos, [0.0, 0.0]])
            vel = np.vstack([vel, [30.0, 0.0]])
            alt, lnav = np.append(alt, 150.0), np.append(lnav, True)
            active_wp, n_wp = np.append(active_wp, 0), np.append(n_wp, 3)
    assert ctl.summary() == pytest.approx(ref.as_row() | {k: v for k, v in ctl.summary().items()
                                                          if k.startswith("removed_")}, nan_ok=True)
