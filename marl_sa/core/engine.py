"""The episode engine: what happens in an episode each second beyond flight, for many skies at once.

Aircraft enter a sky unless another is at their spawn point (`clear_to_spawn`), each has a desired CAS and an
expected arrival (`eta_deadline_s`), each leaves for one cause (`REMOVAL_CAUSES`, in precedence) or at the
episode's time limit (`episode_limit_s`), and the episode's metrics are summed (`metrics.EpisodeSums`). The
engine decides all of that, once, over *groups*: independent skies side by side, each with its own clock,
aircraft and sums. The BlueSky environment and the MARLSA plugin drive one group through
`marl_sa.core.episode.EpisodeTracker`, which keys aircraft by callsign; the fast backend
(`marl_sa.envs.fastsim`) drives one group per environment.

Aircraft live in *slots*, indices into the engine's per-aircraft records that the caller chooses (the fast
backend: environment k's s-th aircraft of the episode is slot k * S + s; the tracker: one slot per callsign
of the episode). A slot names one aircraft for a whole episode: the sums count NMAC pairs, aircraft and
removals by slot. Per second the caller hands `EpisodeEngine.second` its rows (`Sky`) and their pairwise
geometry, and gets back each row's removal cause, its separation events and, in training, its reward.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from marl_sa.core import airspace, features, metrics
from marl_sa.core.reward import RewardConfig, reward_of
from marl_sa.core.units import KT_TO_MPS, NM_TO_M

DECREASE, HOLD, INCREASE = 0, 1, 2

# Why an aircraft leaves, in precedence: one that meets several rules in a second leaves for the first.
# A row's cause code is 1 + its index here (0: it stays).
REMOVAL_CAUSES = ("nmac", "destination", "eta", "stopped_in_los")
_NMAC, _DESTINATION, _ETA, _STOPPED_IN_LOS = range(1, len(REMOVAL_CAUSES) + 1)

# A new aircraft is not put within this distance of one already there (an aircraft hovering at the entry):
# the plans' own spacing keeps nominal traffic at least this far apart, so only stopped traffic delays a spawn.
SPAWN_CLEARANCE_M = airspace.C_SPAWN_CLEARANCE_M
SPAWN_EPS_S = 1e-9  # a flight is due once its spawn time is at most this past the clock
# Without a set limit an episode is truncated this long after its plan's expected end (plus the ETA buffer).
LIMIT_MARGIN_S = 3600.0
# BlueSky's autopilot reads a selected speed strictly inside (0.1, casmach_thr) as a Mach number
# (`vcasormach2tas`); casmach_thr is 2 m/s unless its settings change it.
MACH_BAND = (0.1, 2.0)


@dataclass(frozen=True)
class EpisodeRules:
    """What the episode engine removes, how far the features look, and the advisory step."""

    step_mps: float = 5.0 * KT_TO_MPS  # the paper's -5 / 0 / +5 kt advisories
    eta_buffer_s: float = 20.0 * 60.0  # the paper's battery buffer beyond the expected arrival time
    # Intruders beyond this are not tokenised: the diameter of the paper's 30 NM sector sees everything in
    # it, and a scene of hundreds of aircraft over a country stays cheap.
    max_range_m: float = 60.0 * NM_TO_M
    max_vertical_m: float | None = None  # also drop intruders this far above/below (None: keep all)
    # LNAV off on the last leg counts as arrival only this close to the last waypoint (when the caller can
    # measure it): an aircraft vectored off its route by a HDG command has not arrived.
    arrival_radius_m: float = 2.0 * NM_TO_M
    remove_nmac: bool = True
    remove_destination: bool = True
    remove_eta: bool = True
    # Case (c)'s rule (paper, "Unseen Sector Structure Configurations"): "we allow the early termination of
    # an aircraft's trajectory if it is in a loss-of-separation and can decelerate to a stop", read as: in
    # LoS with some intruder and at most one advisory step (5 kt) from a stop, i.e. the next decrease stops
    # it. Its own removal cause, "stopped_in_los"; off except in case (c).
    remove_stopped_in_los: bool = False
    reward: RewardConfig = field(default_factory=RewardConfig)

    # Built on first use and kept: the rules are frozen, and a change of rules is a new object.
    @functools.cached_property
    def screen(self) -> features.Screen:
        """The features' screen under these rules: max_range_m, max_vertical_m, and the reward's zone radii."""
        return features.Screen(self.max_range_m, self.reward.r_pz_m, self.reward.r_nmac_m, self.max_vertical_m)

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "reward"}
        d["reward"] = {k: getattr(self.reward, k) for k in self.reward.__dataclass_fields__}
        return d


# --- the rules that need no per-aircraft record ----------------------------------------------------------
def episode_limit_s(plan: airspace.EpisodePlan, max_episode_s: float | None, eta_buffer_s: float) -> float:
    """An episode's time limit (s of sim time): ``max_episode_s``, or the plan's expected duration + the ETA
    buffer + LIMIT_MARGIN_S."""
    if max_episode_s is not None:
        return max_episode_s
    return airspace.expected_duration_s(plan) + eta_buffer_s + LIMIT_MARGIN_S


def clear_to_spawn(spawn_points_m: np.ndarray, occupied_m: np.ndarray) -> np.ndarray:
    """Which of the due flights spawn now, (F,) bool: their spawn points (F, 2) east/north m in plan order, the
    aircraft in the sky (M, 2). Each spawns unless an aircraft in the sky, or a flight spawned before it now, is
    within SPAWN_CLEARANCE_M of its point; the others wait (a later flight may go first)."""
    go = np.zeros(len(spawn_points_m), dtype=bool)
    for f, spawn_m in enumerate(spawn_points_m):
        d_m = np.hypot(occupied_m[:, 0] - spawn_m[0], occupied_m[:, 1] - spawn_m[1])
        if d_m.size and d_m.min() < SPAWN_CLEARANCE_M:
            continue
        occupied_m = np.vstack([occupied_m, spawn_m[None, :]])
        go[f] = True
    return go


def outside_mach_band(cas_mps: np.ndarray, top_mps: float = MACH_BAND[1]) -> np.ndarray:
    """CAS targets (m/s) moved out of the band BlueSky reads as Mach, (MACH_BAND[0], top_mps): each to the nearer
    of hover (0) and the band's top, at most top_mps / 2 off (1 m/s, 2 kt, against 5 kt advisory steps). A copy
    where anything moved; a hovering rotorcraft advised to 0.5 m/s would otherwise be sent to Mach 0.5."""
    band = (cas_mps > MACH_BAND[0]) & (cas_mps < top_mps)
    if band.any():
        cas_mps = cas_mps.copy()
        cas_mps[band] = np.where(cas_mps[band] < 0.5 * top_mps, 0.0, top_mps)
    return cas_mps


def eta_deadline_s(time_s, route_m, desired_cas_mps, cas_mps, tas_mps, eta_buffer_s: float):
    """The removal deadline of aircraft first seen at ``time_s`` with ``route_m`` (m) of route left: the route
    flown at the desired CAS, turned into TAS by the ratio the aircraft flies at now (no second atmosphere
    model; 1 below 1 m/s of CAS), at least 1 m/s, plus the buffer. Arrays broadcast."""
    ratio = np.where(cas_mps > 1.0, tas_mps / np.where(cas_mps > 1.0, cas_mps, 1.0), 1.0)
    return time_s + route_m / np.maximum(desired_cas_mps * ratio, 1.0) + eta_buffer_s


# --- one second of the skies -----------------------------------------------------------------------------
class Sky(NamedTuple):
    """The aircraft of the skies at one second, one row each, every group's rows together (group-major)."""

    slots: np.ndarray  # (N,) int64: the engine slot of each row
    group: np.ndarray  # (N,) int64, non-decreasing
    time_s: np.ndarray | float  # (G,) each group's clock, or one clock for every row
    cas_mps: np.ndarray  # (N,)
    tas_mps: np.ndarray  # (N,)
    vmax_mps: np.ndarray | float  # (N,) or one for all: the reward's top speed
    lnav: np.ndarray  # (N,) bool; LNAV off past the last waypoint is the arrival
    # (N,) the route's waypoint count and active waypoint, where LNAV may go off elsewhere (BlueSky's stack) and
    # a route may come later (a .scn file); None where every aircraft has a route and LNAV goes off only past
    # its last waypoint.
    n_wp: np.ndarray | None = None
    active_wp: np.ndarray | None = None

    def clock_s(self, rows=slice(None)):
        """The sim time of ``rows``: one clock for all, or each row's group's."""
        return self.time_s if np.ndim(self.time_s) == 0 else np.asarray(self.time_s)[self.group[rows]]


class Second(NamedTuple):
    """What one second decided for the rows of a `Sky`."""

    cause: np.ndarray  # (N,) int8: 0 stays, else 1 + the index in REMOVAL_CAUSES
    gone: np.ndarray  # (M,) the rows with a cause, ascending
    los: np.ndarray  # the metrics' LoS mask of the geometry's pairs (its shape), read-only
    nmac: np.ndarray  # the metrics' NMAC mask, likewise
    any_los: bool  # some pair is in LoS
    in_nmac: np.ndarray  # (N,) bool: in NMAC with some aircraft
    desired_cas_mps: np.ndarray  # (N,) the record of each row, as the second read it
    deviation_mps: np.ndarray  # (N,) CAS - desired CAS
    reward: np.ndarray | None  # (N,) with_reward only


class EpisodeEngine:
    """The records (desired CAS, deadline, LNAV seen on) of ``n_slots`` aircraft and the metric sums of
    ``n_groups`` skies; `second` runs the rules of one second for the rows of a `Sky`.

    ``rules`` may be replaced between seconds (the plugin's commands do): each second reads the current ones.
    """

    def __init__(self, rules: EpisodeRules | None = None, n_groups: int = 1, n_slots: int = 0):
        self.rules = rules or EpisodeRules()
        self.n_groups = n_groups
        self.metrics = metrics.EpisodeSums(n_groups)
        self.desired_cas_mps = np.full(n_slots, np.nan)
        self.deadline_s = np.full(n_slots, np.nan)  # NaN: not known yet (asked again next second); inf: none
        self.known = np.zeros(n_slots, dtype=bool)  # the slot holds a record (desired CAS, deadline once known)
        self.lnav_seen = np.zeros(n_slots, dtype=bool)
        self.counted = np.zeros(n_slots, dtype=bool)  # in its group's aircraft count of this episode
        # Recorded, counted, its deadline decided and LNAV seen on: nothing for `_records` to do (most seconds).
        self._ready = np.zeros(n_slots, dtype=bool)
        self._empty = np.zeros(0, dtype=np.int64)

    @property
    def n_slots(self) -> int:
        return self.known.size

    def grow(self, n_slots: int) -> None:
        """Room for at least ``n_slots`` slots (the new ones empty)."""
        extra = n_slots - self.n_slots
        if extra <= 0:
            return
        extra = max(extra, self.n_slots)  # doubling: a growing sky costs a copy now and then, not each aircraft
        self.desired_cas_mps = np.append(self.desired_cas_mps, np.full(extra, np.nan))
        self.deadline_s = np.append(self.deadline_s, np.full(extra, np.nan))
        self.known = np.append(self.known, np.zeros(extra, dtype=bool))
        self.lnav_seen = np.append(self.lnav_seen, np.zeros(extra, dtype=bool))
        self.counted = np.append(self.counted, np.zeros(extra, dtype=bool))
        self._ready = np.append(self._ready, np.zeros(extra, dtype=bool))

    # --- records ------------------------------------------------------------------------------------------
    def record(self, slots, desired_cas_mps, deadline_s=np.nan) -> None:
        """A fresh record for ``slots``: the desired CAS (m/s) and, when known, the deadline (sim s; NaN: from
        the route when first seen with one). LNAV has not been seen on yet."""
        self._ready[slots] = False
        self.desired_cas_mps[slots] = desired_cas_mps
        self.deadline_s[slots] = deadline_s
        self.known[slots] = True
        self.lnav_seen[slots] = False

    def set_desired(self, slots, desired_cas_mps) -> None:
        """A new desired CAS (m/s) for recorded slots; the deadline stays."""
        self.desired_cas_mps[slots] = desired_cas_mps

    def forget(self, slots) -> None:
        """Drop the records of ``slots`` (seen again, an aircraft starts a new one); the episode's counts stay."""
        self._ready[slots] = False
        self.known[slots] = False
        self.desired_cas_mps[slots] = np.nan
        self.deadline_s[slots] = np.nan
        self.lnav_seen[slots] = False

    def new_episode(self, groups=slice(None), slots=slice(None)) -> None:
        """Start the episodes of ``groups`` over: their sums at zero, the records and counts of ``slots`` (the
        groups' aircraft) gone."""
        self.forget(slots)
        self.counted[slots] = False
        self.metrics.reset(groups)

    # --- the rules of one second --------------------------------------------------------------------------
    def cas_targets(self, cas_mps, actions, vmin_mps, vmax_mps) -> np.ndarray:
        """CAS targets (m/s) of advisories ``actions`` (DECREASE, HOLD, INCREASE): CAS now -1/0/+1 advisory step,
        within [max(0, vmin), vmax]."""
        target = cas_mps + (actions - HOLD) * self.rules.step_mps
        # minimum(maximum()) is np.clip without its dispatch, which costs more than the arithmetic here
        return np.minimum(np.maximum(target, np.maximum(vmin_mps, 0.0)), vmax_mps)

    def empty_seconds(self, groups, seconds: float) -> None:
        """Seconds of the groups' episodes without aircraft: sim time, nothing else."""
        self.metrics.add_time(groups, seconds)

    def second(
        self,
        sky: Sky,
        pairs: metrics.PairGeometry | None,
        alt_m: np.ndarray | None,
        *,
        stepped=slice(None),
        route_m: Callable[[np.ndarray], np.ndarray] | None = None,
        to_end_m: Callable[[np.ndarray], np.ndarray] | None = None,
        with_reward: bool = False,
        dt_s: float = 1.0,
    ) -> Second:
        """One second of the groups ``stepped`` (a slice or group indices; those without rows included), whose
        aircraft are the rows of ``sky``: records, metrics, reward, removals, in that order.

        ``pairs`` is the rows' geometry (`metrics.pairwise`, one group, or `metrics.pairwise_groups`; None
        without rows) and ``alt_m`` the altitudes given to it (None: one flight level). An aircraft without a
        record gets one, its CAS now as desired CAS; one without a deadline and with a route gets it from
        ``route_m(rows)``, the route left (m) of those rows (None: nothing measures a route, no deadline).
        LNAV off past the last waypoint is an arrival once LNAV was seen on, and where ``to_end_m(rows)`` (m
        to the last waypoint) measures it, only within ``rules.arrival_radius_m``. Removed rows leave their
        records and are counted in the sums by cause.
        """
        rules = self.rules
        sums = self.metrics
        slots, group = sky.slots, sky.group
        n = slots.size
        if not n:
            sums.add_time(stepped, dt_s)
            empty = self._empty
            return Second(empty.astype(np.int8), empty, np.zeros((0, 0), bool), np.zeros((0, 0), bool), False,
                          np.zeros(0, bool), np.zeros(0), np.zeros(0), np.zeros(0) if with_reward else None)
        if not self._ready[slots].all():
            self._records(sky, route_m)
        desired = self.desired_cas_mps[slots]

        assert pairs is not None, "a sky with aircraft needs their geometry"
        deviation = sky.cas_mps - desired
        abs_deviation = np.abs(deviation)
        los, nmac = pairs.separation_masks(*sums.zones, alt_m)
        partners, in_nmac = sums.add_second(stepped, group, slots, los, nmac, pairs.cols, abs_deviation,
                                            sky.cas_mps, dt_s)
        any_los = bool(partners.any())

        reward = None
        if with_reward:
            rc = rules.reward
            r_los, r_nmac = pairs.separation_masks(rc.r_pz_m, rc.r_nmac_m, rc.h_pz_m, rc.h_nmac_m, alt_m)
            # The metrics' zones are the reward's (the defaults): their LoS pairs tell whether any pair is in LoS.
            same = (sums.zones[0], sums.zones[2]) == (rc.r_pz_m, rc.h_pz_m)
            reward = reward_of(pairs, abs_deviation, sky.vmax_mps - rc.v_min_mps, rc, alt_m, r_los, r_nmac,
                               any_los if same else None).reward

        cause = np.zeros(n, np.int8)  # written in reverse precedence, so that the first cause wins
        if rules.remove_stopped_in_los and any_los:
            cause[(partners > 0) & (sky.cas_mps <= rules.step_mps)] = _STOPPED_IN_LOS
        if rules.remove_eta:
            cause[sky.clock_s() > self.deadline_s[slots]] = _ETA  # NaN (not known yet) is never passed
        if rules.remove_destination and not sky.lnav.all():
            arrived = ~sky.lnav & self.lnav_seen[slots]
            if sky.n_wp is not None and sky.active_wp is not None:
                arrived &= (sky.n_wp > 0) & (sky.active_wp >= sky.n_wp - 1)
            rows = np.flatnonzero(arrived)
            if rows.size and to_end_m is not None:
                rows = rows[np.asarray(to_end_m(rows)) <= rules.arrival_radius_m]
            cause[rows] = _DESTINATION
        if rules.remove_nmac:
            cause[in_nmac] = _NMAC
        gone = np.flatnonzero(cause)
        if gone.size:
            for r in gone.tolist():
                sums.record_removal(int(group[r]), int(slots[r]), REMOVAL_CAUSES[cause[r] - 1])
            self.forget(slots[gone])
        return Second(cause, gone, los, nmac, any_los, in_nmac, desired, deviation, reward)

    def _records(self, sky: Sky, route_m) -> None:
        """Records for the rows first seen, the aircraft count, the deadlines that can now be known, LNAV seen on."""
        slots = sky.slots
        known = self.known[slots]
        if not known.all():
            new = ~known
            self.record(slots[new], sky.cas_mps[new])
        counted = self.counted[slots]
        if not counted.all():
            first = ~counted
            self.counted[slots[first]] = True
            self.metrics.add_aircraft(sky.group[first])
        unknown = np.isnan(self.deadline_s[slots])
        if sky.n_wp is not None and route_m is not None:
            unknown &= sky.n_wp > 0  # no route yet (a scenario may give it one later): no expected arrival so far
        rows = np.flatnonzero(unknown)
        if rows.size:
            if route_m is None:
                deadline = np.inf  # no way to measure a route: only NMAC and the episode limit remove it
            else:
                deadline = eta_deadline_s(sky.clock_s(rows), np.asarray(route_m(rows), dtype=np.float64),
                                          self.desired_cas_mps[slots[rows]], sky.cas_mps[rows], sky.tas_mps[rows],
                                          self.rules.eta_buffer_s)
            self.deadline_s[slots[rows]] = deadline
        lnav_seen = self.lnav_seen[slots] | sky.lnav
        self.lnav_seen[slots] = lnav_seen
        self._ready[slots] = lnav_seen & ~np.isnan(self.deadline_s[slots])
