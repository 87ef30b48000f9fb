"""Route geometry and spawn plans for the paper's training sector and evaluation cases a, b, c.

Everything here is pure numpy: positions are east/north metres relative to the sector centre, times are
seconds from the start of the episode, speeds are CAS in m/s, and all randomness comes from the
``numpy.random.Generator`` passed in. ``to_scn`` turns a plan into a plain BlueSky scenario file.

Where the paper (section "Training Environment", figures training-environment and evaluation-scenarios,
table spawning-details) is vague, this module decides as follows.

Sector
    A circle of radius 30 NM about (0 deg N, 0 deg E), one flight level for everyone (``ALT_M``). Every
    route starts and ends on the boundary circle, so aircraft spawn 30 NM from the centre and their
    destination is 30 NM from the centre.

Training (two crossing routes)
    The text says the two routes "intersect at a central point" and "extend over a fixed distance", the
    figure draws two diameters; its caption's "endpoints uniformly sampled within a circle" is read as
    "on the circle", so each route is a diameter, 60 NM long, through the centre. Route 0's axis lies at a
    random rotation U[0, 360) deg (counter-clockwise from east), route 1's axis at theta further. The
    intersection angle theta ~ U[0, 180] deg, conditioned on every pair of the four endpoints being at
    least 5 NM apart: neighbouring endpoints subtend theta and 180 - theta, so the rule is
    min(theta, 180 - theta) >= 2 asin(2.5 / 30) = 9.56 deg, and theta is drawn uniformly from
    [9.56, 170.44] deg (the same distribution as rejecting draws from U[0, 180]). Each route is flown in
    one direction, chosen per route by a fair coin (not per aircraft: aircraft on one route never meet
    head-on). Waypoints: [entry, exit].

Case a (three routes merging)
    Read off the paper's figure: the merge point is the sector centre; the outbound leg runs from the
    centre to the boundary (30 NM); the three inbound legs start on the boundary opposite the outbound
    leg, straight behind it and 45 deg either side of that (the figure's endpoints are at 43.7 and 45.6
    deg), each 30 NM long. The whole is rotated by U[0, 360) deg. Waypoints of each inbound route:
    [entry, merge point, exit]; all three share the outbound leg.

Case b (merge plus a downstream four-way intersection)
    Case a plus a fourth route that crosses the outbound leg at right angles halfway along it, 15 NM
    downstream of the merge point (the figure draws it at 0.50 of the leg, perpendicular). It is the chord
    of the sector through that point, 2 sqrt(30^2 - 15^2) = 51.96 NM long, endpoints on the boundary, and
    is flown from the right of outbound traffic to its left (south to north when the outbound leg points
    east), as the figure's arrows show. Rotated with the rest.

Case c (unstructured)
    Each aircraft flies its own route: a boundary point uniform on the circle, one interior waypoint
    uniform over the disc's area, and a destination uniform on the boundary arc that is at least 5 NM
    (chord) from the spawn point, the training sector's endpoint rule, so no route ends where it started.
    No rotation is drawn: the draws are already isotropic. No limit on the turn at the interior waypoint:
    the paper notes some of these episodes need hovering to be solved.

Traffic
    N ~ U{1..20} (training, a, b) or U{1..10} (c), uniform over the integers. In training, a and b every
    aircraft picks one of the routes uniformly (2, 3 or 4 routes). "Spacing" is the time between
    consecutive spawns on the same route: the first aircraft of a route spawns U(0, 60) s after the
    start (so the two streams of a sector are not synchronised by construction), each later one
    U(60, 1200) s after its predecessor on that route. In case c, where every route carries one aircraft,
    spacing is between consecutive spawns anywhere in the sector, the first at U(0, 60) s; its spawn
    point is also redrawn until every aircraft already in the sector is, flying its plan at its desired
    speed, at least ``C_SPAWN_CLEARANCE_M`` (1 NM, what 60 s of in-trail spacing gives at 60 kt) from it.
    With these rules no two aircraft spawn within 1 NM of each other in a nominal flight: on one route the
    predecessor has flown at least 60 s at 60 kt or more, and the spawn points of different routes are at
    least 5 NM from every other route's endpoints, the only places where routes touch the boundary.
    Aircraft that hover near their spawn point can still be caught up by the next spawn: an environment
    that lets aircraft stop must check this at spawn time. Spawn times are whole centiseconds (the
    resolution of a ``.scn`` time stamp), so a plan and its file agree exactly.
    Desired CAS ~ U(60, 120) kt per aircraft (training, c) or exactly 110 kt (a, b).
    Callsigns AC000, AC001, ... are given in spawn order, so the set of possible agents of a case is
    ``possible_callsigns(case)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from marl_sa.core.geo import bearing_deg, enu_to_latlon
from marl_sa.core.units import FT_TO_M, KT_TO_MPS, NM_TO_M

GENERATOR_VERSION = 1  # bump whenever the same (case, seed, index) would give a different plan
CASES = ("training", "a", "b", "c")

SECTOR_RADIUS_M = 30.0 * NM_TO_M
# The paper flies everyone at one altitude and does not say which. 1500 ft is a typical cruise height for
# urban/regional air mobility, low enough that TAS is within 2.5 % of CAS (so route times computed from CAS
# are close), and well clear of the ground for BlueSky's performance model.
ALT_M = 1500.0 * FT_TO_M
# The cases evaluated with the paper's early termination of aircraft stopped in LoS (EpisodeRules.
# remove_stopped_in_los): case (c), whose random intermediate waypoints can make an episode infeasible
# without hovering.
EARLY_TERMINATION_CASES = ("c",)
DEFAULT_ACTYPE = "EC35"  # OpenAP Eurocopter EC135: measured able to hover in BlueSky 1.1.1

MIN_ENDPOINT_SEPARATION_M = 5.0 * NM_TO_M
SPACING_S = (60.0, 1200.0)  # between consecutive spawns on one route (c: in the sector)
FIRST_SPAWN_S = (0.0, 60.0)  # first spawn of each route (c: of the sector)
CAS_RANGE_MPS = (60.0 * KT_TO_MPS, 120.0 * KT_TO_MPS)
STRUCTURED_CAS_MPS = 110.0 * KT_TO_MPS
MAX_AIRCRAFT = {"training": 20, "a": 20, "b": 20, "c": 10}

MERGE_INBOUND_OFFSETS_DEG = (-45.0, 0.0, 45.0)  # inbound legs' directions relative to the outbound leg
CROSSING_FRACTION = 0.5  # case b: where along the outbound leg the crossing route cuts it
CROSSING_ANGLE_DEG = 90.0  # case b: crossing route's track relative to the outbound leg, counter-clockwise
C_SPAWN_CLEARANCE_M = 1.0 * NM_TO_M
C_MAX_SPAWN_DRAWS = 1000  # a spawn point is rejected with probability below 0.02: 1000 draws never all fail

TIME_RESOLUTION_S = 0.01  # a .scn time stamp has centiseconds
_CS_PER_S = 100

# Half-angle subtended by a 5 NM chord: endpoints closer in angle than twice this are closer than 5 NM.
_MIN_ENDPOINT_ANGLE_RAD = 2.0 * math.asin(MIN_ENDPOINT_SEPARATION_M / (2.0 * SECTOR_RADIUS_M))
_CASE_SEED_TAG = {case: i for i, case in enumerate(CASES)}


def _readonly(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Flight:
    """One aircraft of an episode.

    ``waypoints_m`` (W, 2) east/north in m from the sector centre: row 0 is the spawn point, the last row
    the destination. ``spawn_time_s`` is seconds from the episode start; ``desired_cas_mps`` the CAS it
    should hold. Compared by identity (it holds an array).
    """

    callsign: str
    spawn_time_s: float
    waypoints_m: np.ndarray
    desired_cas_mps: float
    actype: str = DEFAULT_ACTYPE
    route_index: int = 0

    def __post_init__(self):
        object.__setattr__(self, "waypoints_m", _readonly(self.waypoints_m))
        if self.waypoints_m.ndim != 2 or self.waypoints_m.shape[1] != 2 or len(self.waypoints_m) < 2:
            raise ValueError(f"waypoints_m must have shape (W>=2, 2), got {self.waypoints_m.shape}")

    @property
    def route_length_m(self) -> float:
        return float(np.hypot(*np.diff(self.waypoints_m, axis=0).T).sum())

    @property
    def nominal_duration_s(self) -> float:
        """Time from spawn to destination flying the route at the desired CAS as ground speed."""
        return self.route_length_m / self.desired_cas_mps

    def nominal_position_m(self, t_s: float) -> np.ndarray:
        """Position (2,) at time ``t_s`` flying the polyline at the desired CAS; clamped to the ends."""
        s_m = (t_s - self.spawn_time_s) * self.desired_cas_mps
        return point_along(self.waypoints_m, s_m)


@dataclass(frozen=True, eq=False)
class EpisodePlan:
    """Everything needed to replay one episode: sector, routes and the flights in spawn order.

    ``alt_m`` is one altitude for all flights. The paper flies a single altitude and never gives it; see
    ``ALT_M`` for why 1500 ft. ``routes`` are the route polylines (east/north m), for plotting: a flight's
    ``route_index`` indexes them. ``params`` holds the drawn geometry (rotation_deg, theta_deg, ...).
    The centre defaults to the equator and the prime meridian, where geo.py's east/north to lat/lon mapping
    matches BlueSky's kinematics almost exactly.
    """

    case: str
    seed: int
    index: int
    routes: tuple[np.ndarray, ...]
    flights: tuple[Flight, ...]
    centre_lat_deg: float = 0.0
    centre_lon_deg: float = 0.0
    alt_m: float = ALT_M
    sector_radius_m: float = SECTOR_RADIUS_M
    params: dict[str, float] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "routes", tuple(_readonly(r) for r in self.routes))
        object.__setattr__(self, "flights", tuple(sorted(self.flights, key=lambda f: f.spawn_time_s)))

    @property
    def callsigns(self) -> tuple[str, ...]:
        return tuple(f.callsign for f in self.flights)


def callsign(k: int) -> str:
    return f"AC{k:03d}"


def possible_callsigns(case: str) -> tuple[str, ...]:
    """Every callsign an episode of ``case`` can use (the RL environment's possible agents)."""
    _check_case(case)
    return tuple(callsign(k) for k in range(MAX_AIRCRAFT[case]))


def point_along(waypoints_m: np.ndarray, s_m: float) -> np.ndarray:
    """The point at arc length ``s_m`` along a polyline (W, 2), clamped to its ends."""
    seg = np.diff(waypoints_m, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate(([0.0], np.cumsum(seg_len)))
    if s_m <= 0.0:
        return waypoints_m[0].copy()
    if s_m >= cum[-1]:
        return waypoints_m[-1].copy()
    i = int(np.searchsorted(cum, s_m, side="right")) - 1
    frac = (s_m - cum[i]) / seg_len[i]
    return waypoints_m[i] + frac * seg[i]


def _on_circle(angle_rad, radius_m: float = SECTOR_RADIUS_M) -> np.ndarray:
    """Points on a circle at math angles (counter-clockwise from east): shape (..., 2)."""
    angle_rad = np.asarray(angle_rad, dtype=float)
    return radius_m * np.stack([np.cos(angle_rad), np.sin(angle_rad)], axis=-1)


def _rotate(points_m: np.ndarray, angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return points_m @ np.array([[c, s], [-s, c]])


def _to_cs(t_s) -> np.ndarray:
    return np.rint(np.asarray(t_s) * _CS_PER_S).astype(np.int64)


def _per_route_spawn_times_s(route_of: np.ndarray, n_routes: int, rng: np.random.Generator) -> np.ndarray:
    """Spawn times for aircraft assigned to routes: per-route streams with U(60, 1200) s spacing."""
    first_cs = _to_cs(rng.uniform(*FIRST_SPAWN_S, size=n_routes))
    gaps_cs = _to_cs(rng.uniform(*SPACING_S, size=len(route_of)))
    times_cs = np.empty(len(route_of), dtype=np.int64)
    for r in range(n_routes):
        on_r = np.flatnonzero(route_of == r)
        if on_r.size:
            # the first aircraft of a route takes the route offset, later ones add their own gap
            times_cs[on_r] = first_cs[r] + np.concatenate(([0], np.cumsum(gaps_cs[on_r[1:]])))
    return times_cs / _CS_PER_S


def _structured_plan(
    case: str,
    routes: list[np.ndarray],
    n_aircraft: int,
    cas_mps: np.ndarray,
    rng: np.random.Generator,
    seed: int,
    index: int,
    params: dict[str, float],
) -> EpisodePlan:
    route_of = rng.integers(0, len(routes), size=n_aircraft)
    times_s = _per_route_spawn_times_s(route_of, len(routes), rng)
    order = np.lexsort((route_of, times_s))  # by time; ties (different routes) by route
    flights = tuple(
        Flight(
            callsign=callsign(k),
            spawn_time_s=float(times_s[i]),
            waypoints_m=routes[route_of[i]],
            desired_cas_mps=float(cas_mps[i]),
            route_index=int(route_of[i]),
        )
        for k, i in enumerate(order)
    )
    params = {"n_aircraft": float(n_aircraft), **params}
    return EpisodePlan(case=case, seed=seed, index=index, routes=tuple(routes), flights=flights,
                       params=params)


def _n_aircraft(case: str, rng: np.random.Generator) -> int:
    return int(rng.integers(1, MAX_AIRCRAFT[case], endpoint=True))


def generate_training(rng: np.random.Generator, *, seed: int = 0, index: int = 0) -> EpisodePlan:
    """Two diameters of the 30 NM sector crossing at its centre at angle theta, each flown one way."""
    rotation = rng.uniform(0.0, 2.0 * math.pi)
    theta = rng.uniform(_MIN_ENDPOINT_ANGLE_RAD, math.pi - _MIN_ENDPOINT_ANGLE_RAD)
    reverse = rng.integers(0, 2, size=2).astype(bool)
    routes = []
    for axis, rev in zip((rotation, rotation + theta), reverse, strict=True):
        ends = _on_circle([axis, axis + math.pi])
        routes.append(ends[::-1] if rev else ends)
    n = _n_aircraft("training", rng)
    cas = rng.uniform(*CAS_RANGE_MPS, size=n)
    params = {"rotation_deg": math.degrees(rotation), "theta_deg": math.degrees(theta)}
    return _structured_plan("training", routes, n, cas, rng, seed, index, params)


def _merge_routes(rotation: float) -> list[np.ndarray]:
    """Case a's three inbound routes (entry, centre, exit), outbound leg along +east before rotation."""
    exit_m = _on_circle(0.0)
    centre = np.zeros(2)
    routes = []
    for offset_deg in MERGE_INBOUND_OFFSETS_DEG:
        entry_m = _on_circle(math.pi + math.radians(offset_deg))
        routes.append(_rotate(np.stack([entry_m, centre, exit_m]), rotation))
    return routes


def _crossing_route(rotation: float) -> np.ndarray:
    """Case b's crossing chord through the point CROSSING_FRACTION along the outbound leg."""
    cross_m = np.array([CROSSING_FRACTION * SECTOR_RADIUS_M, 0.0])
    track = np.array([math.cos(math.radians(CROSSING_ANGLE_DEG)), math.sin(math.radians(CROSSING_ANGLE_DEG))])
    # distance from the crossing point to the circle along +/- track: |c + u t| = R
    b = cross_m @ track
    half = math.sqrt(b * b - (cross_m @ cross_m - SECTOR_RADIUS_M**2))
    ends = np.stack([cross_m + (-b - half) * track, cross_m + (-b + half) * track])
    return _rotate(ends, rotation)


def generate_case_a(rng: np.random.Generator, *, seed: int = 0, index: int = 0) -> EpisodePlan:
    """Three inbound routes merging at the centre onto one outbound leg; rotated U[0, 360) deg."""
    rotation = rng.uniform(0.0, 2.0 * math.pi)
    n = _n_aircraft("a", rng)
    cas = np.full(n, STRUCTURED_CAS_MPS)
    return _structured_plan("a", _merge_routes(rotation), n, cas, rng, seed, index,
                            {"rotation_deg": math.degrees(rotation)})


def generate_case_b(rng: np.random.Generator, *, seed: int = 0, index: int = 0) -> EpisodePlan:
    """Case a plus a route crossing the outbound leg at right angles halfway along it; rotated."""
    rotation = rng.uniform(0.0, 2.0 * math.pi)
    n = _n_aircraft("b", rng)
    cas = np.full(n, STRUCTURED_CAS_MPS)
    routes = [*_merge_routes(rotation), _crossing_route(rotation)]
    return _structured_plan("b", routes, n, cas, rng, seed, index, {"rotation_deg": math.degrees(rotation)})


def generate_case_c(rng: np.random.Generator, *, seed: int = 0, index: int = 0) -> EpisodePlan:
    """One route per aircraft: boundary point, random interior waypoint, another boundary point."""
    n = _n_aircraft("c", rng)
    cas = rng.uniform(*CAS_RANGE_MPS, size=n)
    gaps_cs = _to_cs(rng.uniform(*SPACING_S, size=n))
    gaps_cs[0] = _to_cs(rng.uniform(*FIRST_SPAWN_S))
    times_s = np.cumsum(gaps_cs) / _CS_PER_S
    flights: list[Flight] = []
    for k in range(n):
        for _ in range(C_MAX_SPAWN_DRAWS):
            a_spawn = rng.uniform(0.0, 2.0 * math.pi)
            a_dest = a_spawn + rng.uniform(_MIN_ENDPOINT_ANGLE_RAD, 2.0 * math.pi - _MIN_ENDPOINT_ANGLE_RAD)
            r_mid = SECTOR_RADIUS_M * math.sqrt(rng.uniform())
            mid = _on_circle(rng.uniform(0.0, 2.0 * math.pi), r_mid)
            spawn = _on_circle(a_spawn)
            if all(
                np.hypot(*(f.nominal_position_m(times_s[k]) - spawn)) >= C_SPAWN_CLEARANCE_M
                for f in flights
                if times_s[k] < f.spawn_time_s + f.nominal_duration_s
            ):
                break
        else:
            raise RuntimeError(f"case c: no clear spawn point for aircraft {k} in {C_MAX_SPAWN_DRAWS} draws")
        flights.append(
            Flight(
                callsign=callsign(k),
                spawn_time_s=float(times_s[k]),
                waypoints_m=np.stack([spawn, mid, _on_circle(a_dest)]),
                desired_cas_mps=float(cas[k]),
                route_index=k,
            )
        )
    return EpisodePlan(case="c", seed=seed, index=index, routes=tuple(f.waypoints_m for f in flights),
                       flights=tuple(flights), params={"n_aircraft": float(n)})


_GENERATORS = {
    "training": generate_training,
    "a": generate_case_a,
    "b": generate_case_b,
    "c": generate_case_c,
}


def _check_case(case: str) -> None:
    if case not in _GENERATORS:
        raise ValueError(f"unknown case {case!r}: expected one of {', '.join(CASES)}")


def generate(case: str, rng: np.random.Generator, *, seed: int = 0, index: int = 0) -> EpisodePlan:
    """One episode of ``case`` ("training", "a", "b", "c") drawn from ``rng``.

    ``seed`` and ``index`` are only recorded in the plan (and the .scn header); the draws come from ``rng``.
    """
    _check_case(case)
    return _GENERATORS[case](rng, seed=seed, index=index)


def episode_rng(case: str, seed: int, index: int) -> np.random.Generator:
    """The generator of episode ``index`` of the set (case, seed): independent across cases and indices."""
    _check_case(case)
    return np.random.default_rng(np.random.SeedSequence([seed, _CASE_SEED_TAG[case], index]))


def plan_episode(case: str, seed: int, index: int) -> EpisodePlan:
    """Episode ``index`` of the set (case, seed), as ``python -m marl_sa.scenarios`` writes it."""
    return generate(case, episode_rng(case, seed, index), seed=seed, index=index)


def scn_filename(case: str, seed: int, index: int) -> str:
    return f"{case}_{seed}_{index}.scn"


def expected_duration_s(plan: EpisodePlan) -> float:
    """A time-limit hint: last spawn plus the longest route flown at the slowest desired CAS."""
    if not plan.flights:
        return 0.0
    longest_m = max(f.route_length_m for f in plan.flights)
    slowest_mps = min(f.desired_cas_mps for f in plan.flights)
    return plan.flights[-1].spawn_time_s + longest_m / slowest_mps


def nominal_density(plan: EpisodePlan) -> int:
    """Most flights in the sector at once if each flew its whole route at its desired CAS from its spawn time.

    A property of the scenario alone, the same for every policy: the evaluation bins episodes by it, so that a
    bin holds the same episodes in every policy's column. A flight that arrives as another spawns is counted
    out first."""
    events = sorted([(f.spawn_time_s, 1) for f in plan.flights]
                    + [(f.spawn_time_s + f.route_length_m / f.desired_cas_mps, -1) for f in plan.flights])
    most = now = 0
    for _, step in events:
        now += step
        most = max(most, now)
    return most


def _timestamp(t_s: float) -> str:
    cs = int(_to_cs(t_s))
    s, cs = divmod(cs, _CS_PER_S)
    m, s = divmod(s, 60)
    h, m = divmod(m, 60)
    return f"{h:02d}:{m:02d}:{s:02d}.{cs:02d}>"


def flight_commands(plan: EpisodePlan, f: Flight) -> list[str]:
    """The plain BlueSky commands that create ``f`` on its route, as a .scn file and the env issue them.

    CRE takes altitude in ft and CAS in kt; ADDWPT gives only lat/lon, so the aircraft keeps its CAS.
    """
    lat, lon = enu_to_latlon(f.waypoints_m[:, 0], f.waypoints_m[:, 1], plan.centre_lat_deg, plan.centre_lon_deg)
    hdg = float(bearing_deg(*(f.waypoints_m[1] - f.waypoints_m[0])))
    cmds = [f"CRE {f.callsign} {f.actype} {lat[0]:.8f} {lon[0]:.8f} {hdg:.4f} "
            f"{plan.alt_m / FT_TO_M:.2f} {f.desired_cas_mps / KT_TO_MPS:.4f}"]
    cmds += [f"ADDWPT {f.callsign} {la:.8f} {lo:.8f}" for la, lo in zip(lat[1:], lon[1:], strict=True)]
    cmds += [f"LNAV {f.callsign} ON", f"VNAV {f.callsign} OFF"]
    return cmds


def to_scn(plan: EpisodePlan) -> str:
    """A plain BlueSky scenario of ``plan``: metadata comments, then CRE/ADDWPT/LNAV at the spawn times.

    CRE takes altitude in ft and CAS in kt; ADDWPT gives only lat/lon, so each aircraft keeps its CAS.
    Simulator settings (DT, ASAS, ...) are left to whoever replays the file.
    """
    header = {
        "case": plan.case,
        "seed": plan.seed,
        "index": plan.index,
        "generator": f"marl_sa.airspace {GENERATOR_VERSION}",
        "centre_lat_deg": plan.centre_lat_deg,
        "centre_lon_deg": plan.centre_lon_deg,
        "alt_ft": round(plan.alt_m / FT_TO_M, 6),
        "sector_radius_nm": round(plan.sector_radius_m / NM_TO_M, 6),
    }
    for key, value in plan.params.items():
        header[key] = int(value) if key == "n_aircraft" else f"{value:.6f}"
    lines = ["# marl-sa scenario, replay in stock BlueSky with IC <file>; the harness sets DT, ASAS etc."]
    lines += [f"# {key}: {value}" for key, value in header.items()]
    for f in plan.flights:
        ts = _timestamp(f.spawn_time_s)
        lines += [ts + cmd for cmd in flight_commands(plan, f)]
    return "\n".join(lines) + "\n"


def parse_scn_header(text: str) -> dict:
    """Read the metadata comments of a file written by ``to_scn``.

    Returns ``case`` (str), ``seed``, ``index``, ``generator_version`` (int) and the other header entries
    (floats where they parse as numbers). Raises ValueError for a file that is not one of ours.
    """
    meta: dict = {}
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            continue
        if not line.startswith("#"):
            break
        key, sep, value = line[1:].partition(":")
        if sep and key.strip() and " " not in key.strip():
            meta[key.strip()] = value.strip()
    missing = [k for k in ("case", "seed", "index", "generator") if k not in meta]
    if missing:
        raise ValueError(f"not a marl-sa scenario: header lacks {', '.join(missing)}")
    out: dict = {}
    for key, value in meta.items():
        if key == "case":
            out[key] = value
        elif key in ("seed", "index", "n_aircraft"):
            out[key] = int(value)
        elif key == "generator":
            out["generator_version"] = int(value.split()[-1])
        else:
            try:
                out[key] = float(value)
            except ValueError:
                out[key] = value
    return out
