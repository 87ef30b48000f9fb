"""The batched backend: many environments of any case in one NumPy program, no BlueSky.

`FastVectorEnv` has the interface and the semantics of `marl_sa.envs.vector.VectorEnv` (reset, step, close,
pids, context manager; the same `Batch` and `VecStep`) and the same traffic: worker seed k is
``SeedSequence(seed).generate_state(n_envs)[k]`` and each reset draws the episode seed from
``default_rng(worker_seed).integers(2**31)``, so a seed flies the BlueSky env's plans. Only the simulator
is replaced. It flies every plan `marl_sa.core.airspace` makes (SUPPORTED_CASES: the training sector and cases a,
b and c) and refuses, naming the flight, any plan it cannot fly as BlueSky does (`check_flyable`). For
evaluation, ``plans=`` is a queue: every episode of every environment takes its next plan, and an environment
whose queue has run dry stops (`queue_done`); ``limit_s`` sets each plan's time limit, and the action
NO_ADVISORY issues no speed command (the plugin's policy ``none``).

Two semantics, both BlueSky's. By default an episode is what `SeparationEnv` (training) makes of a plan: positions
on the sector's projection about the plan's centre, a spawn held while an aircraft is within 1 NM of its point,
desired CAS = the CAS of the first tick. ``plugin_replay=True`` is what the evaluation's BlueSky path makes of
the plan's .scn file, replayed through the MARLSA plugin: features, LoS and NMACs on the plugin's local view
(`plugin_view`, advisor.local_view's stereographic projection about the mean position of the episode's first
tick's aircraft, velocities and headings turned by grid convergence), every flight created at its time stamp,
desired CAS = the CAS it was created with. The two differ by about 1e-5 of a distance (0.1 m at the 5 NM zone),
enough to move a LoS second or flip a near-tie advisory now and then: compare like with like.

What BlueSky 1.1.1 does for these flights, read in its source (traffic/autopilot.py, activewpdata.py,
route.py, traffic.py, aporasas.py, tools/geo/src_cpp, OpenAP's perfoap.py) and measured on EC35s in detached
BlueSky at DT 1 (tests/test_fastsim.py flies both side by side: positions within 4e-9 m, the same waypoint
switches, removals and metrics, second by second):

* Spawn. `SeparationEnv` stacks CRE/ADDWPT/LNAV/VNAV once sim time >= the spawn time, unless an aircraft in
  the sky is within `engine.SPAWN_CLEARANCE_M` (1 NM) of the spawn point (then the flight waits, second by
  second, and a later flight may go first: BlueSky's rows, and so the batch's, are in creation order).
  BlueSky runs the commands at the start of the next 1 s step, which also moves the aircraft: a flight due at
  t is first seen at ceil(t) + 1. The stack reads the commands' text: lat/lon with 8 decimals, CAS in kt with
  4 decimals times BlueSky's knot (0.514444 m/s), altitude in ft with 2 decimals, the CRE heading (the first
  leg's) with 4. The route is waypoints[1:] (the exit; in cases a, b and c a merge point, crossing or interior
  waypoint, then the exit). Each ADDWPT ends in `Route.direct` to the first waypoint, so the last one leaves:
  the leg direction (`actwp.curlegdir`) = the bearing from the spawn point to it, and its fly-by turn
  distance from the TAS at creation (below). VNAV OFF leaves the selected speed to the advisories alone.
* Lateral. Each step `Autopilot.update` takes the bearing and distance to the active waypoint (the compiled
  `geo.qdrdist`, which BlueSky's settings.cfg prefers: the great-circle bearing, a haversine on the WGS-84
  radius at the mean latitude), then `ActiveWaypoint.reached` at the position the step starts from: passed
  when the bearing differs from the leg direction by > 90 deg, or within 4 s of flight and the heading > 90
  deg off the bearing, or closer than the turn distance. A reached last waypoint switches LNAV off; another
  makes the next one active (`wppassingcheck`): its leg direction is the bearing to it from that position,
  its turn distance is computed then, from the TAS then. The autopilot's track is the bearing to the active
  waypoint while LNAV is on and keeps its last value after. The heading turns toward the track at
  g0 tan(25 deg) / TAS rad/s (`Traffic.update_airspeed`, the default bank; 4.53 deg/s at 110 kt, 3.6 deg/s
  at vmax, instant in a hover), or takes it where less is left. Positions integrate on BlueSky's sphere:
  lat += v_n dt / R, then lon += v_e dt / (R cos lat_new).
* Fly-by turns (`ActiveWaypoint.calcturn`, a waypoint without FLYTURN settings): radius TAS^2 / (g0 tan 25
  deg), turn distance radius * tan(half the track change from the leg into the waypoint to the leg out of
  it); 0 at a last waypoint. A 45 deg merge at 110 kt: 731.6 m and 303.0 m, then 9 s at the full rate and
  the rest in the tenth; a 175 deg reversal at 110 kt begins 17.6 km early. Nothing slows the aircraft for
  a turn (turn speeds need VNAV). On the training sector's straight one-waypoint diameters none of this
  binds: no rate-limited turn (under 0.001 deg per step), no turn distance, and passing is the leg-direction
  clause, so those environments fly `fly_second`, the same bits at less cost; multi-waypoint plans fly
  `fly_route_second`. Arrival: the episode tracker sees LNAV off (and removes the aircraft, "destination") in the
  snapshot one second after the last waypoint is passed.
* Speed. The CAS target becomes a TAS target (`vcasormach2tas`), limited to [vmin, vmax] = [-20, 71.95]
  m/s (OpenAP EC35; for rotorcraft BlueSky applies these CAS limits to TAS), and TAS moves to it at a constant
  3.5 m/s^2 (OpenAP's rotor axmax; 6.8 kt/s), reaching it exactly in the step where less is left: no lag, no
  first-order response. CAS = vtas2cas(TAS) at the flight altitude (ISA; TAS/CAS = 1.022 at 1500 ft). A target
  of 0 hovers at exactly 0; with vmax applied to TAS the top CAS is 70.40 m/s (136.85 kt).
* BlueSky reads a selected speed in (0.1, 2.0) as a Mach number (`vcasormach2tas`): a CAS target of 0.1 to
  2 m/s would send the aircraft to vmax. `fly_second` models that reading; `sim.set_cas_targets` keeps the
  env's targets out of the band (the nearer of 0 and 2 m/s), and so does this module, with the same guard
  (`engine.outside_mach_band`).

The episode is the episode engine's (`marl_sa.core.engine`), which the BlueSky env and the plugin run with one
group through `EpisodeTracker`: here one group per environment, every environment's second in one call. It
keeps desired CAS = the CAS of the first tick, deadline = first-seen time + route length left
(`route_remaining_m`, as `sim.route_remaining_m`: to the active waypoint and along every leg after it) /
(desired CAS x TAS/CAS) + 20 min, removes by NMAC, arrival, deadline and (case c's early termination, when
the config switches it on) stopped in LoS, sums the episode metrics, and gives the reward; the spawn clearance
and the episode limit are its rules too. The geometry is `metrics.pairwise_groups`, which pairs each aircraft
with its own environment's aircraft only (E n^2 pair entries, not the (E n)^2 of one sky of them all), bit for
bit as a call per environment would; the features are `features.observe_pairs` of it. tests/test_fastsim.py
holds every output to an `EpisodeTracker` per environment, stepped second by second as env.py steps it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from typing import NamedTuple

import numpy as np

from marl_sa.core import airspace, features, geo, metrics
from marl_sa.core.engine import (
    HOLD,
    MACH_BAND,
    REMOVAL_CAUSES,
    SPAWN_EPS_S,
    EpisodeEngine,
    Sky,
    clear_to_spawn,
    episode_limit_s,
    outside_mach_band,
)
from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM
from marl_sa.core.snapshot import Snapshot
from marl_sa.core.units import EARTH_RADIUS_M, FT_TO_M, KT_TO_MPS
from marl_sa.envs.types import Batch, EnvConfig, VecStep, WorkerError, check_plan

SUPPORTED_CASES = ("training", "a", "b", "c")
ACTYPE = "EC35"

# BlueSky 1.1.1, bluesky/tools/aero.py: its unit constants (its knot is rounded) and ISA constants.
BLUESKY_KT_MPS = 0.514444
BLUESKY_FT_M = 0.3048
_P0_PA = 101325.0
_RHO0_KGPM3 = 1.225
_T_STRAT_K = 216.65
_R_JPKGK = 287.05287
_GAMMA = 1.40
NO_ADVISORY = -1  # step()'s action for "no speed command" (the plugin's policy none)

# OpenAP rotorcraft EC35 as BlueSky's perfoap.py uses it (resources/performance/OpenAP/rotor/aircraft.json).
EC35_VMIN_MPS = -20.0
EC35_VMAX_MPS = 71.95
_SPEED_SPAN_MPS = np.float64(EC35_VMAX_MPS)  # the reward's v_max, as an array scalar like reward()'s
EC35_AXMAX_MPS2 = 3.5  # perfoap.calc_axmax: axmax_rotor

# BlueSky 1.1.1's autopilot and route defaults that these flights use (traffic/autopilot.py, activewpdata.py,
# traffic.py): a 25 deg bank for every turn, aero.g0, Traffic.eps (the turn rate's floor on TAS).
G0_MPS2 = 9.80665
_BANK_DEG = np.rad2deg(np.radians(25.0))  # calcturn's turnbank = rad2deg(Autopilot.bankdef)
_G_TAN_BANK = G0_MPS2 * np.tan(np.deg2rad(_BANK_DEG))  # g0 tan(turnphi), turnphi = deg2rad(turnbank)
_TRAFFIC_EPS_MPS = 0.01
# bluesky/tools/geo/src_cpp (settings.prefer_compiled, on in the settings.cfg BlueSky writes): qdrdist's WGS-84
# radius, its metres-to-NM factor, and the autopilot's NM back to metres.
_WGS84_A_M = 6378137.0
_WGS84_B_M = 6356752.314245
_A2, _B2 = _WGS84_A_M * _WGS84_A_M, _WGS84_B_M * _WGS84_B_M
_A4, _B4 = _A2 * _A2, _B2 * _B2
_M2NM = 0.0005399568034557236
BLUESKY_NM_M = 1852.0
NO_NEXT_QDR = -999.0  # Route.getnextqdr after the last waypoint
# Waypoints a route may hold after the spawn point (BlueSky's Route.nwp): the training sector has 1, cases a, b
# and c 2. The route distance left is summed as numpy sums it (sim.route_remaining_m) for up to 9 legs.
MAX_ROUTE_WAYPOINTS = 2

DT_S = 1.0


# --- the EC35 on a one-waypoint route, one BlueSky second (aero.py, geo/_geo.py, traffic/*.py) --------------
class Atmosphere(NamedTuple):
    """ISA at a flight level, as aero.vatmos gives it; arrays broadcast against the aircraft's."""

    p_pa: np.ndarray | float
    rho_kgpm3: np.ndarray | float
    sound_mps: np.ndarray | float


def atmosphere(alt_m: float) -> Atmosphere:
    t_k = max(288.15 - 0.0065 * alt_m, _T_STRAT_K)
    rhotrop = 1.225 * (t_k / 288.15) ** 4.256848030018761
    rho = rhotrop * math.exp(-max(0.0, alt_m - 11000.0) / 6341.552161)
    return Atmosphere(rho * _R_JPKGK * t_k, rho, math.sqrt(_GAMMA * _R_JPKGK * t_k))


def cas_to_tas(cas_mps, atm: Atmosphere):
    """aero.vcas2tas."""
    qdyn = _P0_PA * ((1.0 + _RHO0_KGPM3 * cas_mps * cas_mps / (7.0 * _P0_PA)) ** 3.5 - 1.0)
    tas = np.sqrt(7.0 * atm.p_pa / atm.rho_kgpm3 * ((1.0 + qdyn / atm.p_pa) ** (2.0 / 7.0) - 1.0))
    return np.where(cas_mps < 0, -1 * tas, tas)


def tas_to_cas(tas_mps, atm: Atmosphere):
    """aero.vtas2cas."""
    qdyn = atm.p_pa * ((1.0 + atm.rho_kgpm3 * tas_mps * tas_mps / (7.0 * atm.p_pa)) ** 3.5 - 1.0)
    cas = np.sqrt(7.0 * _P0_PA / _RHO0_KGPM3 * ((qdyn / _P0_PA + 1.0) ** (2.0 / 7.0) - 1.0))
    return np.where(tas_mps < 0, -1 * cas, cas)


def bearing_deg(lat1_deg, lon1_deg, lat2_deg, lon2_deg):
    """Great-circle initial bearing (deg, -180..180) from 1 to 2, as geo.qdrdist's qdr."""
    lat1 = np.radians(lat1_deg)
    lon1 = np.radians(lon1_deg)
    lat2 = np.radians(lat2_deg)
    lon2 = np.radians(lon2_deg)
    coslat1 = np.cos(lat1)
    coslat2 = np.cos(lat2)
    return np.degrees(np.arctan2(np.sin(lon2 - lon1) * coslat2,
                                 coslat1 * np.sin(lat2) - np.sin(lat1) * coslat2 * np.cos(lon2 - lon1)))


class Leg(NamedTuple):
    """A one-waypoint route as the autopilot flies it: geo.qdrdist's waypoint terms, the leg direction."""

    wplon_rad: np.ndarray
    wp_coslat: np.ndarray
    wp_sinlat: np.ndarray
    legdir_deg: np.ndarray  # bearing from the spawn point to the waypoint, taken at LNAV ON


def leg(lat0_deg, lon0_deg, wplat_deg, wplon_deg) -> Leg:
    wplat_rad = np.radians(wplat_deg)
    return Leg(np.radians(wplon_deg), np.cos(wplat_rad), np.sin(wplat_rad),
               bearing_deg(lat0_deg, lon0_deg, wplat_deg, wplon_deg))


class Kinematics(NamedTuple):
    """An aircraft's state after one second; (east, north) ground velocity in m/s."""

    lat_deg: np.ndarray
    lon_deg: np.ndarray
    hdg_deg: np.ndarray
    tas_mps: np.ndarray
    cas_mps: np.ndarray
    lnav: np.ndarray
    gse_mps: np.ndarray
    gsn_mps: np.ndarray


def fly_second(lat_deg, lon_deg, hdg_deg, tas_mps, lnav, selspd_mps, route: Leg, atm: Atmosphere) -> Kinematics:
    """One BlueSky step (Traffic.update at DT 1) of EC35s with LNAV to one waypoint and a selected CAS.

    The straight one-waypoint route of the training sector: the heading takes the bearing at once and the
    waypoint is passed when it is behind (`fly_route_second` is the whole rule; on these routes it gives the
    same bits, tests/test_fastsim.py)."""
    # Autopilot: a waypoint behind (bearing off the leg direction by > 90 deg) switches LNAV off;
    # otherwise the heading is the bearing to it (qdrdist with the waypoint's terms precomputed).
    lat1, dlon = np.radians(lat_deg), route.wplon_rad - np.radians(lon_deg)
    qdr = np.degrees(np.arctan2(np.sin(dlon) * route.wp_coslat,
                                np.cos(lat1) * route.wp_sinlat - np.sin(lat1) * route.wp_coslat * np.cos(dlon)))
    lnav = lnav & (np.abs((qdr - route.legdir_deg + 180.0) % 360.0 - 180.0) <= 90.0)
    hdg = np.where(lnav, qdr % 360.0 % 360.0, hdg_deg)  # qdr2wp, then Traffic.hdg, each taken % 360
    tas = _airspeed(tas_mps, selspd_mps, atm)
    return _move(lat_deg, lon_deg, hdg, tas, lnav, atm)


def _airspeed(tas_mps, selspd_mps, atm: Atmosphere):
    """The selected speed's TAS (a Mach number inside MACH_BAND), the rotorcraft envelope applied to TAS, a
    constant acceleration (Autopilot.update, perfoap.limits, Traffic.update_airspeed)."""
    target = np.where((selspd_mps > MACH_BAND[0]) & (selspd_mps < MACH_BAND[1]), selspd_mps * atm.sound_mps,
                      cas_to_tas(selspd_mps, atm))
    target = np.minimum(np.maximum(target, EC35_VMIN_MPS), EC35_VMAX_MPS)
    delta = target - tas_mps
    return np.where(np.abs(delta) > DT_S * EC35_AXMAX_MPS2, tas_mps + np.copysign(EC35_AXMAX_MPS2 * DT_S, delta),
                    target)


def _move(lat_deg, lon_deg, hdg, tas, lnav, atm: Atmosphere) -> Kinematics:
    """Ground speed (no wind) and position on BlueSky's sphere (its dt * v / R, with dt = 1 s exactly)."""
    hdg_rad = np.radians(hdg)
    gsn = tas * np.cos(hdg_rad)
    gse = tas * np.sin(hdg_rad)
    lat = lat_deg + np.degrees(gsn / EARTH_RADIUS_M)
    lon = lon_deg + np.degrees(gse / np.cos(np.deg2rad(lat)) / EARTH_RADIUS_M)
    return Kinematics(lat, lon, hdg, tas, tas_to_cas(tas, atm), lnav, gse, gsn)


def _degto180(angle_deg):
    """bluesky.tools.misc.degto180."""
    return (angle_deg + 180.0) % 360 - 180.0


def _rwgs84(sinlat, coslat):
    sin2, cos2 = sinlat * sinlat, coslat * coslat
    return np.sqrt((_A4 * cos2 + _B4 * sin2) / (_A2 * cos2 + _B2 * sin2))


def qdrdist(lat1_deg, lon1_deg, lat2_deg, lon2_deg):
    """BlueSky's compiled geo.qdrdist, then the autopilot's NM to m: (bearing deg -180..180, distance m).

    The bearing is `bearing_deg`'s; the distance is a haversine on the WGS-84 radius at the mean latitude (the
    two radii weighted by latitude where the points lie on both sides of the equator). Arrays (N,)."""
    lat1, lon1 = np.radians(lat1_deg), np.radians(lon1_deg)
    lat2, lon2 = np.radians(lat2_deg), np.radians(lon2_deg)
    sinlat1, coslat1, sinlat2, coslat2 = np.sin(lat1), np.cos(lat1), np.sin(lat2), np.cos(lat2)
    dlon = lon2 - lon1
    qdr = np.degrees(np.arctan2(np.sin(dlon) * coslat2, sinlat2 * coslat1 - sinlat1 * coslat2 * np.cos(dlon)))
    mid = 0.5 * (lat1 + lat2)
    radius = _rwgs84(np.sin(mid), np.cos(mid))
    across = lat1 * lat2 < 0.0
    if across.any():
        c = across
        radius = radius.copy()
        radius[c] = (0.5 * (np.abs(lat1[c]) * (_rwgs84(sinlat1[c], coslat1[c]) + _WGS84_A_M)
                            + np.abs(lat2[c]) * (_rwgs84(sinlat2[c], coslat2[c]) + _WGS84_A_M))
                     / (np.abs(lat1[c]) + np.abs(lat2[c])))
    sindlat2, sindlon2 = np.sin(0.5 * (lat2 - lat1)), np.sin(0.5 * (lon2 - lon1))
    root = sindlat2 * sindlat2 + coslat1 * coslat2 * sindlon2 * sindlon2
    dist = 2.0 * radius * np.arctan2(np.sqrt(root), np.sqrt(1.0 - root))
    return qdr, _M2NM * dist * BLUESKY_NM_M


def turn_distance_m(tas_mps, qdr_deg, next_qdr_deg):
    """ActiveWaypoint.calcturn for a fly-by waypoint without turn settings: the turn starts this far before it.

    Radius tas^2 / (g0 tan 25 deg) at the TAS the aircraft has when the waypoint becomes active; the distance is
    radius * tan(half the track change from the leg to it to the leg after it)."""
    radius_m = tas_mps**2 / _G_TAN_BANK
    return np.abs(radius_m * np.tan(np.radians(0.5 * np.abs(_degto180(qdr_deg % 360.0 - next_qdr_deg % 360.0)))))


class Route(NamedTuple):
    """Flight plans as BlueSky's Route and ActiveWaypoint hold them, one row per aircraft."""

    wplat_deg: np.ndarray  # (N, W) the route's waypoints after the spawn point, as the stack read them
    wplon_deg: np.ndarray
    nextqdr_deg: np.ndarray  # (N, W) Route.getnextqdr at each waypoint: bearing to the next, NO_NEXT_QDR at the last
    n_wp: np.ndarray  # (N,) Route.nwp
    iactwp: np.ndarray  # (N,) the active waypoint
    legdir_deg: np.ndarray  # (N,) actwp.curlegdir: bearing to the active waypoint when it became active
    turndist_m: np.ndarray  # (N,) actwp.turndist


def fly_route_second(lat_deg, lon_deg, hdg_deg, tas_mps, lnav, aptrk_deg, selspd_mps, route: Route,
                     atm: Atmosphere) -> tuple[Kinematics, np.ndarray, Route]:
    """One BlueSky step of EC35s with LNAV along multi-waypoint routes: (kinematics, autopilot track, route).

    Autopilot.update: the bearing and distance to the active waypoint; ActiveWaypoint.reached (flying away from
    it within 4 s, or its bearing off the leg direction by > 90 deg, or closer than the turn distance), tested at
    the position at the start of the step; a reached waypoint that is the last switches LNAV off, another one
    makes the next active (Autopilot.wppassingcheck: leg direction and turn distance from this position and TAS).
    The autopilot's track is the bearing to the active waypoint while LNAV is on (it keeps the last one after).
    Traffic.update_airspeed turns the heading toward it at g0 tan(25 deg) / TAS rad/s, or takes it where less
    is left."""
    rows = np.arange(lat_deg.shape[0])
    iact = route.iactwp
    qdr, dist_m = qdrdist(lat_deg, lon_deg, route.wplat_deg[rows, iact], route.wplon_deg[rows, iact])
    flying_away = np.abs(_degto180(hdg_deg % 360.0 - qdr % 360.0)) > 90.0  # Traffic.trk is the heading (no wind)
    within_4_s = dist_m / np.maximum(0.0001, np.abs(tas_mps)) < 4.0  # Traffic.gs is the TAS (no wind)
    behind = np.abs(_degto180(qdr - route.legdir_deg)) > 90.0
    reached = lnav & ((within_4_s & flying_away) | behind | (dist_m < route.turndist_m))
    last = iact == route.n_wp - 1
    lnav = lnav & ~(reached & last)
    switch = np.flatnonzero(reached & ~last)
    if switch.size:
        iact, legdir, turndist = iact.copy(), route.legdir_deg.copy(), route.turndist_m.copy()
        nxt = iact[switch] + 1
        iact[switch] = nxt
        q, _ = qdrdist(lat_deg[switch], lon_deg[switch], route.wplat_deg[switch, nxt], route.wplon_deg[switch, nxt])
        qdr[switch] = legdir[switch] = q
        after = route.nextqdr_deg[switch, nxt]
        turndist[switch] = turn_distance_m(tas_mps[switch], q, np.where(after < -900.0, q, after))
        route = route._replace(iactwp=iact, legdir_deg=legdir, turndist_m=turndist)
    aptrk = np.where(lnav, qdr % 360.0, aptrk_deg)  # Autopilot.trk = qdr2wp while LNAV is on
    tas = _airspeed(tas_mps, selspd_mps, atm)
    turnrate_dps = np.degrees(_G_TAN_BANK / np.maximum(tas, _TRAFFIC_EPS_MPS))
    want = aptrk % 360.0  # APorASAS.hdg
    delhdg = (want - hdg_deg + 180) % 360 - 180
    hdg = np.where(np.abs(delhdg) > np.abs(DT_S * turnrate_dps), hdg_deg + DT_S * turnrate_dps * np.sign(delhdg),
                   want) % 360.0
    return _move(lat_deg, lon_deg, hdg, tas, lnav, atm), aptrk, route


def route_remaining_m(lat_deg, lon_deg, wplat_deg, wplon_deg, iactwp, n_wp):
    """sim.route_remaining_m: from the aircraft through the waypoints from the active one on, on the local plane
    at the aircraft, summed as numpy sums them. ``lat_deg`` (...), ``wplat_deg`` (..., W)."""
    east, north = geo.latlon_to_enu(wplat_deg, wplon_deg, lat_deg[..., None], lon_deg[..., None])
    first = np.hypot(east[..., 0], north[..., 0])
    rest = np.zeros_like(first)
    n_w = wplat_deg.shape[-1]
    for w in range(1, n_w):
        # the aircraft to waypoint w (active), or waypoint w-1 to w (after it), or nothing (before it, past the end)
        leg_m = np.hypot(east[..., w] - east[..., w - 1], north[..., w] - north[..., w - 1])
        direct_m = np.hypot(east[..., w], north[..., w])
        first = np.where(iactwp == w, direct_m, first)
        rest = rest + np.where((w > iactwp) & (w < n_wp), leg_m, 0.0)
    return first + rest


def plugin_view(lat_deg, lon_deg, vel_mps, hdg_deg, lat0_deg, lon0_deg):
    """The MARLSA plugin's local view (marl_sa.deploy.advisor.local_view, through the same `geo.stereographic_view`):
    positions on a stereographic projection about (lat0, lon0), velocities and headings turned by each
    aircraft's grid convergence. Returns (pos (N, 2), vel (N, 2), heading (N,))."""
    return geo.stereographic_view(lat_deg, lon_deg, vel_mps, hdg_deg, lat0_deg, lon0_deg)


def _stack_float(value: float, fmt: str) -> float:
    """The number BlueSky reads back from a stack command that wrote ``value`` with ``fmt``."""
    return float(format(value, fmt))


class FastVectorEnv:
    """``n_envs`` environments of ``config.case`` in one process; ``reset()`` then ``step(actions)``.

    A drop-in for `marl_sa.envs.vector.VectorEnv` in training (``workdir`` and ``step_timeout_s`` are accepted
    and unused: there is no BlueSky and no worker). Beyond its interface: ``removals``, the removals of the
    last call as (env, callsign, cause, time_s); `time_s`; `snapshot(k)`, environment k's traffic as a
    `Snapshot`; ``reset(plans=...)``, the first episode's plan of each environment.

    ``plans`` (any iterable of `airspace.EpisodePlan`, read lazily): the plan queue of an evaluation. Every
    episode of every environment takes the queue's next plan (environment order at reset(), then as episodes
    end); an environment whose queue has run dry stops: it contributes no batch rows and is not stepped. Each
    finished episode's dict then also carries the plan's ``case``, ``seed`` and ``index`` and its
    ``queue_index`` (position in the queue); `queue_done` says when every plan's episode has ended, and
    `queue_taken` how many have started. ``limit_s(plan)``: each episode's time limit in seconds, instead of
    ``config.max_episode_s`` (`engine.episode_limit_s`). ``plugin_replay``: the
    evaluation's BlueSky path (the module docstring), not SeparationEnv's.
    """

    def __init__(self, n_envs: int, seed: int, config: EnvConfig | None = None, workdir=None,
                 step_timeout_s: float = 300.0, *, plans: Iterable[airspace.EpisodePlan] | None = None,
                 limit_s: Callable[[airspace.EpisodePlan], float] | None = None, plugin_replay: bool = False):
        if n_envs < 1:
            raise ValueError("n_envs must be at least 1")
        self.config = config or EnvConfig()
        _check_supported(self.config)
        self.n_envs = n_envs
        self.seeds = [int(s) for s in np.random.SeedSequence(seed).generate_state(n_envs)]
        self.n_slots = n_s = airspace.MAX_AIRCRAFT[self.config.case]
        shape = (n_envs, n_s)
        # The episodes: environment k is the engine's group k, its aircraft the slots k * S + s (flat slots).
        self._engine = EpisodeEngine(self.config.rules, n_groups=n_envs, n_slots=n_envs * n_s)

        def f8(fill=0.0):
            return np.full(shape, fill)

        def b1():
            return np.zeros(shape, bool)

        # The plan, per flight f (plan order): what its CRE/ADDWPT/LNAV commands give BlueSky.
        self._f_exists, self._f_spawned, self._f_spawn_s = b1(), b1(), f8(np.inf)
        self._next_due_s = np.full(n_envs, np.inf)  # earliest spawn time of a flight not yet created
        self._f_xy0 = np.zeros((n_envs, n_s, 2))  # plan's spawn point, east/north m (the spawn clearance)
        self._f_lat0, self._f_lon0, self._f_hdg0, self._f_cas0, self._f_tas0 = (f8() for _ in range(5))
        self._f_wplat, self._f_wplon = f8(), f8()
        self._f_leg = Leg(f8(), f8(), f8(), f8())
        n_w = MAX_ROUTE_WAYPOINTS
        self._f_route = (np.zeros((*shape, n_w)), np.zeros((*shape, n_w)), np.full((*shape, n_w), NO_NEXT_QDR))
        self._f_nwp, self._f_turndist = np.ones(shape, np.int64), f8()
        # The aircraft, per slot s in creation order: BlueSky's row order, which deletes keep.
        self._cs = [""] * (n_envs * n_s)  # callsign of flat slot e * S + s
        self._n_created = np.zeros(n_envs, dtype=np.int64)
        self._active, self._lnav = b1(), b1()
        self._lat, self._lon, self._hdg, self._tas, self._cas = (f8() for _ in range(5))
        # Flat slot-major (E * S, 2), so that a batch's rows are one gather: east/north m from the centre at the
        # last tick (the snapshot's pos_m) and the ground velocity east/north m/s.
        self._pos = np.zeros((n_envs * n_s, 2))
        self._vel = np.zeros((n_envs * n_s, 2))
        self._selspd, self._alt = f8(), f8()
        self._wplat, self._wplon = f8(), f8()  # the active waypoint
        self._leg = Leg(f8(), f8(), f8(), f8())
        # The whole route (multi-waypoint plans): waypoints, next-leg bearings, count, the active one, the turn
        # distance to it, and the autopilot's track (what the heading turns toward).
        self._route = (np.zeros((*shape, n_w)), np.zeros((*shape, n_w)), np.full((*shape, n_w), NO_NEXT_QDR))
        self._nwp, self._iact = np.ones(shape, np.int64), np.zeros(shape, np.int64)
        self._turndist, self._aptrk = f8(), f8()
        # Environments whose plan has a route of several waypoints fly fly_route_second; the others fly_second.
        self._routed = np.zeros(n_envs, bool)
        self._any_routed = False
        # Per environment: atmosphere at the flight level, centre, clock, episode.
        self._atm = Atmosphere(*(np.ones((n_envs, 1)) for _ in range(3)))
        self._clat, self._clon = np.zeros((n_envs, 1)), np.zeros((n_envs, 1))
        self._time = np.zeros(n_envs)
        self._limit = np.zeros(n_envs)
        self._limit_of = limit_s
        # plugin_replay: what the MARLSA plugin sees replaying the plan's .scn file (evaluation's BlueSky path): its
        # local view about the mean position of the first tick's aircraft, and every flight created at its time.
        self.plugin_replay = plugin_replay
        self._view_centre = np.full((n_envs, 2), np.nan)
        self._view_vel, self._view_hdg = np.zeros((n_envs * n_s, 2)), np.zeros(n_envs * n_s)
        self._episode = np.zeros(n_envs, dtype=np.int64)
        self._rngs = [np.random.default_rng(sd) for sd in self.seeds]
        self.plans: list[airspace.EpisodePlan | None] = [None] * n_envs
        self._centre: tuple[float, float] | None = None  # every plan's centre, when they share one
        # Per step: the first second's reward, NMAC and removal of each aircraft.
        self._reward = f8()
        self._in_nmac = b1()
        self._removed = b1()
        self._rows: np.ndarray | None = None  # flat slot of each batch row; None until reset()
        # (flat slots, their PairGeometry) of the last tick of every environment, less what it removed: the
        # batch that follows observes these aircraft at these positions and reuses the geometry.
        self._geometry: tuple[np.ndarray, metrics.PairGeometry] | None = None
        self._closed = False
        self.removals: list[tuple[int, str, str, float]] = []
        self._all = np.arange(n_envs)
        # The plan queue (plans=): each episode takes the next plan; an environment whose queue ran dry stops.
        self._queue: Iterator[airspace.EpisodePlan] | None = iter(plans) if plans is not None else None
        self._queue_taken = 0
        self._queue_index = np.full(n_envs, -1, dtype=np.int64)
        self._stopped = np.zeros(n_envs, bool)
        self._running = self._all

    # --- protocol -----------------------------------------------------------------------------------
    def reset(self, init_timeout_s: float = 120.0, plans: list | None = None) -> Batch:
        """Reseed every environment from its worker seed and start a new episode in each.

        ``plans`` (one `airspace.EpisodePlan` per environment, or None) replaces the first episode's plan,
        as ``SeparationEnv.reset(options={"plan": ...})`` does. With a plan queue (the constructor's ``plans``)
        the environments take their first plans from it, in order; it is flown once, so reset() once."""
        if plans is not None and len(plans) != self.n_envs:
            raise ValueError(f"expected {self.n_envs} plans, got {len(plans)}")
        if self._queue is not None:
            if plans is not None:
                raise ValueError("this FastVectorEnv flies its plan queue (the constructor's plans=): "
                                 "reset() takes no plans")
            if self._queue_taken or self._stopped.any():
                raise RuntimeError("the plan queue is flown once: reset() a FastVectorEnv with plans= only once")
        self.removals = []
        for k in range(self.n_envs):
            self._rngs[k] = np.random.default_rng(self.seeds[k])
            if self._queue is None:
                self._new_episode(k, plans[k] if plans is not None else None)
            else:
                self._next_queued(k)
        if self._running.size:
            self._advance(self._running, with_reward=False)
        return self._batch()

    def step(self, actions: np.ndarray) -> VecStep:
        """One simulated second of every environment; ``actions`` [B] (0, 1, 2) for the last batch's rows.

        NO_ADVISORY (-1) issues no speed command for its row: the aircraft keeps its selected speed, as under the
        plugin's policy ``none``."""
        if self._closed:
            raise WorkerError("the vector environment is closed")
        if self._rows is None:
            raise RuntimeError("step() before reset(): call reset() first")
        rows = self._rows
        actions = np.asarray(actions)
        if actions.shape != rows.shape:
            raise ValueError(f"expected {rows.size} actions (one per batch row), got {actions.shape}")
        lowest = actions.min() if actions.size else HOLD
        if lowest < NO_ADVISORY or (actions.size and actions.max() > 2):
            raise ValueError("actions must be 0 (decrease), 1 (hold) or 2 (increase), or NO_ADVISORY (-1)")
        advised, acts = rows, actions
        if lowest == NO_ADVISORY:
            advise = actions != NO_ADVISORY
            advised, acts = rows[advise], actions[advise]
        targets = self._engine.cas_targets(self._cas.ravel()[advised], acts.astype(np.int64, copy=False),
                                           EC35_VMIN_MPS, EC35_VMAX_MPS)
        self._selspd.ravel()[advised] = outside_mach_band(targets)  # as sim.set_cas_targets writes them

        self.removals = []
        self._removed[:] = False
        if self._running.size:
            self._advance(self._running, with_reward=True)
        rewards = self._reward.ravel()[rows]
        nmac = self._in_nmac.ravel()[rows]
        terminated = self._removed.ravel()[rows]
        truncate = self._time >= self._limit
        truncated = ~terminated & truncate[rows // self.n_slots]
        final = self._final(rows[truncated]) if truncated.any() else _empty_batch()

        episodes = []
        ended = truncate | ~self._active.any(axis=1)
        done = np.flatnonzero(ended & ~self._stopped if self._queue is not None else ended)
        for k in done.tolist():
            # The time limit takes what still flies out of the sky, without a removal cause.
            self._active[k] = False
            finished = dict(self._episode_row(k), env_seed=self.seeds[k], episode=int(self._episode[k]))
            if self._queue is not None:
                plan = self.plans[k]
                finished.update(case=plan.case, seed=plan.seed, index=plan.index,
                                queue_index=int(self._queue_index[k]))
            episodes.append(dict(finished, env=k))
            self._episode[k] += 1
            if self._queue is None:
                self._new_episode(k)
            else:
                self._next_queued(k)
        if done.size:
            restarted = done[~self._stopped[done]]
            if restarted.size:
                self._advance(restarted, with_reward=False)
        return VecStep(rewards, terminated, truncated, self._batch(), episodes, final, nmac)

    def close(self, timeout_s: float = 10.0) -> None:
        """Nothing to stop (no worker, no BlueSky); step() refuses from now on, as VectorEnv's does."""
        self._closed = True

    @property
    def pids(self) -> list[int]:
        return []

    @property
    def queue_done(self) -> bool:
        """With a plan queue: every plan's episode has ended (each environment has stopped). False without one."""
        return self._queue is not None and bool(self._stopped.all())

    @property
    def queue_taken(self) -> int:
        """Plans taken from the queue so far (started episodes, the finished ones included)."""
        return self._queue_taken

    @property
    def queue_indices(self) -> np.ndarray:
        """Each environment's current episode as its position in the plan queue (-1: none yet), a copy."""
        return self._queue_index.copy()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- inspection ---------------------------------------------------------------------------------
    @property
    def time_s(self) -> np.ndarray:
        """Sim time (s) of each environment's current tick."""
        return self._time.copy()

    def snapshot(self, k: int) -> Snapshot:
        """Environment k's aircraft now, as `marl_sa.adapter.sim.snapshot` reads them from BlueSky."""
        slots = np.flatnonzero(self._active[k])
        n = slots.size
        lat, lon = self._lat[k, slots], self._lon[k, slots]
        east, north = geo.latlon_to_enu(lat, lon, float(self._clat[k, 0]), float(self._clon[k, 0]))
        return Snapshot(
            time_s=float(self._time[k]), callsigns=tuple(self._cs[k * self.n_slots + s] for s in slots),
            actypes=(ACTYPE,) * n, lat_deg=lat, lon_deg=lon, pos_m=np.stack([east, north], axis=1),
            alt_m=self._alt[k, slots], vel_mps=self._vel[k * self.n_slots + slots],
            heading_deg=self._hdg[k, slots], cas_mps=self._cas[k, slots], tas_mps=self._tas[k, slots],
            vmin_mps=np.full(n, EC35_VMIN_MPS), vmax_mps=np.full(n, EC35_VMAX_MPS), lnav=self._lnav[k, slots],
            active_wp=self._iact[k, slots], n_wp=self._nwp[k, slots], conf_pairs=(), los_pairs=(),
            centre_lat_deg=float(self._clat[k, 0]), centre_lon_deg=float(self._clon[k, 0]),
        )

    # --- episodes -----------------------------------------------------------------------------------
    def _next_queued(self, k: int) -> None:
        """Environment k starts the queue's next plan, or stops where the queue has run dry: it is no longer
        stepped and has no batch rows."""
        plan = next(self._queue, None)
        if plan is None:
            self._stopped[k] = True
            self._active[k] = False
            self._routed[k] = False
            self._any_routed = bool(self._routed.any())
            self._running = np.flatnonzero(~self._stopped)
            return
        self._new_episode(k, plan)
        self._queue_index[k] = self._queue_taken
        self._queue_taken += 1
    def _new_episode(self, k: int, plan: airspace.EpisodePlan | None = None) -> None:
        """SeparationEnv.reset for environment k: the plan, an empty sky, the clock at 0, fresh metrics."""
        episode_seed = int(self._rngs[k].integers(2**31))
        cfg = self.config
        if plan is not None:
            check_plan(plan, cfg.case)
        elif cfg.plan is not None:
            plan = cfg.plan
        else:
            plan = airspace.generate(cfg.case, np.random.default_rng(episode_seed), seed=episode_seed)
        self._load_plan(k, plan)
        self._limit[k] = (float(self._limit_of(plan)) if self._limit_of is not None
                          else episode_limit_s(plan, cfg.max_episode_s, cfg.rules.eta_buffer_s))
        self._time[k] = 0.0
        self._n_created[k] = 0
        self._active[k] = self._lnav[k] = False
        self._engine.new_episode(k, slice(k * self.n_slots, (k + 1) * self.n_slots))
        self._view_centre[k] = np.nan
        self._geometry = None

    def _load_plan(self, k: int, plan: airspace.EpisodePlan) -> None:
        check_flyable(plan)
        if len(plan.flights) > self.n_slots:
            raise ValueError(f"{_plan_name(plan)} has {len(plan.flights)} flights, more than the {self.n_slots} "
                             f"of case {self.config.case!r} that this FastVectorEnv holds")
        self.plans[k] = plan
        self._f_exists[k] = self._f_spawned[k] = False
        self._f_spawn_s[k] = np.inf
        alt_m = _stack_float(plan.alt_m / FT_TO_M, ".2f") * BLUESKY_FT_M
        atm = atmosphere(alt_m)
        for arr, value in zip(self._atm, atm, strict=True):
            arr[k] = value
        self._clat[k], self._clon[k] = plan.centre_lat_deg, plan.centre_lon_deg
        self._alt[k] = alt_m  # one flight level for every flight of a plan
        rlat, rlon, rnext = (a[k] for a in self._f_route)
        rlat[:], rlon[:], rnext[:] = 0.0, 0.0, NO_NEXT_QDR
        for f, flight in enumerate(plan.flights):
            # What airspace.flight_commands hands to BlueSky (env and .scn alike), as BlueSky reads it back.
            wps = flight.waypoints_m
            lat, lon = geo.enu_to_latlon(wps[:, 0], wps[:, 1], plan.centre_lat_deg, plan.centre_lon_deg)
            self._f_lat0[k, f] = _stack_float(lat[0], ".8f")
            self._f_lon0[k, f] = _stack_float(lon[0], ".8f")
            n_wp = len(wps) - 1
            rlat[f, :n_wp] = [_stack_float(x, ".8f") for x in lat[1:]]
            rlon[f, :n_wp] = [_stack_float(x, ".8f") for x in lon[1:]]
            self._f_nwp[k, f] = n_wp
            if n_wp > 1:  # Route.getnextqdr of every waypoint but the last, as ADDWPT computes it
                rnext[f, :n_wp - 1] = qdrdist(rlat[f, :n_wp - 1], rlon[f, :n_wp - 1], rlat[f, 1:n_wp],
                                              rlon[f, 1:n_wp])[0]
            self._f_hdg0[k, f] = _stack_float(float(geo.bearing_deg(*(wps[1] - wps[0]))), ".4f")
            self._f_cas0[k, f] = _stack_float(flight.desired_cas_mps / KT_TO_MPS, ".4f") * BLUESKY_KT_MPS
            self._f_spawn_s[k, f] = flight.spawn_time_s
            self._f_xy0[k, f] = wps[0]
            self._f_exists[k, f] = True
        self._f_wplat[k], self._f_wplon[k] = rlat[:, 0], rlon[:, 0]
        self._f_tas0[k] = cas_to_tas(self._f_cas0[k], atm)
        self._next_due_s[k] = self._f_spawn_s[k].min()
        self._centre = (plan.centre_lat_deg, plan.centre_lon_deg) if (
            (self._clat == plan.centre_lat_deg).all() and (self._clon == plan.centre_lon_deg).all()) else None
        for arr, value in zip(self._f_leg, leg(self._f_lat0[k], self._f_lon0[k], self._f_wplat[k],
                                               self._f_wplon[k]), strict=True):
            arr[k] = value
        # The last ADDWPT's Route.direct to the first waypoint: its turn distance from the TAS at creation.
        first_leg = self._f_leg.legdir_deg[k]
        self._f_turndist[k] = turn_distance_m(self._f_tas0[k], first_leg,
                                              np.where(rnext[:, 0] < -900.0, first_leg, rnext[:, 0]))
        self._routed[k] = (self._f_nwp[k][self._f_exists[k]] > 1).any()
        self._any_routed = bool(self._routed.any())

    # --- time ---------------------------------------------------------------------------------------
    def _advance(self, envs: np.ndarray, with_reward: bool) -> None:
        """SeparationEnv._advance for the environments ``envs``: one second, then on through empty sky."""
        todo = envs
        while todo.size:
            sub = slice(None) if todo.size == self.n_envs else todo
            due = self._next_due_s[sub] <= self._time[sub] + SPAWN_EPS_S
            if due.any():
                for k in todo[due].tolist():
                    in_sky = k * self.n_slots + np.flatnonzero(self._active[k])
                    self._spawn(k, np.flatnonzero(self._due(k)),
                                _NOWHERE if self.plugin_replay else self._pos[in_sky])
            self._fly(sub)
            self._time[sub] += DT_S
            self._tick(sub, todo, with_reward)
            with_reward = False  # the rewards are those of the first second, for the agents that acted
            if isinstance(sub, slice) and self._active.any(axis=1).all():
                return  # every sky has aircraft: no second to go on to
            empty = ~self._active[todo].any(axis=1)
            todo = todo[empty & (self._next_due_s[todo] < np.inf) & (self._time[todo] < self._limit[todo])]
            if todo.size:
                todo = self._skip_empty(todo)

    def _skip_empty(self, envs: np.ndarray) -> np.ndarray:
        """Jump over seconds without aircraft at once: each is an empty metrics second and a limit check.

        Returns the environments whose next spawn comes before their limit (they step on)."""
        go = []
        for k in envs.tolist():
            now = float(self._time[k])
            spawn_at = max(now, math.ceil(self._next_due_s[k] - SPAWN_EPS_S))  # the second whose step creates it
            limit_at = math.ceil(self._limit[k])  # the first tick at or past the limit
            stop = max(now + DT_S, limit_at) if limit_at <= spawn_at else spawn_at
            if stop > now:
                self._engine.empty_seconds(k, stop - now)
                self._time[k] = stop
            if limit_at > spawn_at:
                go.append(k)
        return np.asarray(go, dtype=np.int64)

    def _due(self, k: int) -> np.ndarray:
        """Environment k's flights whose spawn time has come (env.py: spawn_time <= now + 1e-9)."""
        return self._f_exists[k] & ~self._f_spawned[k] & (self._f_spawn_s[k] <= self._time[k] + SPAWN_EPS_S)

    def _spawn(self, k: int, due_flights: np.ndarray, occupied_m: np.ndarray) -> None:
        """env.py's _spawn_due: the due flights, in plan order, that `engine.clear_to_spawn` lets go among the
        aircraft ``occupied_m`` (east/north m) spawn; the others wait. Under plugin_replay each is recorded as the
        plugin's create hook records it: its desired CAS is the CAS it is created with."""
        plan = self.plans[k]
        for f in due_flights[clear_to_spawn(self._f_xy0[k, due_flights], occupied_m)].tolist():
            s = int(self._n_created[k])
            self._n_created[k] += 1
            self._f_spawned[k, f] = True
            self._cs[k * self.n_slots + s] = plan.flights[f].callsign
            self._lat[k, s], self._lon[k, s] = self._f_lat0[k, f], self._f_lon0[k, f]
            self._hdg[k, s], self._tas[k, s] = self._f_hdg0[k, f], self._f_tas0[k, f]
            self._cas[k, s] = self._selspd[k, s] = self._f_cas0[k, f]
            self._wplat[k, s], self._wplon[k, s] = self._f_wplat[k, f], self._f_wplon[k, f]
            for dst, src in zip(self._leg, self._f_leg, strict=True):
                dst[k, s] = src[k, f]
            for dst, src in zip(self._route, self._f_route, strict=True):
                dst[k, s] = src[k, f]
            self._nwp[k, s], self._iact[k, s] = self._f_nwp[k, f], 0
            self._turndist[k, s] = self._f_turndist[k, f]
            self._aptrk[k, s] = self._f_hdg0[k, f]  # Autopilot.create: trk = the CRE heading
            self._active[k, s] = self._lnav[k, s] = True
            if self.plugin_replay:
                self._engine.record(k * self.n_slots + s, self._selspd[k, s])
        left = self._f_exists[k] & ~self._f_spawned[k]
        self._next_due_s[k] = self._f_spawn_s[k][left].min() if left.any() else np.inf

    def _fly(self, sub) -> None:
        """Traffic.update of the aircraft in the air in ``sub`` (a slice of all environments, or indices)."""
        # Only the slots in the air (about a sixth of them in the training sector): flying every slot, empty ones
        # harmlessly, saves the gathers at a few environments and costs far more at many (docs/performance.md).
        n_s = self.n_slots
        envs = self._all if isinstance(sub, slice) else sub
        flat = (envs[:, None] * n_s + np.arange(n_s))[self._active[envs]]  # env-major
        if self._any_routed:
            routed = self._routed[flat // n_s]
            if routed.any():
                self._fly_routes(flat[routed])
                flat = flat[~routed]
        env_of = flat // n_s
        state = (self._lat, self._lon, self._hdg, self._tas, self._lnav, self._selspd)
        out = fly_second(*(a.ravel()[flat] for a in state), Leg(*(a.ravel()[flat] for a in self._leg)),
                         Atmosphere(*(a.ravel()[env_of] for a in self._atm)))
        for a, value in zip((self._lat, self._lon, self._hdg, self._tas, self._cas, self._lnav), out[:6],
                            strict=True):
            a.ravel()[flat] = value
        self._vel[flat, 0], self._vel[flat, 1] = out.gse_mps, out.gsn_mps

    def _fly_routes(self, flat: np.ndarray) -> None:
        """Traffic.update of the aircraft ``flat`` (flat slots) along multi-waypoint routes."""
        env_of = flat // self.n_slots
        n_w = MAX_ROUTE_WAYPOINTS
        iact = self._iact.ravel()[flat]
        route = Route(*(a.reshape(-1, n_w)[flat] for a in self._route), self._nwp.ravel()[flat], iact,
                      self._leg.legdir_deg.ravel()[flat], self._turndist.ravel()[flat])
        state = (self._lat, self._lon, self._hdg, self._tas, self._lnav, self._aptrk, self._selspd)
        out, aptrk, route = fly_route_second(*(a.ravel()[flat] for a in state), route,
                                             Atmosphere(*(a.ravel()[env_of] for a in self._atm)))
        for a, value in zip((self._lat, self._lon, self._hdg, self._tas, self._cas, self._lnav), out[:6],
                            strict=True):
            a.ravel()[flat] = value
        self._aptrk.ravel()[flat] = aptrk
        self._vel[flat, 0], self._vel[flat, 1] = out.gse_mps, out.gsn_mps
        moved = np.flatnonzero(route.iactwp != iact)
        if moved.size:  # the next waypoint is active: its leg direction and turn distance, its terms for qdr
            f, w = flat[moved], route.iactwp[moved]
            self._iact.ravel()[f] = w
            self._turndist.ravel()[f] = route.turndist_m[moved]
            wplat, wplon = self._route[0].reshape(-1, n_w)[f, w], self._route[1].reshape(-1, n_w)[f, w]
            self._wplat.ravel()[f], self._wplon.ravel()[f] = wplat, wplon
            wplat_rad = np.radians(wplat)
            active = Leg(np.radians(wplon), np.cos(wplat_rad), np.sin(wplat_rad), route.legdir_deg[moved])
            for a, value in zip(self._leg, active, strict=True):
                a.ravel()[f] = value

    # --- the episode engine's second, every environment at once ---------------------------------------------
    def _tick(self, sub, envs: np.ndarray, with_reward: bool) -> None:
        """The engine's second for the environments ``envs`` (= ``sub``): records, metrics, reward, removals."""
        n_s = self.n_slots
        self._geometry = None
        act = self._active[sub]
        if not act.any():
            self._engine.empty_seconds(sub, DT_S)
            return
        # env-major, creation order
        flat = np.flatnonzero(act) if envs.size == self.n_envs else (envs[:, None] * n_s + np.arange(n_s))[act]
        env_of = flat // n_s
        lat, lon = self._lat.ravel()[flat], self._lon.ravel()[flat]
        if self.plugin_replay:
            pos, vel = self._view(sub, flat, env_of, lat, lon)
        else:
            clat, clon = self._centre or (self._clat.ravel()[env_of], self._clon.ravel()[env_of])
            east, north = geo.latlon_to_enu(lat, lon, clat, clon)
            pos, vel = np.stack([east, north], axis=1), self._vel[flat]
        self._pos[flat] = pos
        alt = self._alt.ravel()[flat]

        def route_m(rows: np.ndarray) -> np.ndarray:
            """The route left of rows ``rows`` (sim.route_remaining_m)."""
            f = flat[rows]
            if self._any_routed:
                n_w = MAX_ROUTE_WAYPOINTS
                return route_remaining_m(self._lat.ravel()[f], self._lon.ravel()[f], self._route[0].reshape(-1, n_w)[f],
                                         self._route[1].reshape(-1, n_w)[f], self._iact.ravel()[f],
                                         self._nwp.ravel()[f])
            return to_end_m(rows)  # one waypoint each: route_remaining_m's first leg alone, the same bits

        def to_end_m(rows: np.ndarray) -> np.ndarray:
            """The distance to the active waypoint of rows ``rows``: their last one when LNAV has gone off."""
            f = flat[rows]
            return _remaining_m(self._wplat.ravel()[f], self._wplon.ravel()[f], self._lat.ravel()[f],
                                self._lon.ravel()[f])

        # The geometry once for metrics, reward and the next batch's features; each environment's own pairs only.
        pairs = metrics.pairwise_groups(pos, vel, alt, env_of)
        # LNAV goes off only past the last waypoint here, and every flight has a route: no n_wp, active_wp.
        sky = Sky(flat, env_of, self._time, self._cas.ravel()[flat], self._tas.ravel()[flat], _SPEED_SPAN_MPS,
                  self._lnav.ravel()[flat])
        second = self._engine.second(sky, pairs, alt, stepped=sub, route_m=route_m, to_end_m=to_end_m,
                                     with_reward=with_reward)
        if with_reward:
            self._reward.ravel()[flat] = second.reward
            self._in_nmac.ravel()[flat] = second.in_nmac
        gone = second.gone
        if gone.size:
            for r in gone.tolist():
                k = int(env_of[r])
                self.removals.append((k, self._cs[flat[r]], REMOVAL_CAUSES[second.cause[r] - 1], float(self._time[k])))
            self._active.ravel()[flat[gone]] = False
            self._removed.ravel()[flat[gone]] = True
        if envs.size == self.n_envs:
            self._geometry = (np.delete(flat, gone), pairs.subset(second.cause == 0)) if gone.size else (flat, pairs)

    def _view(self, sub, flat: np.ndarray, env_of: np.ndarray, lat: np.ndarray, lon: np.ndarray):
        """The plugin's local view of the aircraft ``flat`` (positions, velocities; headings into _view_hdg).
        Its centre is fixed at an episode's first tick with aircraft: their mean position (sim.snapshot's)."""
        unset = np.flatnonzero(np.isnan(self._view_centre[sub][:, 0]))
        if unset.size:
            envs = self._all[sub][unset]
            for k in envs[self._active[envs].any(axis=1)].tolist():
                slots = np.flatnonzero(self._active[k])
                self._view_centre[k] = float(self._lat[k, slots].mean()), float(self._lon[k, slots].mean())
        centre = self._view_centre[env_of]
        pos, vel, self._view_hdg[flat] = plugin_view(lat, lon, self._vel[flat], self._hdg.ravel()[flat],
                                                     centre[:, 0], centre[:, 1])
        self._view_vel[flat] = vel
        return pos, vel

    def _episode_row(self, k: int) -> dict:
        """The metrics row of environment k's episode (`metrics.EpisodeSums.as_row`)."""
        return self._engine.metrics.as_row(k)

    # --- batch --------------------------------------------------------------------------------------
    def _batch(self) -> Batch:
        """Every aircraft in the air, one row each, env-major in BlueSky's row order (creation order)."""
        flat, own, intr, mask = self._observe(self._all)
        self._rows = flat
        env_of = flat // self.n_slots
        return Batch(own, intr, mask, env_of, self._episode[env_of], [self._cs[f] for f in flat.tolist()])

    def _final(self, slots: np.ndarray) -> Batch:
        """VecStep.final: the last observation of the truncated rows ``slots`` (flat, batch order), padded as
        VectorEnv pads their environments' ticks."""
        envs = np.unique(slots // self.n_slots)
        flat, own, intr, mask = self._observe(envs)
        pick = np.searchsorted(flat, slots)
        env_of = slots // self.n_slots
        return Batch(own[pick], intr[pick], mask[pick], env_of, self._episode[env_of],
                     [self._cs[f] for f in slots.tolist()])

    def _observe(self, envs: np.ndarray):
        """(flat slots, ownship, intruders, mask) of every aircraft in the air in ``envs``, intruders padded
        to the largest count among those environments."""
        if envs.size == self.n_envs:
            flat = np.flatnonzero(self._active.ravel())
        else:
            flat = (envs[:, None] * self.n_slots + np.arange(self.n_slots))[self._active[envs]]
        if self._geometry is not None and np.array_equal(self._geometry[0], flat):
            pairs = self._geometry[1]
        else:  # environments that started an episode since the last tick of them all: their positions now
            vel = self._view_vel if self.plugin_replay else self._vel
            pairs = metrics.pairwise_groups(self._pos[flat], vel[flat], self._alt.ravel()[flat], flat // self.n_slots)
        cas, desired = self._cas.ravel()[flat], self._engine.desired_cas_mps[flat]
        hdg = self._view_hdg if self.plugin_replay else self._hdg.ravel()
        obs = features.observe_pairs(pairs, hdg[flat], features.ownship_columns(cas, cas - desired),
                                     self.config.rules.screen, alt_m=self._alt.ravel()[flat])
        return flat, obs.ownship, obs.intruders, obs.mask


_NOWHERE = np.zeros((0, 2))  # no aircraft in the sky to keep a spawn point clear of


def _empty_batch() -> Batch:
    return Batch(np.zeros((0, OWNSHIP_DIM), np.float32), np.zeros((0, 0, INTRUDER_DIM), np.float32),
                 np.zeros((0, 0), bool), np.zeros(0, np.int64), np.zeros(0, np.int64), [])


def _remaining_m(wplat_deg, wplon_deg, lat_deg, lon_deg):
    """sim.route_remaining_m for one waypoint left: its distance on the local plane at the aircraft."""
    east, north = geo.latlon_to_enu(wplat_deg, wplon_deg, lat_deg, lon_deg)
    return np.hypot(east, north)


def _plan_name(plan: airspace.EpisodePlan) -> str:
    return f"plan (case {plan.case!r}, seed {plan.seed}, index {plan.index})"


def check_flyable(plan: airspace.EpisodePlan) -> None:
    """Raise ValueError, naming the flight and why, unless this backend flies ``plan`` as BlueSky does: EC35s,
    routes of at most MAX_ROUTE_WAYPOINTS waypoints after the spawn point, finite numbers. (The number of flights
    is the environment's to check: it holds its case's MAX_AIRCRAFT.)"""
    for f in plan.flights:
        where = f"{_plan_name(plan)}, flight {f.callsign}"
        if f.actype != ACTYPE:
            raise ValueError(f"{where}: aircraft type {f.actype!r}; the fast backend flies the OpenAP {ACTYPE} "
                             "only (its speed envelope and acceleration): fly this plan on BlueSky")
        if len(f.waypoints_m) - 1 > MAX_ROUTE_WAYPOINTS:
            raise ValueError(f"{where}: a route of {len(f.waypoints_m) - 1} waypoints after the spawn point; the "
                             f"fast backend flies at most {MAX_ROUTE_WAYPOINTS}: fly this plan on BlueSky")
        if not (np.isfinite(f.waypoints_m).all() and math.isfinite(f.spawn_time_s)
                and math.isfinite(f.desired_cas_mps)):
            raise ValueError(f"{where}: a waypoint, spawn time or desired CAS that is not a finite number")


def _check_supported(config: EnvConfig) -> None:
    if config.case not in SUPPORTED_CASES:
        raise ValueError(f"the fast backend simulates cases {', '.join(SUPPORTED_CASES)}, not case "
                         f"{config.case!r}: run it on BlueSky (marl_sa.envs.vector.VectorEnv)")
    st = config.settings
    if st.dt_s != DT_S:
        raise ValueError(f"the fast backend steps {DT_S:g} s, as the paper's agents act; got settings.dt_s={st.dt_s}")
    if st.reso.upper() != "OFF":
        raise ValueError(f"the fast backend has no BlueSky conflict resolution (settings.reso={st.reso!r}): "
                         "use the BlueSky VectorEnv for resolution baselines")
