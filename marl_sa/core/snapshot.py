"""What the simulator reports at one instant: every aircraft's state, plain numpy in SI.

The BlueSky adapter (:func:`marl_sa.adapter.sim.snapshot`) and the fast backend make these; the per-second
logic (:mod:`marl_sa.core.episode`) reads them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Snapshot:
    """The state of every aircraft at one instant; row k of every array is ``callsigns[k]``.

    Row order is BlueSky's at this instant and shifts on every delete: key by callsign, never keep a row.
    """

    time_s: float
    callsigns: tuple[str, ...]
    actypes: tuple[str, ...]
    lat_deg: np.ndarray  # (N,)
    lon_deg: np.ndarray  # (N,)
    pos_m: np.ndarray  # (N, 2) east, north relative to the sector centre
    alt_m: np.ndarray  # (N,)
    vel_mps: np.ndarray  # (N, 2) ground velocity east, north
    heading_deg: np.ndarray  # (N,) compass heading, 0 = north, clockwise
    cas_mps: np.ndarray  # (N,)
    tas_mps: np.ndarray  # (N,)
    vmin_mps: np.ndarray  # (N,) CAS envelope of the performance model
    vmax_mps: np.ndarray  # (N,)
    lnav: np.ndarray  # (N,) bool, lateral navigation along the route engaged
    active_wp: np.ndarray  # (N,) int, index of the active waypoint (route progress)
    n_wp: np.ndarray  # (N,) int, waypoints in the route
    conf_pairs: tuple[tuple[str, str], ...]  # BlueSky's predicted conflicts (ASAS on), unordered
    los_pairs: tuple[tuple[str, str], ...]  # BlueSky's current losses of separation (ASAS on)
    centre_lat_deg: float
    centre_lon_deg: float

    @property
    def n(self) -> int:
        return len(self.callsigns)

    def index(self) -> dict[str, int]:
        """Callsign -> row, valid for this snapshot only."""
        return {cs: k for k, cs in enumerate(self.callsigns)}
