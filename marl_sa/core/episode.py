"""The per-second episode logic of one sky whose aircraft are callsigns: the MARLSA plugin's and the RL
environment's.

Once per simulated second, for every aircraft in a :class:`marl_sa.core.snapshot.Snapshot`: the episode
engine's second (:mod:`marl_sa.core.engine`: the episode metrics, the reward in training, removals for NMAC,
last waypoint passed, expected arrival + 20 min exceeded and, where switched on, case (c)'s early termination
of an aircraft stopped in loss of separation), then the paper's features for those that stay. Advisories map
an action (0 decrease, 1 hold, 2 increase) to a CAS target.

It is pure: it reads snapshots and returns decisions; the caller (plugin or environment) applies them
through :mod:`marl_sa.adapter.sim`. Aircraft are keyed by callsign (the engine's slots stay inside); rows are
only valid within one snapshot.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from marl_sa.core import features, metrics
from marl_sa.core.engine import DECREASE, HOLD, INCREASE, REMOVAL_CAUSES, EpisodeEngine, EpisodeRules, Sky
from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM
from marl_sa.core.snapshot import Snapshot

__all__ = ["DECREASE", "HOLD", "INCREASE", "EpisodeRules", "EpisodeTracker", "Tick"]


@dataclass
class Tick:
    """What one second of extraction produced.

    ``callsigns`` are the aircraft that stay (rows of ``ownship``/``intruders``/``mask``/``cas_mps``...);
    ``removed`` maps each aircraft to take out now to its cause, in row order; ``rewards`` (training only) has a
    value for every aircraft of the snapshot, removed ones included, keyed by callsign.
    """

    time_s: float
    callsigns: tuple[str, ...]
    ownship: np.ndarray  # (N, OWNSHIP_DIM)
    intruders: np.ndarray  # (N, K, INTRUDER_DIM) float32
    mask: np.ndarray  # (N, K) bool, True = real intruder
    cas_mps: np.ndarray  # (N,)
    desired_cas_mps: np.ndarray  # (N,)
    vmin_mps: np.ndarray  # (N,)
    vmax_mps: np.ndarray  # (N,)
    removed: dict[str, str]
    rewards: dict[str, float] | None
    events: metrics.StepEvents


class EpisodeTracker:
    """The episode engine for one sky, keyed by callsign: each aircraft's desired speed and arrival deadline,
    the episode metrics (``metrics``, an `EpisodeSums` of one group), removals."""

    def __init__(self, cfg: EpisodeRules | None = None):
        self._engine = EpisodeEngine(cfg or EpisodeRules())
        self.reset()

    @property
    def cfg(self) -> EpisodeRules:
        return self._engine.rules

    @cfg.setter
    def cfg(self, rules: EpisodeRules) -> None:
        self._engine.rules = rules  # read from the next second on

    @property
    def metrics(self) -> metrics.EpisodeSums:
        return self._engine.metrics

    def reset(self) -> None:
        self._engine.new_episode()
        # One engine slot per callsign of the episode, kept when its record goes: the sums count by slot.
        self._slot: dict[str, int] = {}
        self._rows_key: tuple[str, ...] | None = None  # the callsigns of the last snapshot, their slots, group
        self._rows_slots = self._rows_group = np.zeros(0, dtype=np.int64)

    # --- aircraft bookkeeping -------------------------------------------------------------------------
    def _slot_of(self, callsign: str) -> int:
        slot = self._slot.get(callsign)
        if slot is None:
            slot = self._slot[callsign] = len(self._slot)
            self._engine.grow(slot + 1)
        return slot

    def register(self, callsign: str, desired_cas_mps: float, deadline_s: float | None = None) -> None:
        """Declare an aircraft's desired CAS (and, when known, its arrival deadline in sim seconds)."""
        self._engine.record(self._slot_of(callsign), float(desired_cas_mps),
                            math.nan if deadline_s is None else float(deadline_s))

    def set_desired(self, callsign: str, desired_cas_mps: float) -> None:
        if not self.known(callsign):
            raise KeyError(f"unknown aircraft {callsign!r}")
        self._engine.set_desired(self._slot[callsign], float(desired_cas_mps))

    def desired(self, callsign: str) -> float:
        if not self.known(callsign):
            raise KeyError(callsign)
        return float(self._engine.desired_cas_mps[self._slot[callsign]])

    def known(self, callsign: str) -> bool:
        slot = self._slot.get(callsign)
        return slot is not None and bool(self._engine.known[slot])

    def forget(self, callsign: str) -> None:
        slot = self._slot.get(callsign)
        if slot is not None:
            self._engine.forget(slot)

    def _rows(self, callsigns: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The engine slots of a snapshot's rows and their group (0), looked up again only when the callsigns
        change (in most seconds they do not)."""
        if callsigns != self._rows_key:
            n = len(callsigns)
            self._rows_slots = np.fromiter((self._slot_of(cs) for cs in callsigns), dtype=np.int64, count=n)
            self._rows_group = np.zeros(n, dtype=np.int64)
            self._rows_key = callsigns
        return self._rows_slots, self._rows_group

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
        the buffer. It also measures how far an aircraft whose LNAV went off on its last leg is from its last
        waypoint. Aircraft never registered get their current CAS as desired speed (the CAS they were
        created with, since the episode tracker sees every aircraft in its first second).
        """
        cfg = self.cfg
        n = snap.n
        slots, group = self._rows(snap.callsigns)

        # Aircraft closer in altitude than every vertical limit (one flight level: all of our airspaces) are
        # vertically within each other's zones; no altitudes says the same and spares the (N, N) vertical work.
        zones, rc = self._engine.metrics.zones, cfg.reward
        alt_m: np.ndarray | None = snap.alt_m
        if not n or float(snap.alt_m.max() - snap.alt_m.min()) < min(zones[2], zones[3], rc.h_pz_m, rc.h_nmac_m):
            alt_m = None
        # The pairwise geometry once for metrics, reward and features.
        pairs = metrics.pairwise(snap.pos_m, snap.vel_mps, alt_m)
        route_m = None
        if route_remaining_m is not None:
            callsigns_now = snap.callsigns

            def route_m(rows: np.ndarray) -> np.ndarray:
                return np.fromiter((route_remaining_m(callsigns_now[r]) for r in rows.tolist()), dtype=np.float64,
                                   count=rows.size)

        sky = Sky(slots, group, snap.time_s, snap.cas_mps, snap.tas_mps, snap.vmax_mps, snap.lnav, snap.n_wp,
                  snap.active_wp)
        second = self._engine.second(sky, pairs, alt_m, route_m=route_m, to_end_m=route_m, with_reward=with_reward,
                                     dt_s=dt_s)
        los_pairs = metrics.callsign_pairs(snap.callsigns, second.los, pairs) if n and second.any_los else []
        nmac_pairs = metrics.callsign_pairs(snap.callsigns, second.nmac, pairs) if second.in_nmac.any() else []
        events = metrics.StepEvents(los_pairs, nmac_pairs)
        rewards = None
        if with_reward:
            assert second.reward is not None
            rewards = dict(zip(snap.callsigns, second.reward.tolist(), strict=True))
        removed = {snap.callsigns[r]: REMOVAL_CAUSES[second.cause[r] - 1] for r in second.gone.tolist()}

        keep: np.ndarray | slice
        if removed:
            stays = second.cause == 0
            callsigns = tuple(cs for cs, k in zip(snap.callsigns, stays, strict=True) if k)
            keep = stays
            pairs = pairs.subset(keep)
        else:  # most seconds: everyone stays, no row selection
            keep, callsigns = slice(None), snap.callsigns
        if with_features:
            own, intr, mask, _ = features.observe_pairs(
                pairs, snap.heading_deg[keep], features.ownship_columns(snap.cas_mps[keep], second.deviation_mps[keep]),
                cfg.screen, alt_m=snap.alt_m[keep],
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
            desired_cas_mps=second.desired_cas_mps[keep],
            vmin_mps=snap.vmin_mps[keep],
            vmax_mps=snap.vmax_mps[keep],
            removed=removed,
            rewards=rewards,
            events=events,
        )

    # --- advisories -----------------------------------------------------------------------------------
    def cas_targets(self, tick: Tick, actions: np.ndarray) -> np.ndarray:
        """CAS target (m/s) per row of ``tick``: current CAS -5/0/+5 kt, within [max(0, vmin), vmax]."""
        actions = np.asarray(actions)
        if actions.shape != (len(tick.callsigns),):
            raise ValueError(f"expected {len(tick.callsigns)} actions, got shape {actions.shape}")
        if actions.size and (actions.min() < 0 or actions.max() > 2):
            raise ValueError("actions must be 0 (decrease), 1 (hold) or 2 (increase)")
        return self._engine.cas_targets(tick.cas_mps, actions, tick.vmin_mps, tick.vmax_mps)

    def summary(self) -> dict:
        """The episode metrics so far (one row: nmacs, los_time_s, speed_adherence, density, ...)."""
        return self.metrics.as_row()
