"""Each step's outcome in flat arrays, recorded the same way on both sides of tests/test_fastsim.py: in the test's
process (the fast backend) and in the BlueSky program (`fastsim_env`, `fastsim_plugin`). No BlueSky here."""

from __future__ import annotations

import numpy as np

from marl_sa.core import airspace
from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM

CAUSES = ("nmac", "destination", "eta", "stopped_in_los")
# One width for every case: a row holds as many intruders as the largest sector has other aircraft.
MAX_INTRUDERS = max(airspace.MAX_AIRCRAFT.values()) - 1
# A feature row: the ownship's columns, each intruder slot's columns, then the slots' mask.
FEATURE_WIDTH = OWNSHIP_DIM + MAX_INTRUDERS * INTRUDER_DIM + MAX_INTRUDERS


class Recorder:
    """Each step's outcome in flat arrays, the same on both sides.

    rows: (step, callsign number, reward, terminated, truncated); states: (step, time, callsign number, east,
    north, v east, v north, heading, CAS, LNAV, active waypoint); feats: (step, callsign number, then a
    FEATURE_WIDTH feature row); removals: (time, callsign number, index of the cause in CAUSES).
    """

    def __init__(self):
        self.steps, self.rows, self.states, self.feats, self.removals = [], [], [], [], []

    def step(self, t, callsigns, rewards, terminated, truncated):
        for cs, r, te, tr in zip(callsigns, rewards, terminated, truncated, strict=True):
            self.rows.append((len(self.steps), int(cs[2:]), float(r), bool(te), bool(tr)))
        self.steps.append(float(t))

    def state(self, snap):
        for i, cs in enumerate(snap.callsigns):
            self.states.append((len(self.steps), snap.time_s, int(cs[2:]), *snap.pos_m[i], *snap.vel_mps[i],
                                snap.heading_deg[i], snap.cas_mps[i], bool(snap.lnav[i]), int(snap.active_wp[i])))

    def features(self, callsigns, ownship, intruders, mask):
        mask_at = OWNSHIP_DIM + INTRUDER_DIM * MAX_INTRUDERS
        for i, cs in enumerate(callsigns):
            row = np.zeros(FEATURE_WIDTH)
            row[:OWNSHIP_DIM] = ownship[i]
            k = intruders.shape[1]
            row[OWNSHIP_DIM:OWNSHIP_DIM + INTRUDER_DIM * k] = np.asarray(intruders[i], np.float64).ravel()
            row[mask_at:mask_at + k] = mask[i]
            self.feats.append((len(self.steps), int(cs[2:]), *row))

    def removal(self, t, callsign, cause):
        self.removals.append((float(t), int(callsign[2:]), CAUSES.index(cause)))

    def watch(self, tracker, features: bool = False) -> None:
        """Record every removal (and with ``features`` every tick's features) that ``tracker.update`` decides."""
        update = tracker.update

        def logged(snap, **kw):
            tick = update(snap, **kw)
            for cs, cause in tick.removed.items():
                self.removal(tick.time_s, cs, cause)
            if features and tick.callsigns:
                self.features(tick.callsigns, tick.ownship, tick.intruders, tick.mask)
            return tick

        tracker.update = logged

    def arrays(self):
        def arr(rows, width):
            return np.array(rows, dtype=np.float64).reshape(-1, width)
        return dict(steps=np.array(self.steps), rows=arr(self.rows, 5), states=arr(self.states, 11),
                    feats=arr(self.feats, 2 + FEATURE_WIDTH), removals=arr(self.removals, 3))


def plan_to_json(plan) -> dict:
    return dict(flights=[dict(callsign=f.callsign, spawn_time_s=f.spawn_time_s, waypoints_m=f.waypoints_m.tolist(),
                              desired_cas_mps=f.desired_cas_mps, route_index=f.route_index) for f in plan.flights],
                routes=[r.tolist() for r in plan.routes], case=plan.case, seed=plan.seed, index=plan.index)


def plan_from_json(d) -> airspace.EpisodePlan:
    flights = tuple(airspace.Flight(callsign=f["callsign"], spawn_time_s=f["spawn_time_s"],
                                    waypoints_m=np.array(f["waypoints_m"]), desired_cas_mps=f["desired_cas_mps"],
                                    route_index=f["route_index"]) for f in d["flights"])
    return airspace.EpisodePlan(case=d["case"], seed=d["seed"], index=d["index"],
                                routes=tuple(np.array(r) for r in d["routes"]), flights=flights)
