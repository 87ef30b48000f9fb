"""The paper's ownship and intruder features (Section "State Space"), as pure numpy functions.

Everything is SI: positions in m as (east, north), velocities in m/s, speeds (CAS) in m/s, headings in
BlueSky's compass degrees (0 = north, clockwise). Scaling for the network is the policy's job, not ours.

The columns are `marl_sa.core.obs_spec`'s, in its order: ownship [cas, cas - desired], the deviation signed (the
paper's network takes its absolute value); intruder, for ownship i and intruder j,
    [d - r_nmac, d - r_pz, sin(theta), cos(theta), los, v_radial, v_tangential]
with d the horizontal distance, theta the bearing of j relative to i's heading (dead ahead cos = 1, on
the left sin = +1), los = 1.0 where d <= r_pz, and the relative velocity v_j - v_i projected on the radial
unit vector (i to j) and on that vector turned 90 deg counter-clockwise.

One implementation of the pair geometry (`_pair_features`) serves both `observe` (every pair) and
`observe_within` (pairs within a range, padded), so the two agree to the bit before the final cast.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numpy as np

from marl_sa.core.geo import compass_to_math_rad
from marl_sa.core.metrics import PairGeometry, as_xy
from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM, Intruder, Ownship
from marl_sa.core.units import R_NMAC_M, R_PZ_M


def _two_rows(first: int, second: int) -> slice:
    """Rows first then second (distinct) of an array as a basic slice: a view a ufunc can write to."""
    step = second - first
    stop = second + (1 if step > 0 else -1)
    return slice(first, stop if stop >= 0 else None, step)


# _pair_features computes (sin, v_tangential) in one ufunc call and (cos, v_radial) in another, each written to
# its two columns wherever the spec puts them.
_SIN_TANGENTIAL = _two_rows(Intruder.SIN_BEARING, Intruder.V_TANGENTIAL_MPS)
_COS_RADIAL = _two_rows(Intruder.COS_BEARING, Intruder.V_RADIAL_MPS)
# The columns ownship_columns and _pair_features write: a column the spec adds without its computation here would
# be left as np.empty found it, so it is refused at import.
_COMPUTED: tuple[set[IntEnum], ...] = ({Ownship.CAS_MPS, Ownship.SPEED_DEVIATION_MPS},
             {Intruder.D_NMAC_M, Intruder.D_PZ_M, Intruder.LOS, Intruder.SIN_BEARING, Intruder.V_TANGENTIAL_MPS,
              Intruder.COS_BEARING, Intruder.V_RADIAL_MPS})
_GROUPS: tuple[type[IntEnum], ...] = (Ownship, Intruder)
for _computed, _group in zip(_COMPUTED, _GROUPS, strict=True):
    if _computed != set(_group):
        raise RuntimeError(f"features computes the {_group.__name__} columns {sorted(c.name for c in _computed)}, "
                           f"not obs_spec's {[c.name for c in _group]}: add the new ones' computation here")


class IntruderBatch(NamedTuple):
    """Padded features of the intruders near each ownship (see `observe_within`)."""

    ownship: np.ndarray  # (N, OWNSHIP_DIM) float32: the ownship columns, m/s
    intruders: np.ndarray  # (N, K, INTRUDER_DIM) float32: the intruder columns, zeros where padded
    mask: np.ndarray  # (N, K) bool: True where a real intruder sits
    # A field named like tuple.index, which mypy refuses in a NamedTuple; nothing calls tuple.index on these.
    index: np.ndarray  # type: ignore[assignment]  # (N, K) int64: the intruder's row j in the inputs, -1 where padded


def _as_per_aircraft(a, name: str, n: int) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64).reshape(-1)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {np.shape(a)}")
    return arr


def _validated(pos_m, vel_mps, heading_deg, cas_mps, desired_cas_mps):
    pos = as_xy(pos_m, "pos_m")
    n = pos.shape[0]
    vel = as_xy(vel_mps, "vel_mps")
    if vel.shape != pos.shape:
        raise ValueError(f"vel_mps must have shape {pos.shape}, got {vel.shape}")
    heading = _as_per_aircraft(heading_deg, "heading_deg", n)
    cas = _as_per_aircraft(cas_mps, "cas_mps", n)
    desired = _as_per_aircraft(desired_cas_mps, "desired_cas_mps", n)
    return pos, vel, heading, cas, desired


def _ownship_features(cas: np.ndarray, desired: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    return ownship_columns(cas, cas - desired, dtype)


def ownship_columns(cas_mps: np.ndarray, deviation_mps: np.ndarray, dtype: type = np.float32) -> np.ndarray:
    """The ownship columns (N, OWNSHIP_DIM) [cas, cas - desired] from cas_mps and deviation_mps = cas - desired
    (N,), m/s (a caller that has the deviation already: the episode tracker)."""
    # The deviation keeps its sign: the paper's network sees only |cas - desired| (the policy folds it,
    # `PolicyConfig.signed_speed_deviation`), but with the absolute value alone a policy at 95 kt 15 kt off
    # cannot tell a desired 80 kt from 110 kt, so the observation carries the information and the
    # network's config decides what it uses.
    own: np.ndarray = np.empty((cas_mps.shape[0], OWNSHIP_DIM), dtype=dtype)
    own[:, Ownship.CAS_MPS] = cas_mps
    own[:, Ownship.SPEED_DEVIATION_MPS] = deviation_mps
    return own


def _pair_features(
    rel: np.ndarray,
    d_m: np.ndarray,
    cos_sin_phi: np.ndarray,
    r_pz_m: float,
    r_nmac_m: float,
    dtype: type = np.float64,
) -> np.ndarray:
    """Intruder columns, shape (INTRUDER_DIM, ...), from rel (4, ...) = [dx_m, dy_m, dvx_mps, dvy_mps], the east/north
    offsets and velocity differences of j relative to i, their horizontal distance d_m (...) =
    sqrt(dx * dx + dy * dy), and cos_sin_phi (2, ...), the cos/sin of the ownship's heading as a math angle.

    Computed in float64 and rounded to `dtype` on the way out."""
    # sqrt of the squares rather than hypot: only correctly rounded ufuncs here, so a pair gives the same
    # bits whichever batch shape it is computed in (observe and observe_within must agree).
    if not d_m.size or d_m.min() > 0.0:  # (2, ...): the radial unit vector (ex, ey)
        e = rel[:2] / d_m
    else:
        apart = d_m > 0.0
        # Coincident aircraft have no bearing; taking the ownship's heading as the radial axis keeps every
        # column finite and puts the intruder dead ahead.
        e = np.where(apart, rel[:2] / np.where(apart, d_m, 1.0), cos_sin_phi)

    # Feature-major: each column is one contiguous write. At a few aircraft the calls, not the flops, cost,
    # so every product of the radial unit vector (ex, ey) with (sin phi, cos phi, dvx, dvy) is one call, and
    # the four projections are two: one of sums, one of differences, on strided rows of the products.
    cols: np.ndarray = np.empty((INTRUDER_DIM,) + d_m.shape, dtype=dtype)
    np.subtract(d_m, r_nmac_m, out=cols[Intruder.D_NMAC_M])
    np.subtract(d_m, r_pz_m, out=cols[Intruder.D_PZ_M])
    np.less_equal(d_m, r_pz_m, out=cols[Intruder.LOS])
    q = np.concatenate((cos_sin_phi[::-1], rel[2:]))  # (4, ...): sin phi, cos phi, dvx, dvy
    prod = (e[:, None] * q[None]).reshape((8,) + d_m.shape)  # row 4 i + k: e_i q_k
    # The radial unit vector in the ownship's frame (x ahead, y to the left) is (cos theta, sin theta), no
    # arctan2 and no discontinuity; the tangential axis is (-ey, ex):
    #   sin theta = ey cos - ex sin  (rows 5 - 0)     v_tangential = ex dvy - ey dvx  (rows 3 - 6)
    #   cos theta = ex cos + ey sin  (rows 1 + 4)     v_radial     = ex dvx + ey dvy  (rows 2 + 7)
    np.subtract(prod[5:2:-2], prod[0:7:6], out=cols[_SIN_TANGENTIAL])
    np.add(prod[1:3], prod[4:8:3], out=cols[_COS_RADIAL])
    return cols


def _cos_sin_heading(heading_deg: np.ndarray) -> np.ndarray:
    """(2, N): cos and sin of the headings as math angles."""
    phi_rad = compass_to_math_rad(heading_deg)
    out = np.empty((2,) + phi_rad.shape)
    np.cos(phi_rad, out=out[0])
    np.sin(phi_rad, out=out[1])
    return out


def _features_of_pairs(
    pos: np.ndarray,
    vel: np.ndarray,
    heading_deg: np.ndarray,
    own: np.ndarray,
    other: np.ndarray,
    r_pz_m: float,
    r_nmac_m: float,
    dtype: type = np.float64,
) -> np.ndarray:
    """Intruder columns (INTRUDER_DIM, ...) of the pairs (own, other), index arrays that broadcast together."""
    # Gathering 1-D columns is several times faster than gathering rows of the (N, 2) arrays.
    state = np.concatenate((pos, vel), axis=1).T  # (4, N): x, y, vx, vy
    rel = state[:, other] - state[:, own]
    sq = rel[:2] * rel[:2]
    cos_sin = _cos_sin_heading(heading_deg)[:, np.broadcast_to(own, rel.shape[1:])]  # per pair, like rel
    return _pair_features(rel, np.sqrt(sq[0] + sq[1]), cos_sin, r_pz_m, r_nmac_m, dtype)


def observe(
    pos_m,
    vel_mps,
    heading_deg,
    cas_mps,
    desired_cas_mps,
    r_pz_m: float = R_PZ_M,
    r_nmac_m: float = R_NMAC_M,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's features of every aircraft against every other one.

    pos_m (N, 2) m and vel_mps (N, 2) m/s as (east, north); heading_deg (N,) compass deg (0 = north,
    clockwise); cas_mps, desired_cas_mps (N,) m/s; r_pz_m, r_nmac_m in m.

    Returns (ownship, intruders), float64: ownship (N, OWNSHIP_DIM) = [cas, cas - desired] in m/s; intruders
    (N, N-1, INTRUDER_DIM), for ownship i the other aircraft j in ascending index order, with the module's
    columns [d - r_nmac (m), d - r_pz (m), sin(theta), cos(theta), los (0/1), v_radial (m/s), v_tangential (m/s)].
    Finite for every finite input (coordinates below 1e150 m), coincident (d = 0) and hovering aircraft
    included.
    """
    pos, vel, heading, cas, desired = _validated(pos_m, vel_mps, heading_deg, cas_mps, desired_cas_mps)
    n = pos.shape[0]
    own = np.arange(n)[:, None]  # (N, 1)
    slot = np.arange(max(n - 1, 0))[None, :]  # (1, N-1)
    other = slot + (slot >= own)  # (N, N-1): j in ascending order, skipping i
    cols = _features_of_pairs(pos, vel, heading, own, other, r_pz_m, r_nmac_m)  # (INTRUDER_DIM, N, N-1)
    return _ownship_features(cas, desired), np.ascontiguousarray(np.moveaxis(cols, 0, -1))


def _nearest_first(candidates: np.ndarray, d2_m2: np.ndarray, max_intruders: int) -> np.ndarray:
    """Keep, per row, the max_intruders candidates with the smallest d2 (ties: lower index first)."""
    keep = candidates.copy()
    over = np.flatnonzero(candidates.sum(axis=1) > max_intruders)
    if over.size == 0:
        return keep
    if max_intruders == 0:
        keep[over] = False
        return keep
    cand = candidates[over]
    d2 = np.where(cand, d2_m2[over], np.inf)
    # np.partition is O(N) per row; a full sort of an 875 x 875 matrix would take most of the budget.
    kth = np.partition(d2, max_intruders - 1, axis=1)[:, max_intruders - 1 : max_intruders]
    nearer = cand & (d2 < kth)
    tied = cand & (d2 == kth)
    room = max_intruders - nearer.sum(axis=1, keepdims=True)
    keep[over] = nearer | (tied & (np.cumsum(tied, axis=1) <= room))
    return keep


@functools.lru_cache(maxsize=128)
def _all_pairs(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(flat index, row, column) of every off-diagonal entry of an (n, n) matrix, row-major; read-only."""
    flat = np.flatnonzero(~np.eye(n, dtype=bool))
    rows = flat // n
    out = (flat, rows, flat - rows * n)
    for a in out:
        a.flags.writeable = False
    return out


@dataclass(frozen=True)
class Screen:
    """Which intruders an ownship observes, and the zone radii its distance columns are measured from.

    An intruder j counts for ownship i when their horizontal distance is at most max_range_m and, with
    max_vertical_m, their altitude difference is at most max_vertical_m; with max_intruders, only the nearest
    max_intruders of those (horizontally; ties to the lower index) are kept. r_pz_m and r_nmac_m are the
    protected zone and NMAC radii of the d - r_pz and d - r_nmac columns. The episode's is its rules'
    (`marl_sa.core.engine.EpisodeRules.screen`)."""

    max_range_m: float
    r_pz_m: float = R_PZ_M
    r_nmac_m: float = R_NMAC_M
    max_vertical_m: float | None = None  # None: any altitude difference
    max_intruders: int | None = None  # None: every intruder within the limits

    def __post_init__(self) -> None:
        if self.max_intruders is not None and self.max_intruders < 0:
            raise ValueError(f"max_intruders must be >= 0, got {self.max_intruders}")


def observe_within(
    pos_m,
    vel_mps,
    heading_deg,
    cas_mps,
    desired_cas_mps,
    screen: Screen,
    alt_m=None,
    *,
    pairs: PairGeometry | None = None,
) -> IntruderBatch:
    """The paper's features against the intruders that ``screen`` lets through only, as a padded batch for
    large traffic.

    Inputs as `observe`, plus alt_m (N,) m, needed when the screen has a max_vertical_m. pairs:
    `metrics.pairwise(pos_m, vel_mps, ...)` of the same arrays, to reuse its distances, or None.

    Returns IntruderBatch(ownship (N, OWNSHIP_DIM) float32, intruders (N, K, INTRUDER_DIM) float32, mask (N, K) bool,
    index (N, K) int64) with K the largest intruder count over the ownships (0 when none). Each row holds
    its real intruders first, in ascending index order, then padding (zeros, mask False, index -1).
    Values equal `observe`'s (with the screen's radii) for the same pair, cast to float32.
    """
    pos, vel, heading, cas, desired = _validated(pos_m, vel_mps, heading_deg, cas_mps, desired_cas_mps)
    n = pos.shape[0]
    if screen.max_vertical_m is not None and alt_m is None:
        raise ValueError("max_vertical_m needs alt_m")
    if pairs is not None and (pairs.n != n or pairs.dv2_m2ps2 is None):
        raise ValueError(f"pairs must be metrics.pairwise of these {n} positions and velocities")

    if pairs is not None:
        return observe_pairs(pairs, heading, _ownship_features(cas, desired, np.float32), screen, alt_m)
    # The screen is the only O(N^2) work, so it runs on squared distances (no square root) and in place
    # (fewer N x N temporaries): the budget is 875 aircraft well under 50 ms.
    d2_m2 = np.subtract.outer(pos[:, 0], pos[:, 0])
    np.multiply(d2_m2, d2_m2, out=d2_m2)
    dy_m = np.subtract.outer(pos[:, 1], pos[:, 1])
    np.multiply(dy_m, dy_m, out=dy_m)
    d2_m2 += dy_m
    candidates, pair_flat, rows, cols = _screen(d2_m2, n, screen, alt_m, None)
    # The screened pairs' intruder columns, (INTRUDER_DIM, M).
    values = _features_of_pairs(pos, vel, heading, rows, cols, screen.r_pz_m, screen.r_nmac_m, np.float32)
    return _padded(_ownship_features(cas, desired, np.float32), values, candidates, pair_flat, rows, cols, n)


def observe_pairs(
    pairs: PairGeometry,
    heading_deg: np.ndarray,
    ownship: np.ndarray,
    screen: Screen,
    alt_m=None,
) -> IntruderBatch:
    """`observe_within` for a caller that holds the snapshot's geometry (`metrics.pairwise`, with
    velocities), the headings (N,) as float64 compass deg and the ownship columns (N, OWNSHIP_DIM) float32 (the
    episode tracker, which computes cas - desired once for reward, metrics and features). The same values,
    without re-checking the inputs."""
    n = pairs.n
    candidates, pair_flat, rows, cols = _screen(pairs.d2_m2, n, screen, alt_m, pairs)
    # The pairs' own entries: the same subtractions and square root, so the same bits.
    rel = pairs.rel.reshape(pairs.rel.shape[0], -1).take(pair_flat, axis=1)
    cos_sin = _cos_sin_heading(heading_deg).take(rows, axis=1)
    values = _pair_features(rel, pairs.d_m.reshape(-1).take(pair_flat), cos_sin, screen.r_pz_m, screen.r_nmac_m,
                            np.float32)
    return _padded(ownship, values, candidates, pair_flat, rows, cols, n)


def _screen(d2_m2, n, screen: Screen, alt_m, pairs):
    """(candidates (N, N) bool or None for all pairs, flat index, row, column) of the pairs ``screen`` lets
    through; with a grouped ``pairs`` (`metrics.pairwise_groups`), candidates are (N, C) and the column is the
    intruder's row."""
    max_vertical_m, max_intruders = screen.max_vertical_m, screen.max_intruders
    range2_m2 = screen.max_range_m * screen.max_range_m
    grouped = pairs is not None and pairs.cols is not None
    if (n > 1 and not grouped and max_vertical_m is None and (max_intruders is None or max_intruders >= n - 1)
            and d2_m2.max() <= range2_m2):
        # Everyone sees everyone (a sector's traffic): the pairs are the same every second.
        pair_flat, rows, cols = _all_pairs(n)
        return None, pair_flat, rows, cols
    candidates = d2_m2 <= range2_m2
    candidates.reshape(-1)[pairs.self_flat if grouped else slice(None, None, n + 1)] = False
    if max_vertical_m is not None:
        alt = _as_per_aircraft(alt_m, "alt_m", n)
        dz_m = pairs.vertical_m(alt) if pairs is not None else np.abs(alt[None, :] - alt[:, None])
        candidates &= dz_m <= max_vertical_m
    if max_intruders is not None:
        candidates = _nearest_first(candidates, d2_m2, max_intruders)
    # Row-major order puts each row's intruders in ascending j (a group's columns are in row order too); flat
    # indices are faster than 2-D ones.
    pair_flat = candidates.ravel().nonzero()[0]
    width = candidates.shape[1]
    rows = pair_flat // max(width, 1)
    cols = pairs.cols.reshape(-1).take(pair_flat) if grouped else pair_flat - rows * width
    return candidates, pair_flat, rows, cols


def _padded(ownship, values, candidates, pair_flat, rows, cols, n) -> IntruderBatch:
    """The pairs' columns values (INTRUDER_DIM, M) as each row's intruders, padded to the largest count."""
    if n and pair_flat.size == n * (n - 1):  # every other aircraft in range: no padding
        k = n - 1
        intruders = np.ascontiguousarray(values.T)
        return IntruderBatch(ownship, intruders.reshape(n, k, INTRUDER_DIM), np.ones((n, k), dtype=bool),
                             cols.reshape(n, k).copy())
    counts = candidates.sum(axis=1)
    k = int(counts.max()) if n else 0
    slots = np.arange(rows.size) - np.repeat(np.cumsum(counts) - counts, counts)
    flat = rows * k + slots  # scattering through flat indices beats 2-D fancy indexing
    intruders = np.zeros((n * k, INTRUDER_DIM), dtype=np.float32)
    intruders[flat] = values.T
    mask = np.zeros(n * k, dtype=bool)
    mask[flat] = True
    index = np.full(n * k, -1, dtype=np.int64)
    index[flat] = cols
    return IntruderBatch(ownship, intruders.reshape(n, k, INTRUDER_DIM), mask.reshape(n, k),
                         index.reshape(n, k))
