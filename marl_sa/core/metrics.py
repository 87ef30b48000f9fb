"""The paper's evaluation metrics: NMACs, time in loss of separation, speed adherence, by density.

The episode engine (`marl_sa.core.engine`) feeds `EpisodeSums` one second of every sky at a time, for the
RL environment, the BlueSky plugin and the fast backend alike, and `reward` takes its LoS and NMAC masks from
`separation_masks` here, so each event and each sum has one definition. `EpisodeMetrics` is the same sums
for one sky of callsigns.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from marl_sa.core.units import H_NMAC_M, H_PZ_M, KT_TO_MPS, R_NMAC_M, R_PZ_M

ADHERENCE_TOL_MPS = 10.0 * KT_TO_MPS  # |cas - desired| within 10 kt counts as adhering to the desired speed
# Policies hold exactly 10 kt off their desired CAS (two 5 kt advisory steps), so a bare `<=` on the boundary is
# decided by rounding: 1e-15 m/s of float noise, and up to 6e-5 m/s where one speed came through BlueSky's
# rounded knot (0.514444 m/s, 4.4e-7 m/s per kt below 1852/3600) and the other through ours. The margin is
# well above both and still 0.002 kt, far below the 5 kt step: a deviation within it of the boundary is on it.
ADHERENCE_MARGIN_MPS = 1e-3
HOVER_CAS_MPS = 5.0 * KT_TO_MPS  # below 5 kt CAS an aircraft counts as hovering (one advisory step from 0)

# Causes of removal that every row reports, 0 when none happened, so tables of runs line up.
# "stopped_in_los": case (c)'s early termination (EpisodeRules.remove_stopped_in_los).
STANDARD_REMOVAL_CAUSES = ("destination", "eta", "nmac", "stopped_in_los")


def as_xy(a, name: str) -> np.ndarray:
    """``a`` as float64 (N, 2) east/north, or a ValueError naming ``name``; shared input check."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2) as (east, north), got {arr.shape}")
    return arr


def horizontal_distance_m(pos_m) -> np.ndarray:
    """Horizontal distances (N, N) in m between positions pos_m (N, 2) in m as (east, north)."""
    pos = as_xy(pos_m, "pos_m")
    # The features' expression for the distance, sqrt(dx * dx + dy * dy), so a LoS here is a LoS flag
    # there; in place, because the plugin runs this on every pair of up to ~900 aircraft every second.
    d_m = np.subtract.outer(pos[:, 0], pos[:, 0])
    np.multiply(d_m, d_m, out=d_m)
    dy_m = np.subtract.outer(pos[:, 1], pos[:, 1])
    np.multiply(dy_m, dy_m, out=dy_m)
    d_m += dy_m
    return np.sqrt(d_m, out=d_m)


def _vertical_distance_m(alt_m, n: int) -> np.ndarray:
    alt = np.asarray(alt_m, dtype=np.float64).reshape(-1)
    if alt.shape != (n,):
        raise ValueError(f"alt_m must have shape ({n},), got {np.shape(alt_m)}")
    return np.abs(np.subtract.outer(alt, alt))


def vertically_within(alt_m, h_m: float, n: int) -> np.ndarray:
    """(N, N) bool: |alt_i - alt_j| < h_m, alt_m (N,) and h_m in m; all True when alt_m is None."""
    if alt_m is None:
        return np.ones((n, n), dtype=bool)
    return _vertical_distance_m(alt_m, n) < h_m


def _masks(
    d_m: np.ndarray, dz_m: np.ndarray | None, r_pz_m: float, r_nmac_m: float, h_pz_m: float, h_nmac_m: float,
    self_flat: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The rule of `separation_masks` from horizontal (N, N) and vertical (N, N, or None) distances in m;
    with self_flat, (N, C) of a grouped geometry whose entries self_flat (flat indices) pair a row with itself."""
    los = d_m <= r_pz_m
    nmac = d_m <= r_nmac_m
    if dz_m is not None:
        los &= dz_m < h_pz_m
        nmac &= dz_m < h_nmac_m
    # The self entries: the square form's diagonal by a strided view (cheaper than np.fill_diagonal or .flat for
    # a few aircraft), a grouped form's by their flat indices.
    where = slice(None, None, los.shape[0] + 1) if self_flat is None else self_flat
    los.reshape(-1)[where] = False
    nmac.reshape(-1)[where] = False
    return los, nmac


def separation_masks(
    pos_m,
    alt_m=None,
    r_pz_m: float = R_PZ_M,
    r_nmac_m: float = R_NMAC_M,
    h_pz_m: float = H_PZ_M,
    h_nmac_m: float = H_NMAC_M,
    *,
    pairs: PairGeometry | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Which pairs are in loss of separation and in NMAC: (los (N, N) bool, nmac (N, N) bool).

    pos_m (N, 2) in m as (east, north); alt_m (N,) in m, or None for aircraft at one altitude; radii and
    half-heights in m. LoS: horizontal distance d <= r_pz_m (the paper's "within 5 NM") and vertical
    distance |dz| < h_pz_m; NMAC: d <= r_nmac_m and |dz| < h_nmac_m. Horizontally the boundary is inside,
    vertically it is outside (as BlueSky's `|dalt| < hpz`), so aircraft exactly h_pz_m apart in altitude
    are separated. Both masks are symmetric with a False diagonal.

    With ``pairs`` (`pairwise` of the same pos_m and alt_m) the distances are taken from it and the masks
    are computed once per set of radii: the arrays returned are then shared and read-only.
    """
    if pairs is not None:
        return pairs.separation_masks(r_pz_m, r_nmac_m, h_pz_m, h_nmac_m, alt_m)
    d_m = horizontal_distance_m(pos_m)
    # the rule of `vertically_within`, computed once for both masks
    dz_m = None if alt_m is None else _vertical_distance_m(alt_m, d_m.shape[0])
    return _masks(d_m, dz_m, r_pz_m, r_nmac_m, h_pz_m, h_nmac_m)


@functools.lru_cache(maxsize=64)
def _no_pairs(shape: tuple[int, int]) -> np.ndarray:
    """All False, read-only, of the geometry's shape: the masks of a second without any pair in LoS."""
    return _read_only(np.zeros(shape, dtype=bool))


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class PairGeometry:
    """The pairwise geometry of one snapshot, computed once and shared by metrics, reward and features.

    Entry [i, j] describes aircraft j relative to aircraft i. At a few aircraft the cost of the pairwise
    work is numpy's per-call overhead, not arithmetic, so each quantity is computed here once per second
    instead of once per consumer; the arrays are read-only because every consumer sees the same ones.
    Build it with `pairwise`.

    `pairwise_groups` builds the grouped form, for many independent skies in one call (the fast training
    backend's environments): the arrays are (N, C), entry [i, s] describes the s-th aircraft of i's group
    relative to i, and ``cols`` (N, C) names that aircraft's row (-1 where i's group has fewer than C). The
    entries that pair i with itself are zero, as the diagonal of the square form; the padding entries lie
    `PAD_DISTANCE_M` away, motionless relative to i, so no consumer's rule (LoS, NMAC, conflict, feature
    range) ever selects one. Every consumer reduces over the last axis and reads ``cols`` to name a partner.
    """

    __slots__ = ("n", "rel", "d2_m2", "d_m", "dv2_m2ps2", "dz_m", "_masks", "cols", "self_flat", "_group_inputs")

    def __init__(self, rel: np.ndarray, dz_m: np.ndarray | None) -> None:
        self.n = rel.shape[1]
        # None in the square form; see pairwise_groups
        self.cols: np.ndarray | None = None
        self.self_flat: np.ndarray | None = None
        self._group_inputs: tuple[np.ndarray, np.ndarray | None, np.ndarray] | None = None
        # (4, N, N) as [dx_m, dy_m, dvx_mps, dvy_mps], or (2, N, N) without velocities: state_j - state_i
        rel.flags.writeable = False
        self.rel = rel
        sq = rel * rel
        # dx * dx + dy * dy, the expression of every consumer, so that a LoS is the same bit everywhere
        self.d2_m2 = d2 = np.add(sq[0], sq[1])
        self.d_m = d = np.sqrt(d2)
        d2.flags.writeable = d.flags.writeable = False
        self.dv2_m2ps2 = _read_only(np.add(sq[2], sq[3])) if rel.shape[0] == 4 else None
        self.dz_m = None if dz_m is None else _read_only(dz_m)  # |alt_i - alt_j| in m
        self._masks: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def vertical_m(self, alt_m) -> np.ndarray | None:
        """|alt_i - alt_j| (N, N) in m; None when alt_m is None (one altitude). Computed from alt_m (N,) m
        the first time when `pairwise` was not given altitudes."""
        if alt_m is None:
            return None
        if self.dz_m is None:
            if self.cols is None:
                self.dz_m = _read_only(_vertical_distance_m(alt_m, self.n))
            else:
                self.dz_m = _read_only(_grouped_vertical_m(np.asarray(alt_m, dtype=np.float64).reshape(-1), self.cols))
        return self.dz_m

    def partners(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(i, j) rows of the pairs set in ``mask`` (N, N) or (N, C) of this geometry, each unordered pair
        once with i < j, in row-major order."""
        return _partners(mask, self.cols)

    def separation_masks(self, r_pz_m: float, r_nmac_m: float, h_pz_m: float, h_nmac_m: float,
                         alt_m=None) -> tuple[np.ndarray, np.ndarray]:
        """`separation_masks` of this geometry (vertical rule only when alt_m is given), computed once."""
        key = (r_pz_m, r_nmac_m, h_pz_m, h_nmac_m, alt_m is not None)
        masks = self._masks.get(key)
        if masks is None:
            if r_nmac_m <= r_pz_m and np.count_nonzero(self.d_m <= r_pz_m) == self.n:
                # Only the diagonal is within r_pz_m horizontally: no pair is in LoS or NMAC (most seconds of a
                # sector), and both masks are the shared all-False one.
                masks = (_no_pairs(self.d_m.shape),) * 2
            else:
                los, nmac = _masks(self.d_m, self.vertical_m(alt_m), r_pz_m, r_nmac_m, h_pz_m, h_nmac_m,
                                   self.self_flat)
                masks = (_read_only(los), _read_only(nmac))
            self._masks[key] = masks
        return masks

    def subset(self, keep) -> PairGeometry:
        """The geometry of the aircraft selected by ``keep`` (bool (N,) or row indices), same values."""
        idx = np.flatnonzero(keep) if np.asarray(keep).dtype == bool else np.asarray(keep, dtype=np.int64)
        if self.cols is not None:  # the same subtractions on the kept aircraft: the same bits
            assert self._group_inputs is not None  # set with cols, by _grouped
            state, alt, group = self._group_inputs
            return _grouped(state[:, idx], None if alt is None else alt[idx], group[idx])
        rows, cols = idx[:, None], idx[None, :]
        sub = PairGeometry.__new__(PairGeometry)
        sub.n = idx.size
        sub.rel = _read_only(self.rel[:, rows, cols])
        sub.d2_m2 = _read_only(self.d2_m2[rows, cols])
        sub.d_m = _read_only(self.d_m[rows, cols])
        sub.dv2_m2ps2 = None if self.dv2_m2ps2 is None else _read_only(self.dv2_m2ps2[rows, cols])
        sub.dz_m = None if self.dz_m is None else _read_only(self.dz_m[rows, cols])
        sub._masks = {}
        sub.cols = sub.self_flat = sub._group_inputs = None
        return sub


def pairwise(pos_m, vel_mps=None, alt_m=None) -> PairGeometry:
    """The pairwise geometry of one snapshot, to pass as ``pairs=`` to metrics, reward and features.

    pos_m (N, 2) m and vel_mps (N, 2) m/s (or None: positions only) as (east, north); alt_m (N,) m, or
    None for aircraft at one altitude. Every consumer given it must be given the same arrays.
    """
    pos = as_xy(pos_m, "pos_m")
    if vel_mps is None:
        state = pos.T  # (2, N)
    else:
        vel = as_xy(vel_mps, "vel_mps")
        if vel.shape != pos.shape:
            raise ValueError(f"vel_mps must have shape {pos.shape}, got {vel.shape}")
        state = np.concatenate((pos.T, vel.T))  # (4, N)
    # One subtraction for all components, each contiguous: rel[c, i, j] = state[c, j] - state[c, i].
    rel = state[:, None, :] - state[:, :, None]
    dz_m = None if alt_m is None else _vertical_distance_m(alt_m, pos.shape[0])
    return PairGeometry(rel, dz_m)


# Where a grouped geometry's padding entries lie: beyond every range of the consumers (LoS, conflict look-ahead,
# feature screens), yet with squares far from overflow.
PAD_DISTANCE_M = 1.0e12


def pairwise_groups(pos_m, vel_mps, alt_m, group) -> PairGeometry:
    """`pairwise` of several independent skies at once: aircraft are paired only within their group.

    group (N,) int, non-decreasing (each sky's aircraft together, e.g. environment-major rows); the other
    inputs as `pairwise` (velocities required). The grouped form of `PairGeometry` (see there): (N, C) with C
    the largest group, each pair's values the bits `pairwise` of its group alone gives. With E groups of n
    aircraft it costs E n^2 pair entries instead of the (E n)^2 of one `pairwise` of them all.
    """
    pos = as_xy(pos_m, "pos_m")
    vel = as_xy(vel_mps, "vel_mps")
    if vel.shape != pos.shape:
        raise ValueError(f"vel_mps must have shape {pos.shape}, got {vel.shape}")
    group = np.asarray(group, dtype=np.int64).reshape(-1)
    if group.shape != (pos.shape[0],) or (group.size > 1 and (np.diff(group) < 0).any()):
        raise ValueError(f"group must be ({pos.shape[0]},) and non-decreasing, got shape {group.shape}")
    alt = None if alt_m is None else np.asarray(alt_m, dtype=np.float64).reshape(-1)
    if alt is not None and alt.shape != group.shape:
        raise ValueError(f"alt_m must have shape {group.shape}, got {np.shape(alt_m)}")
    return _grouped(np.concatenate((pos.T, vel.T)), alt, group)


def _grouped(state: np.ndarray, alt: np.ndarray | None, group: np.ndarray) -> PairGeometry:
    cols, pad, pad_any, self_flat = _group_layout(group)
    # rel[c, i, s] = state[c, cols[i, s]] - state[c, i]: pairwise's subtraction, so pairwise's bits.
    rel = state[:, cols] - state[:, :, None]
    if pad_any:
        rel[:, pad] = _PAD_REL
    geometry = PairGeometry(rel, None if alt is None else _grouped_vertical_m(alt, cols))
    geometry.cols, geometry.self_flat = cols, self_flat
    geometry._group_inputs = (state, alt, group)
    return geometry


def _grouped_vertical_m(alt: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """|alt_i - alt_j| (N, C) of a grouped geometry from alt (N,) m; padding entries (cols -1) read 0 m."""
    return np.abs(np.append(alt, 0.0)[cols] - alt[:, None])


_PAD_REL = np.array([[PAD_DISTANCE_M], [0.0], [0.0], [0.0]])  # dx, dy, dvx, dvy of a padding entry
# The index arrays of recent group layouts: a layout changes only when an aircraft enters or leaves a sky, so
# at a few environments most seconds reuse the last one; 64 of them stay under a few MB at a thousand aircraft.
_LAYOUTS: dict[bytes, tuple] = {}
_MAX_LAYOUTS = 64


def _group_layout(group: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, np.ndarray]:
    """(cols (N, C), padding mask (N, C), any padding, flat indices of the self entries), read-only."""
    key = group.tobytes()
    layout = _LAYOUTS.get(key)
    if layout is not None:
        return layout
    n = group.size
    starts = np.flatnonzero(np.r_[True, group[1:] != group[:-1]]) if n else np.zeros(0, np.int64)
    counts = np.diff(np.r_[starts, n])
    width = int(counts.max()) if n else 0
    first = np.repeat(starts, counts)  # (N,) row of each aircraft's group's first aircraft
    slot = np.arange(width)
    cols = first[:, None] + slot
    pad = slot >= np.repeat(counts, counts)[:, None]
    cols[pad] = -1
    self_flat = np.arange(n) * width + (np.arange(n) - first)
    layout = (_read_only(cols), _read_only(pad), bool(pad.any()), _read_only(self_flat))
    if len(_LAYOUTS) >= _MAX_LAYOUTS:
        _LAYOUTS.clear()
    _LAYOUTS[key] = layout
    return layout


class StepEvents(NamedTuple):
    """The pairs in LoS and in NMAC at one update: sorted lists of (callsign, callsign), each sorted."""

    los_pairs: list[tuple[str, str]]
    nmac_pairs: list[tuple[str, str]]


def _partners(mask: np.ndarray, cols_of: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """`PairGeometry.partners` of a square mask (cols_of None) or a grouped one (its geometry's cols)."""
    flat = mask.ravel().nonzero()[0]  # faster than 2-D nonzero
    if flat.size == 0:  # most seconds
        return flat, flat
    rows = flat // mask.shape[1]
    cols = flat - rows * mask.shape[1] if cols_of is None else cols_of.reshape(-1)[flat]
    first = rows < cols  # each unordered pair once (the mask is symmetric)
    return rows[first], cols[first]


def callsign_pairs(callsigns: Sequence[str], mask: np.ndarray,
                   pairs: PairGeometry | None = None) -> list[tuple[str, str]]:
    """The pairs set in ``mask`` (of ``pairs``' geometry, or square) as a sorted list of sorted callsign pairs."""
    rows, cols = _partners(mask, None if pairs is None else pairs.cols)
    if rows.size == 0:
        return []
    return sorted(tuple(sorted((callsigns[i], callsigns[j]))) for i, j in zip(rows, cols, strict=True))


def adherent(speed_deviation_mps, tol_mps: float = ADHERENCE_TOL_MPS) -> np.ndarray:
    """Per aircraft, whether |cas - desired| (m/s, signed or absolute) is within tol_mps, the boundary
    included: <= tol_mps + ADHERENCE_MARGIN_MPS, so that no rounding decides an aircraft held on it."""
    return np.less_equal(np.abs(speed_deviation_mps), tol_mps + ADHERENCE_MARGIN_MPS)


def adherent_strict(speed_deviation_mps, tol_mps: float = ADHERENCE_TOL_MPS) -> np.ndarray:
    """Per aircraft, whether |cas - desired| (m/s, signed or absolute) is strictly inside tol_mps, the boundary
    excluded: < tol_mps - ADHERENCE_MARGIN_MPS, so that no rounding decides an aircraft held on it."""
    return np.less(np.abs(speed_deviation_mps), tol_mps - ADHERENCE_MARGIN_MPS)


class EpisodeSums:
    """The paper's metrics of ``n_groups`` episodes side by side (independent skies), summed second by second:
    the one definition of the sums and of an episode's table row (`as_row`).

    Aircraft are integer ids, unique within a group's episode (`marl_sa.core.engine`'s slots). Per second,
    `add_second` takes the group of each aircraft (rows group-major) and the `separation_masks` of their
    geometry; `add_aircraft` counts aircraft seen for the first time, `record_removal` a removal.
    """

    def __init__(self, n_groups: int = 1,
                 zones: tuple[float, float, float, float] = (R_PZ_M, R_NMAC_M, H_PZ_M, H_NMAC_M),
                 adherence_tol_mps: float = ADHERENCE_TOL_MPS) -> None:
        self.n_groups = n_groups
        self.zones = zones  # the events' (r_pz_m, r_nmac_m, h_pz_m, h_nmac_m): radii and half-heights, in m
        self.adherence_tol_mps = adherence_tol_mps
        r_pz_m, r_nmac_m, h_pz_m, h_nmac_m = zones
        self._nmac_within_los = r_nmac_m <= r_pz_m and h_nmac_m <= h_pz_m
        # Per group: sums of dt_s (sim time), of dt_s times the pairs in LoS, and of aircraft-seconds: all,
        # adherent, strictly adherent, hovering; the most aircraft in one second; the aircraft seen.
        (self.sim_s, self.los_s, self.aircraft_s, self.adherent_s, self.strict_s,
         self.hover_s) = (np.zeros(n_groups) for _ in range(6))
        self.density = np.zeros(n_groups, dtype=np.int64)
        self.aircraft = np.zeros(n_groups, dtype=np.int64)
        self._nmac_pairs: list[set[tuple[int, int]]] = [set() for _ in range(n_groups)]
        self._removed: list[dict[str, set[int]]] = [self._no_removals() for _ in range(n_groups)]

    @staticmethod
    def _no_removals() -> dict[str, set[int]]:
        return {cause: set() for cause in STANDARD_REMOVAL_CAUSES}

    def reset(self, groups=slice(None)) -> None:
        """The sums of ``groups`` (a slice, indices or one index) back to a new episode's."""
        for a in (self.sim_s, self.los_s, self.aircraft_s, self.adherent_s, self.strict_s, self.hover_s,
                  self.density, self.aircraft):
            a[groups] = 0
        for g in np.arange(self.n_groups)[groups].reshape(-1).tolist():
            self._nmac_pairs[g] = set()
            self._removed[g] = self._no_removals()

    def add_time(self, groups, dt_s: float) -> None:
        """Seconds of ``groups`` without aircraft."""
        self.sim_s[groups] += dt_s

    def add_aircraft(self, group: np.ndarray) -> None:
        """Aircraft seen for the first time in their episode, by group (M,)."""
        self.aircraft += np.bincount(group, minlength=self.n_groups)

    def add_second(self, stepped, group: np.ndarray, ids: np.ndarray, los: np.ndarray, nmac: np.ndarray,
                   cols: np.ndarray | None, speed_deviation_mps: np.ndarray, cas_mps: np.ndarray,
                   dt_s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Add a second lasting dt_s of the groups ``stepped`` (a slice or indices, those without aircraft
        included), whose aircraft are the rows: ``group`` (N,) non-decreasing, ``ids`` (N,), the LoS and NMAC
        masks of their geometry (square (N, N), ``cols`` None, or a grouped one's (N, C) with its ``cols``),
        |cas - desired| and CAS (N,) m/s.

        Returns, per row, the number of aircraft it is in LoS with and whether it is in NMAC with some."""
        g_all = self.n_groups
        self.sim_s[stepped] += dt_s
        n = np.bincount(group, minlength=g_all)[stepped]
        self.aircraft_s[stepped] += dt_s * n
        self.density[stepped] = np.maximum(self.density[stepped], n)
        tol_mps = self.adherence_tol_mps
        self.adherent_s[stepped] += dt_s * np.bincount(group, adherent(speed_deviation_mps, tol_mps),
                                                       minlength=g_all)[stepped]
        self.strict_s[stepped] += dt_s * np.bincount(group, adherent_strict(speed_deviation_mps, tol_mps),
                                                     minlength=g_all)[stepped]
        self.hover_s[stepped] += dt_s * np.bincount(group, np.less(cas_mps, HOVER_CAS_MPS), minlength=g_all)[stepped]
        partners: np.ndarray = los.sum(axis=1)
        any_los = bool(partners.any())
        if any_los:
            self.los_s[stepped] += dt_s * (0.5 * np.bincount(group, partners, minlength=g_all))[stepped]
        # NMAC lies within LoS when its limits do (the defaults): no LoS, then no NMAC to look for.
        in_nmac: np.ndarray
        if any_los or not self._nmac_within_los:
            # numpy's stubs type ndarray.any(axis=...) as a scalar or an array; with an axis it is an array.
            in_nmac = nmac.any(axis=1)  # type: ignore[assignment]
            if in_nmac.any():
                for i, j in zip(*_partners(nmac, cols), strict=True):
                    a, b = int(ids[i]), int(ids[j])
                    self._nmac_pairs[int(group[i])].add((a, b) if a < b else (b, a))
        else:
            in_nmac = np.zeros(group.size, dtype=bool)
        return partners, in_nmac

    def record_removal(self, group: int, aircraft: int, cause: str) -> None:
        """Aircraft ``aircraft`` of ``group`` left the traffic for ``cause`` (once per aircraft and cause)."""
        self._removed[group].setdefault(cause, set()).add(aircraft)

    def as_row(self, group: int = 0) -> dict[str, float | int]:
        """Group ``group``'s metrics so far as one table row.

        nmacs: distinct pairs ever in NMAC; los_time_s: sum of dt_s times the pairs in LoS; speed_adherence:
        share of aircraft-seconds within ADHERENCE_TOL_MPS of the desired CAS, the boundary included (`adherent`;
        NaN without aircraft-seconds); speed_adherence_strict: the same share strictly inside, the boundary
        excluded (`adherent_strict`); density: most aircraft in one second; aircraft: distinct aircraft;
        sim_time_s: sum of dt_s; hover_share: share of aircraft-seconds below HOVER_CAS_MPS (NaN without
        aircraft-seconds); removed_<cause>: aircraft removed for each cause, the standard causes always.
        """
        g = group
        aircraft_s = float(self.aircraft_s[g])

        def share(sums: np.ndarray) -> float:
            return float(sums[g]) / aircraft_s if aircraft_s > 0 else float("nan")

        row: dict[str, float | int] = {
            "nmacs": len(self._nmac_pairs[g]),
            "los_time_s": float(self.los_s[g]),
            "speed_adherence": share(self.adherent_s),
            "speed_adherence_strict": share(self.strict_s),
            "density": int(self.density[g]),
            "aircraft": int(self.aircraft[g]),
            "sim_time_s": float(self.sim_s[g]),
            "hover_share": share(self.hover_s),
        }
        removed = self._removed[g]
        for cause in (*STANDARD_REMOVAL_CAUSES, *sorted(set(removed) - set(STANDARD_REMOVAL_CAUSES))):
            row[f"removed_{cause}"] = len(removed[cause])
        return row


class EpisodeMetrics:
    """`EpisodeSums` of one sky whose aircraft are callsigns (a replayed scenario, a test).

    Call `update` once per snapshot, `record_removal` when an aircraft is deleted, and `as_row` for the table
    row. The episode engine (`marl_sa.core.engine`) keeps its own `EpisodeSums`, by slot.
    """

    def __init__(
        self,
        r_pz_m: float = R_PZ_M,
        r_nmac_m: float = R_NMAC_M,
        h_pz_m: float = H_PZ_M,
        h_nmac_m: float = H_NMAC_M,
        adherence_tol_mps: float = ADHERENCE_TOL_MPS,
    ) -> None:
        self.r_pz_m = r_pz_m
        self.r_nmac_m = r_nmac_m
        self.h_pz_m = h_pz_m
        self.h_nmac_m = h_nmac_m
        self.adherence_tol_mps = adherence_tol_mps
        self._nmac_within_los = r_nmac_m <= r_pz_m and h_nmac_m <= h_pz_m
        self._sums = EpisodeSums(1, (r_pz_m, r_nmac_m, h_pz_m, h_nmac_m), adherence_tol_mps)
        self._ids: dict[str, int] = {}  # callsign -> aircraft id of the sums
        self._seen: set[str] = set()

    def update(
        self,
        callsigns: Sequence[str],
        pos_m,
        alt_m,
        cas_mps,
        desired_cas_mps,
        dt_s: float = 1.0,
        *,
        pairs: PairGeometry | None = None,
    ) -> StepEvents:
        """Add one snapshot lasting dt_s seconds and return the pairs in LoS and in NMAC in it.

        callsigns (N,) unique; pos_m (N, 2) in m as (east, north); alt_m (N,) in m or None (one
        altitude); cas_mps, desired_cas_mps (N,) in m/s; pairs: `pairwise` of the same snapshot, or None.
        """
        callsigns = list(callsigns)
        n = len(callsigns)
        if len(set(callsigns)) != n:
            raise ValueError("callsigns must be unique within one update")
        if dt_s < 0.0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s}")
        pos = as_xy(pos_m, "pos_m")
        cas = np.asarray(cas_mps, dtype=np.float64).reshape(-1)
        desired = np.asarray(desired_cas_mps, dtype=np.float64).reshape(-1)
        if pos.shape[0] != n or cas.shape != (n,) or desired.shape != (n,):
            raise ValueError(f"every per-aircraft array must describe the {n} callsigns")
        if pairs is not None and pairs.n != n:
            raise ValueError(f"pairs describe {pairs.n} aircraft, not the {n} callsigns")

        los, nmac = separation_masks(pos, alt_m, self.r_pz_m, self.r_nmac_m, self.h_pz_m, self.h_nmac_m,
                                     pairs=pairs)
        return self._add(callsigns, los, nmac, np.abs(cas - desired), cas, dt_s, pairs)

    def _add(self, callsigns: Sequence[str], los: np.ndarray, nmac: np.ndarray, speed_deviation_mps: np.ndarray,
             cas_mps: np.ndarray, dt_s: float, pairs: PairGeometry | None = None) -> StepEvents:
        n = len(callsigns)
        ids = np.fromiter((self._id(cs) for cs in callsigns), dtype=np.int64, count=n)
        group = np.zeros(n, dtype=np.int64)
        new = [k for k, cs in enumerate(callsigns) if cs not in self._seen]
        if new:
            self._seen.update(callsigns)
            self._sums.add_aircraft(group[new])
        cols = None if pairs is None else pairs.cols
        self._sums.add_second(slice(None), group, ids, los, nmac, cols, speed_deviation_mps, cas_mps, dt_s)
        los_pairs = callsign_pairs(callsigns, los, pairs)
        nmac_pairs = callsign_pairs(callsigns, nmac, pairs) if los_pairs or not self._nmac_within_los else []
        return StepEvents(los_pairs, nmac_pairs)

    def _id(self, callsign: str) -> int:
        return self._ids.setdefault(callsign, len(self._ids))

    def record_removal(self, callsign: str, cause: str) -> None:
        """Note that `callsign` left the traffic for `cause` (e.g. "destination", "eta", "nmac").

        Counted once per callsign and cause, so reporting both aircraft of an NMAC pair, or one aircraft
        twice, gives the number of aircraft removed.
        """
        self._sums.record_removal(0, self._id(callsign), cause)

    def as_row(self) -> dict[str, float | int]:
        """The metrics so far as one table row (`EpisodeSums.as_row`: nmacs are distinct callsign pairs, aircraft
        distinct callsigns)."""
        return self._sums.as_row(0)
