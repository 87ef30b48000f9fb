"""Per-second state extraction and advisory logic shared by the MARLSA plugin and the RL environment.

Once per simulated second, for every aircraft in a :class:`marl_sa.core.snapshot.Snapshot`:
accumulate the episode metrics, compute the reward (training), decide removals (NMAC, last waypoint
passed, expected arrival + 20 min exceeded, and where switched on case (c)'s early termination of an
aircraft stopped in loss of separation), and compute the paper's features for those that stay.
Advisories map an action (0 decrease, 1 hold, 2 increase) to a CAS target.

It is pure: it reads snapshots and returns decisions; the caller (plugin or environment) applies them
through :mod:`marl_sa.adapter.sim`. Aircraft are keyed by callsign; rows are only valid within one snapshot.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from marl_sa.core import features, metrics
from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM
from marl_sa.core.reward import RewardConfig, reward_of
from marl_sa.core.snapshot import Snapshot
from marl_sa.core.units import KT_TO_MPS, NM_TO_M

DECREASE, HOLD, INCREASE = 0, 1, 2


@dataclass(frozen=True)
class EpisodeRules:
    """What the episode tracker removes, how far it looks, and the advisory step."""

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

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "reward"}
        d["reward"] = {k: getattr(self.reward, k) for k in self.reward.__dataclass_fields__}
        return d


@dataclass
class Tick:
    """What one second of extraction produced.

    ``callsigns`` are the aircraft that stay (rows of ``ownship``/``intruders``/``mask``/``cas_mps``...);
    ``removed`` maps each aircraft to take out now to its cause; ``rewards`` (training only) has a value
    for every aircraft of the snapshot, removed ones included, keyed by callsign.
    """

    time_s: float
    callsigns: tuple[str, ...]
    ownship: np.ndarray  # (N, OWNSHIP_DIM)
    intruders: np.ndarray  # (N, K, INTRUDER_DIM) float32
    mask: np.ndarray  # (N, K) bool, True = real intruder
    cas_mps: np.ndarray  # (N,)
    desired_cas_mps: np.ndarray  # (N,); may be a read-only view of the episode tracker's record: copy to change it
    vmin_mps: np.ndarray  # (N,)
    vmax_mps: np.ndarray  # (N,)
    removed: dict[str, str]
    rewards: dict[str, float] | None
    events: metrics.StepEvents


@dataclass
class _Record:
    desired_cas_mps: float
    deadline_s: float | None = None  # expected arrival + buffer; None while unknown (no route yet)
    lnav_seen: bool = False


@dataclass
class _Rows:
    """The records of one snapshot's rows, as arrays (see EpisodeTracker._records_of)."""

    callsigns: tuple[str, ...]
    records: list[_Record]
    desired_cas_mps: np.ndarray  # (N,), read-only: ticks hand out views of it
    deadline_s: np.ndarray  # (N,), inf while unknown
    first_deadline_s: float  # the smallest of them (NaN ignored): no ETA removal before it
    lnav_seen: np.ndarray  # (N,) bool; the records' own flags are behind until the cache is dropped


class EpisodeTracker:
    """Keeps each aircraft's desired speed and arrival deadline, and the episode metrics."""

    def __init__(self, cfg: EpisodeRules | None = None):
        self.cfg = cfg or EpisodeRules()
        self.reset()
        m, r = self.metrics, self.cfg.reward
        self._h_min_m = min(m.h_pz_m, m.h_nmac_m, r.h_pz_m, r.h_nmac_m)
        self._same_zones = (m.r_pz_m, m.h_pz_m) == (r.r_pz_m, r.h_pz_m)

    def reset(self) -> None:
        self._records: dict[str, _Record] = {}
        self._rows: _Rows | None = None
        self.metrics = metrics.EpisodeMetrics()

    # --- aircraft bookkeeping -------------------------------------------------------------------------
    def register(self, callsign: str, desired_cas_mps: float, deadline_s: float | None = None) -> None:
        """Declare an aircraft's desired CAS (and, when known, its arrival deadline in sim seconds)."""
        self._drop_rows()
        self._records[callsign] = _Record(float(desired_cas_mps), deadline_s)

    def set_desired(self, callsign: str, desired_cas_mps: float) -> None:
        if callsign not in self._records:
            raise KeyError(f"unknown aircraft {callsign!r}")
        self._drop_rows()
        self._records[callsign].desired_cas_mps = float(desired_cas_mps)

    def desired(self, callsign: str) -> float:
        return self._records[callsign].desired_cas_mps

    def known(self, callsign: str) -> bool:
        return callsign in self._records

    def forget(self, callsign: str) -> None:
        self._drop_rows()
        self._records.pop(callsign, None)

    def _drop_rows(self) -> None:
        """Before a record changes: write the cached rows' LNAV history back and drop the cache."""
        rows, self._rows = self._rows, None
        if rows is not None:
            for rec, seen in zip(rows.records, rows.lnav_seen.tolist(), strict=True):
                rec.lnav_seen = seen

    def _records_of(self, snap: Snapshot, route_remaining_m) -> _Rows:
        """The records of the snapshot's rows as arrays; reused while the callsigns and records stay the same
        (most seconds), so that the per-aircraft loop runs only when the traffic changes."""
        rows = self._rows
        if rows is not None and rows.callsigns == snap.callsigns:
            np.logical_or(rows.lnav_seen, snap.lnav, out=rows.lnav_seen)
            return rows
        self._drop_rows()
        n = snap.n
        desired = np.empty(n)
        deadline = np.empty(n)
        records = []
        complete = True
        for k, cs in enumerate(snap.callsigns):
            rec = self._records.get(cs)
            if rec is None:
                rec = self._records[cs] = _Record(float(snap.cas_mps[k]))
            if rec.deadline_s is None:
                rec.deadline_s = self._deadline(snap, k, rec, route_remaining_m)
                complete = complete and rec.deadline_s is not None
            records.append(rec)
            desired[k] = rec.desired_cas_mps
            deadline[k] = math.inf if rec.deadline_s is None else rec.deadline_s
        seen = np.logical_or(np.fromiter((rec.lnav_seen for rec in records), dtype=bool, count=n), snap.lnav)
        desired.flags.writeable = False  # shared by every tick built from these rows
        first = float(np.fmin.reduce(deadline)) if n else math.inf
        rows = _Rows(snap.callsigns, records, desired, deadline, first, seen)
        if complete:  # a deadline still unknown is asked for again next second
            self._rows = rows
        else:
            for rec, s in zip(records, seen.tolist(), strict=True):
                rec.lnav_seen = s
        return rows

    # --- the per-second work --------------------------------------------------------------------------
    def update(
        self,
        snap: Snapshot,
        *,
        with_reward: bool = False,
        with_features: bool = True,
        route_remaining_m: Callable[[str], float] | None = None,
        dt_s: float = 1.0,
    ) -> Tick:
        """Extract one second: metrics, reward, removals and features, in that order.

        ``route_remaining_m(callsign)`` gives the route length left for aircraft first seen without a
        deadline (the plugin's case: any .scn file); the deadline is then now + length / desired TAS +
        the buffer. Aircraft never registered get their current CAS as desired speed (the CAS they were
        created with, since the episode tracker sees every aircraft in its first second).
        """
        cfg = self.cfg
        n = snap.n
        rows = self._records_of(snap, route_remaining_m)
        desired, deadline = rows.desired_cas_mps, rows.deadline_s  # read-only: the cached rows' own arrays

        # Aircraft closer in altitude than every vertical limit (one flight level: all of our airspaces) are
        # vertically within each other's zones; no altitudes says the same and spares the (N, N) vertical work.
        alt_m: np.ndarray | None = snap.alt_m
        if not n or float(snap.alt_m.max() - snap.alt_m.min()) < self._h_min_m:
            alt_m = None
        # The pairwise geometry and the speed deviation once for metrics, reward and features.
        pairs = metrics.pairwise(snap.pos_m, snap.vel_mps, alt_m)
        deviation = snap.cas_mps - desired
        abs_deviation = np.abs(deviation)
        events = self.metrics.add_second(snap.callsigns, pairs, alt_m, abs_deviation, snap.cas_mps, dt_s)

        rewards = None
        if with_reward:
            rcfg = cfg.reward
            los, nmac = pairs.separation_masks(rcfg.r_pz_m, rcfg.r_nmac_m, rcfg.h_pz_m, rcfg.h_nmac_m, alt_m)
            # The metrics' zones are the reward's (the defaults): their LoS pairs tell whether any pair is in LoS.
            any_los = bool(events.los_pairs) if self._same_zones else None
            terms = reward_of(pairs, abs_deviation, snap.vmax_mps - rcfg.v_min_mps, rcfg, alt_m, los, nmac, any_los)
            rewards = dict(zip(snap.callsigns, terms.reward.tolist(), strict=True))

        removed: dict[str, str] = {}
        if cfg.remove_nmac:
            for a, b in events.nmac_pairs:
                removed[a] = removed[b] = "nmac"
        if cfg.remove_destination and not snap.lnav.all():
            # BlueSky switches LNAV off when the last waypoint is passed.
            arrived = (~snap.lnav) & (snap.n_wp > 0) & (snap.active_wp >= snap.n_wp - 1) & rows.lnav_seen
            for k in np.flatnonzero(arrived):
                cs = snap.callsigns[k]
                if route_remaining_m is None or route_remaining_m(cs) <= cfg.arrival_radius_m:
                    removed.setdefault(cs, "destination")
        if cfg.remove_eta and snap.time_s > rows.first_deadline_s:
            for k in np.flatnonzero(snap.time_s > deadline):
                removed.setdefault(snap.callsigns[k], "eta")
        if cfg.remove_stopped_in_los and events.los_pairs:
            in_los = {cs for pair in events.los_pairs for cs in pair}
            for k in np.flatnonzero(snap.cas_mps <= cfg.step_mps):
                if snap.callsigns[k] in in_los:
                    removed.setdefault(snap.callsigns[k], "stopped_in_los")
        if removed:
            self._drop_rows()
        for cs, cause in removed.items():
            self.metrics.record_removal(cs, cause)
            self._records.pop(cs, None)

        keep: np.ndarray | slice
        if removed:
            keep = np.fromiter((cs not in removed for cs in snap.callsigns), dtype=bool, count=n)
            callsigns = tuple(cs for cs, k in zip(snap.callsigns, keep, strict=True) if k)
            pairs = pairs.subset(keep)
        else:  # most seconds: everyone stays, no row selection
            keep, callsigns = slice(None), snap.callsigns
        if with_features:
            own, intr, mask, _ = features.observe_pairs(
                pairs, snap.heading_deg[keep], features.ownship_columns(snap.cas_mps[keep], deviation[keep]),
                cfg.max_range_m, cfg.reward.r_pz_m, cfg.reward.r_nmac_m, alt_m=snap.alt_m[keep],
                max_vertical_m=cfg.max_vertical_m,
            )
        else:  # metrics only (no advisories): skip the pairwise features
            m = len(callsigns)
            own, intr = np.zeros((m, OWNSHIP_DIM)), np.zeros((m, 0, INTRUDER_DIM), np.float32)
            mask = np.zeros((m, 0), bool)
        return Tick(
            time_s=snap.time_s,
            callsigns=callsigns,
            ownship=own,
            intruders=intr,
            mask=mask,
            cas_mps=snap.cas_mps[keep],
            desired_cas_mps=desired[keep],
            vmin_mps=snap.vmin_mps[keep],
            vmax_mps=snap.vmax_mps[keep],
            removed=removed,
            rewards=rewards,
            events=events,
        )

    def _deadline(self, snap: Snapshot, k: int, rec: _Record, route_remaining_m) -> float | None:
        if route_remaining_m is None:
            return math.inf  # no way to measure a route: only NMAC and the episode limit remove it
        if snap.n_wp[k] == 0:
            return None  # no route yet (a scenario may give it one later): no expected arrival so far
        length_m = route_remaining_m(snap.callsigns[k])
        # CAS -> TAS at this altitude by the ratio the aircraft flies now (no second atmosphere model).
        ratio = snap.tas_mps[k] / snap.cas_mps[k] if snap.cas_mps[k] > 1.0 else 1.0
        speed_mps = max(rec.desired_cas_mps * ratio, 1.0)
        return snap.time_s + length_m / speed_mps + self.cfg.eta_buffer_s

    # --- advisories -----------------------------------------------------------------------------------
    def cas_targets(self, tick: Tick, actions: np.ndarray) -> np.ndarray:
        """CAS target (m/s) per row of ``tick``: current CAS -5/0/+5 kt, within [max(0, vmin), vmax]."""
        actions = np.asarray(actions)
        if actions.shape != (len(tick.callsigns),):
            raise ValueError(f"expected {len(tick.callsigns)} actions, got shape {actions.shape}")
        if actions.size and (actions.min() < 0 or actions.max() > 2):
            raise ValueError("actions must be 0 (decrease), 1 (hold) or 2 (increase)")
        target = tick.cas_mps + (actions - HOLD) * self.cfg.step_mps
        # minimum(maximum()) is np.clip without its dispatch, which costs more than the arithmetic here
        return np.minimum(np.maximum(target, np.maximum(tick.vmin_mps, 0.0)), tick.vmax_mps)

    def summary(self) -> dict:
        """The episode metrics so far (one row: nmacs, los_time_s, speed_adherence, density, ...)."""
        return self.metrics.as_row()
