"""The paper's per-aircraft reward (Section "Reward Function"), a pure function of one snapshot.

    NMAC with any intruder:      -nmac_penalty
    else in conflict (tLoS <= L): -alpha_conflict * clip((L - min tLoS) / L, 0, 1)
                                  - alpha_los * clip((r_pz - min d) / (r_pz - r_nmac), 0, 1)
    else:                         +alpha_v * clip(1 - |cas - desired| / (v_max - v_min), 0, 1)

The LoS and NMAC masks come from `marl_sa.core.metrics.separation_masks`, so training rewards and evaluation
metrics count the same events.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from marl_sa.core.metrics import PairGeometry, as_xy, pairwise, separation_masks
from marl_sa.core.units import H_NMAC_M, H_PZ_M, R_NMAC_M, R_PZ_M


@dataclass(frozen=True)
class RewardConfig:
    """Reward hyperparameters; SI units.

    The paper gives only the NMAC penalty (100) and v_min = 0 (hovering VTOL aircraft). alpha_v = 1 is
    implied by its returns: about 83 at gamma = 0.99 means about 0.83 per step, reachable only with a
    speed term of scale 1. L and the other alphas it does not give: 120 s is our choice of look-ahead, the
    one this project also gives BlueSky's own conflict detection (DTLOOK, `sim.SimSettings.lookahead_s`),
    and alpha_conflict = alpha_los = 1 keep each penalty term in [0, 1] like the speed term. The
    separation minima are the paper's (units.py).
    """

    lookahead_s: float = 120.0  # L: conflict look-ahead horizon
    alpha_v: float = 1.0  # weight of the proximity-to-desired-speed reward
    alpha_conflict: float = 1.0  # weight of the time-to-intrusion penalty
    alpha_los: float = 1.0  # weight of the distance-to-NMAC penalty
    nmac_penalty: float = 100.0  # the reward in NMAC is -nmac_penalty
    r_pz_m: float = R_PZ_M
    r_nmac_m: float = R_NMAC_M
    h_pz_m: float = H_PZ_M
    h_nmac_m: float = H_NMAC_M
    v_min_mps: float = 0.0  # lower end of the CAS range, for normalising the speed deviation

    def __post_init__(self) -> None:
        if not self.lookahead_s > 0.0:
            raise ValueError(f"lookahead_s must be > 0, got {self.lookahead_s}")
        if not self.r_pz_m > self.r_nmac_m >= 0.0:
            raise ValueError(f"need r_pz_m > r_nmac_m >= 0, got {self.r_pz_m}, {self.r_nmac_m}")


DEFAULT_REWARD_CONFIG = RewardConfig()

# Pairs moving relative to each other slower than this never enter: at 1e-9 m/s a metre takes 30 years,
# and below about 1e-150 m/s the squares in the entry time underflow and would give wrong (if finite) times.
MIN_RELATIVE_SPEED_MPS = 1e-9


class RewardOutput(NamedTuple):
    """Per-aircraft reward and the events that decided it, all of shape (N,)."""

    reward: np.ndarray  # float64
    in_conflict: np.ndarray  # bool: min tLoS <= lookahead (LoS included), whatever the NMAC state
    in_los: np.ndarray  # bool: in LoS with some intruder
    in_nmac: np.ndarray  # bool: in NMAC with some intruder
    min_tlos_s: np.ndarray  # float64: smallest time to LoS over the intruders, s (inf: none ahead)


def _entry_time_s(pairs: PairGeometry, r_pz_m: float, dz_m: np.ndarray | None, h_pz_m: float,
                  row_min: bool = False) -> np.ndarray:
    """(N, N) s: when each pair horizontally outside r_pz_m and vertically within h_pz_m enters the circle,
    inf for the others (the pairs already inside included); with row_min, only each row's minimum (N,)."""
    rel, d2_m2, a = pairs.rel, pairs.d2_m2, pairs.dv2_m2ps2  # |p + v t|^2 = r^2  <=>  a t^2 + 2 b t + c = 0
    assert a is not None  # the reward's geometry has velocities
    prod = rel[:2] * rel[2:]
    b = np.add(prod[0], prod[1])
    c = d2_m2 - r_pz_m * r_pz_m
    disc = np.multiply(b, b)
    disc -= np.multiply(a, c, out=prod[0])
    # From outside, a pair enters when closing (b < 0) on a path that reaches the circle (disc >= 0).
    # The smaller root as c / (-b + sqrt(disc)) avoids cancellation and division by a tiny a; its
    # denominator is at least -b > 0 wherever it is used. c can be a rounding below 0 on the boundary,
    # hence the floor at 0.
    enters = b < 0.0
    enters &= disc >= 0.0
    if row_min and not enters.any():  # nobody closing in on a path to the circle: most seconds of a quiet sector
        return _inf_row(pairs.n)
    enters &= pairs.d_m > r_pz_m
    enters &= a > MIN_RELATIVE_SPEED_MPS**2
    if dz_m is not None:
        enters &= dz_m < h_pz_m
    denom = np.sqrt(np.maximum(disc, 0.0, out=disc), out=disc)
    denom -= b  # sqrt(disc) - b is -b + sqrt(disc) to the bit
    t_s = np.full(c.shape, np.inf)
    np.divide(c, denom, out=t_s, where=enters)
    np.maximum(t_s, 0.0, out=t_s, where=enters)
    return t_s.min(axis=1, initial=np.inf) if row_min else t_s


def _inf_row(n: int) -> np.ndarray:
    out = np.empty(n)
    out.fill(np.inf)  # np.full's own overhead is twice this at a few aircraft
    return out


def time_to_los_s(pos_m, vel_mps, r_pz_m: float, alt_m=None, h_pz_m: float = H_PZ_M, *,
                  pairs: PairGeometry | None = None) -> np.ndarray:
    """Time (N, N) in s until each pair first comes within r_pz_m horizontally, flying straight on ((N, C)
    for a grouped ``pairs``, `metrics.pairwise_groups`).

    pos_m (N, 2) m and vel_mps (N, 2) m/s as (east, north); alt_m (N,) m or None (one altitude); pairs:
    `metrics.pairwise` of the same arrays, or None. The relative motion p + v t (of j relative to i) is
    extrapolated at constant velocity and altitude; the entry is the smallest t >= 0 with |p + v t| <=
    r_pz_m. 0 for pairs already in LoS (the rule of `separation_masks`); inf where the pair never enters:
    diverging, parallel, passing wide, moving relative to each other slower than MIN_RELATIVE_SPEED_MPS, or
    vertically separated by h_pz_m or more. The diagonal is inf. Symmetric.
    """
    pairs = _geometry(pos_m, vel_mps, alt_m, pairs)
    dz_m = pairs.vertical_m(alt_m)
    t_s = _entry_time_s(pairs, r_pz_m, dz_m, h_pz_m)
    inside = pairs.d_m <= r_pz_m
    if dz_m is not None:
        inside &= dz_m < h_pz_m
    t_s[inside] = 0.0
    t_s.reshape(-1)[slice(None, None, pairs.n + 1) if pairs.self_flat is None else pairs.self_flat] = np.inf
    return t_s


def _geometry(pos_m, vel_mps, alt_m, pairs: PairGeometry | None) -> PairGeometry:
    if pairs is None:
        return pairwise(pos_m, vel_mps, alt_m)
    if pairs.dv2_m2ps2 is None:
        raise ValueError("pairs must be built with velocities: metrics.pairwise(pos_m, vel_mps, ...)")
    n = as_xy(pos_m, "pos_m").shape[0]
    if pairs.n != n:
        raise ValueError(f"pairs describe {pairs.n} aircraft, pos_m {n}")
    return pairs


def reward(
    pos_m,
    vel_mps,
    cas_mps,
    desired_cas_mps,
    v_max_mps,
    cfg: RewardConfig = DEFAULT_REWARD_CONFIG,
    alt_m=None,
    *,
    pairs: PairGeometry | None = None,
) -> RewardOutput:
    """The paper's reward for every aircraft of one snapshot.

    pos_m (N, 2) m and vel_mps (N, 2) m/s as (east, north); cas_mps, desired_cas_mps (N,) m/s; v_max_mps
    scalar or (N,) m/s; alt_m (N,) m or None (one altitude); pairs: `metrics.pairwise` of the same arrays,
    or None. See the module docstring for the cases.
    """
    pairs = _geometry(pos_m, vel_mps, alt_m, pairs)
    n = pairs.n
    cas = np.asarray(cas_mps, dtype=np.float64).reshape(-1)
    desired = np.asarray(desired_cas_mps, dtype=np.float64).reshape(-1)
    if cas.shape != (n,) or desired.shape != (n,):
        raise ValueError(f"cas_mps and desired_cas_mps must have shape ({n},)")
    v_max = np.asarray(v_max_mps, dtype=np.float64)
    if v_max.shape not in ((), (n,)):
        v_max = np.broadcast_to(v_max, (n,))

    los, nmac = separation_masks(pos_m, alt_m, cfg.r_pz_m, cfg.r_nmac_m, cfg.h_pz_m, cfg.h_nmac_m, pairs=pairs)
    return reward_of(pairs, np.abs(cas - desired), v_max - cfg.v_min_mps, cfg, alt_m, los, nmac)


def reward_of(pairs: PairGeometry, speed_deviation_mps: np.ndarray, span_mps, cfg: RewardConfig, alt_m,
              los: np.ndarray, nmac: np.ndarray, any_los: bool | None = None) -> RewardOutput:
    """`reward` from what a caller already holds for the snapshot (the episode tracker, which shares it with the
    metrics): its geometry ``pairs``, |cas - desired| (N,) m/s, v_max - v_min (scalar or (N,)) m/s, alt_m
    as given to ``pairs`` (or None), the `separation_masks` of cfg's radii and, when known, whether any pair
    is in LoS. Inputs are not checked again."""
    n = pairs.n
    if any_los is None:
        any_los = bool(los.any())
    in_los = los.any(axis=1) if any_los else np.zeros(n, dtype=bool)
    # Nobody in LoS (most seconds) is nobody in NMAC too where the NMAC zone lies within the LoS zone.
    any_nmac = any_los or cfg.h_nmac_m > cfg.h_pz_m
    in_nmac = nmac.any(axis=1) if any_nmac else np.zeros(n, dtype=bool)
    # A pair in LoS is at 0 s from it; the others at their entry time, if any.
    min_tlos_s = _entry_time_s(pairs, cfg.r_pz_m, pairs.vertical_m(alt_m), cfg.h_pz_m, row_min=True)
    if any_los:
        np.minimum(min_tlos_s, 0.0, out=min_tlos_s, where=in_los)
    in_conflict = min_tlos_s <= cfg.lookahead_s

    speed_reward = _speed_proximity(speed_deviation_mps, span_mps)
    if cfg.alpha_v != 1.0:
        speed_reward *= cfg.alpha_v
    # Most seconds nobody is in conflict: the conflict terms (and their numpy calls) are skipped then.
    if in_conflict.any():
        # Only intruders in LoS can make the distance penalty nonzero (it is 0 from r_pz_m on); one far
        # above or below is no reason for it.
        min_d_m = pairs.d_m.min(axis=1, where=los, initial=np.inf)
        # With no intruder ahead the minima are inf; the clips take those to 0 without a warning. Each clip
        # as minimum(maximum()), which np.clip is: its dispatch costs more than the arithmetic here.
        t_hat = np.minimum(np.maximum((cfg.lookahead_s - min_tlos_s) / cfg.lookahead_s, 0.0), 1.0)
        d_hat = np.minimum(np.maximum((cfg.r_pz_m - min_d_m) / (cfg.r_pz_m - cfg.r_nmac_m), 0.0), 1.0)
        conflict_reward = -cfg.alpha_conflict * t_hat - cfg.alpha_los * d_hat
        speed_reward = np.where(in_conflict, conflict_reward, speed_reward)
    out = np.where(in_nmac, -cfg.nmac_penalty, speed_reward) if any_nmac and in_nmac.any() else speed_reward
    # numpy's stubs type ndarray.any(axis=...) as a scalar or an array; with an axis it is an array.
    return RewardOutput(out, in_conflict, in_los, in_nmac, min_tlos_s)  # type: ignore[arg-type]


def _speed_proximity(deviation_mps: np.ndarray, span_mps: np.ndarray) -> np.ndarray:
    """1 - deviation / span clipped to [0, 1]; with no span (v_max = v_min), 1 only at zero deviation."""
    has_span = span_mps > 0.0
    # Capping the deviation at the span first keeps the ratio in [0, 1] without overflow for tiny spans.
    if has_span.all():  # the usual case, in fewer calls
        return 1.0 - np.minimum(deviation_mps, span_mps) / span_mps
    ratio = np.divide(
        np.minimum(deviation_mps, span_mps),
        span_mps,
        out=(deviation_mps > 0.0).astype(np.float64),
        where=has_span,
    )
    return 1.0 - ratio
