"""The one owner of ``bluesky`` in marl_sa.

BlueSky is a process-wide singleton (``bs.traf``, ``bs.sim`` and ``bs.stack`` are module globals), so
this module is written as functions over that singleton plus a small :class:`Simulation` handle for
processes that own their simulation (an environment worker, an evaluation worker, a test).

The read and write functions (:func:`snapshot`, :func:`set_cas_targets`, :func:`delete`, ...) also
serve the MARLSA plugin, which runs inside somebody else's BlueSky (the GUI, the headless server): it
imports them rather than reading ``bs.traf`` itself, so there is one definition of the state.

Everything returned is plain numpy in SI: m, m/s, s, degrees for headings and lat/lon.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import fcntl
import importlib.metadata
import io
import os
import shutil
import sys
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from marl_sa import resources
from marl_sa.core import geo
from marl_sa.core.engine import outside_mach_band
from marl_sa.core.snapshot import Snapshot
from marl_sa.core.units import FT_TO_M, NM_TO_M

PLUGIN_DIR = resources.plugin_dir()
DEFAULT_WORKDIR = Path(os.environ.get("MARL_SA_BLUESKY_DIR", Path.cwd() / ".bluesky"))

_bs = None  # the bluesky module once this process initialised or joined it
# A Simulation made with ``hold=`` has this process's BlueSky to itself until it releases it: no other
# Simulation may be made meanwhile, and it may only be made where no other one ever was (a process has one
# simulation, so two users of it would step each other's traffic). The guard is at Simulation() and
# attach(); the module functions below serve whoever made the simulation.
_holder: str | None = None
_shared = False  # a Simulation without ``hold`` was made in this process, or a BlueSky joined (attach)
_messages: deque = deque(maxlen=1000)  # ECHO replies, captured in detached mode


class BlueSkyError(RuntimeError):
    """BlueSky refused a command or is not initialised; the message says what to do."""


def _require():
    if _bs is None:
        raise BlueSkyError("BlueSky is not initialised in this process: call marl_sa.adapter.sim.init() first")
    return _bs


def prepare_workdir(workdir: str | os.PathLike = DEFAULT_WORKDIR) -> Path:
    """Create a BlueSky workdir whose ``plugins/`` finds this project's plugin.

    BlueSky finds plugins in ``<workdir>/plugins`` and writes its cache, output and a copy of its
    settings under the workdir; keeping all of that in one folder of ours keeps it out of the repo
    and out of ``~/bluesky``. ``plugins/`` becomes a link to the repo's plugin folder; where it already
    is a folder of the user's (BlueSky creates an empty one on its first start), our plugin files are
    linked into it instead, so an existing workdir works too.
    """
    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    link = workdir / "plugins"
    if link.is_dir() and not link.is_symlink() and not any(link.iterdir()):
        with contextlib.suppress(OSError):  # another worker may have filled or replaced it
            link.rmdir()
    if not link.exists():
        try:
            link.symlink_to(PLUGIN_DIR, target_is_directory=True)
        except FileExistsError:  # another worker made it first
            pass
        except OSError:  # no symlinks here: copy the (small) plugin folder instead
            shutil.copytree(PLUGIN_DIR, link, dirs_exist_ok=True)
    if link.resolve() != PLUGIN_DIR:
        for src in PLUGIN_DIR.glob("*.py"):
            dst = link / src.name
            if not dst.exists():
                try:
                    dst.symlink_to(src)
                except FileExistsError:
                    pass
                except OSError:
                    shutil.copy2(src, dst)
    return workdir


def write_settings(workdir: str | os.PathLike, plugins: Sequence[str] = ("MARLSA",),
                   ports: tuple[int, int] | None = None) -> Path:
    """Write ``<workdir>/settings.cfg``: BlueSky's defaults with ``plugins`` enabled at start-up.

    This is what makes ``bluesky --headless --workdir DIR`` (and BlueSky's GUI) start with MARLSA loaded:
    the server passes ``--workdir`` on to every simulation node it spawns, and each node loads the
    ``enabled_plugins`` of that workdir's settings. ``ports`` (recv, send) replaces BlueSky's 11000/11001,
    for a server beside another one. A settings.cfg already there is updated in place, keeping the rest.
    """
    from importlib.resources import files

    workdir = Path(workdir)
    cfg = workdir / "settings.cfg"
    text = cfg.read_text() if cfg.exists() else files("bluesky.resources").joinpath("default.cfg").read_text()
    enabled = ["area", "datafeed"]
    kept = []
    for line in text.splitlines():
        key = line.split("=", 1)[0].strip()
        if key == "enabled_plugins":
            with contextlib.suppress(ValueError, SyntaxError):
                enabled = [str(p) for p in ast.literal_eval(line.split("=", 1)[1].strip())]
            continue
        if ports is not None and key in ("recv_port", "send_port"):
            continue
        kept.append(line)
    for name in plugins:
        if name.upper() not in (p.upper() for p in enabled):
            enabled.append(name.lower())
    kept.append(f"enabled_plugins = {enabled!r}")
    if ports is not None:
        kept += [f"recv_port = {int(ports[0])}", f"send_port = {int(ports[1])}"]
    cfg.write_text("\n".join(kept) + "\n")
    return cfg


def init(workdir: str | os.PathLike | None = None, *, verbose: bool = False, plugins: Sequence[str] = ("MARLSA",)):
    """Start BlueSky detached (no networking) in ``workdir`` and load ``plugins``; once per process.

    BlueSky prints its navdata and settings chatter on stdout; it is swallowed unless ``verbose``.
    Stack replies (ECHO) are captured and returned by :func:`take_messages`.
    """
    global _bs
    if _bs is not None:
        return _bs
    workdir = prepare_workdir(workdir or DEFAULT_WORKDIR)
    sink = io.StringIO()
    # The first init of a workdir builds its navdata cache; workers starting together must not race on it.
    # Once this BlueSky version has built it, BlueSky only reads the workdir: later starts run side by side.
    ready, version = workdir / ".init.ready", importlib.metadata.version("bluesky-simulator")
    with open(workdir / ".init.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        built = ready.is_file() and ready.read_text() == version
        if built:
            fcntl.flock(lock, fcntl.LOCK_UN)
        with contextlib.redirect_stdout(sys.stdout if verbose else sink):
            import bluesky as bs

            bs.init(mode="sim", detached=True, workdir=str(workdir))
        if not built:
            ready.write_text(version)
        fcntl.flock(lock, fcntl.LOCK_UN)
    _bs = bs
    bs.net.send = _capture
    from bluesky.core.plugin import Plugin

    wanted = [name.upper() for name in plugins if name.upper() not in Plugin.loaded_plugins]
    for name in wanted:
        bs.stack.stack(f"PLUGINS LOAD {name}")
    with contextlib.redirect_stdout(sys.stdout if verbose else sink):
        bs.sim.step()  # process the loads now, so that a failure shows here
    # A plugin BlueSky cannot find is forwarded to a (missing) GUI without a word: check the registry.
    missing = [name for name in wanted if name not in Plugin.loaded_plugins]
    if missing:
        found = sorted(Plugin.plugins)
        raise BlueSkyError(
            f"could not load BlueSky plugin(s) {missing} from {workdir / 'plugins'} (found: {found}); "
            f"messages: {' / '.join(take_messages()) or 'none'}; output: {sink.getvalue()[-2000:]}"
        )
    return bs


def attach():
    """Use the BlueSky this process runs: the one `init` started or `attach` joined before, else the one
    already running here (the plugin inside a GUI or headless node), which is then shared."""
    global _bs, _shared
    if _bs is not None:
        return _bs
    import bluesky as bs

    _bs, _shared = bs, True
    return bs


def _capture(topic, data="", to_group=b""):
    if topic == "ECHO" and isinstance(data, dict):
        _messages.append(str(data.get("text", "")))


def take_messages() -> list[str]:
    """ECHO replies since the last call (detached mode only)."""
    out = list(_messages)
    _messages.clear()
    return out


def stack(*commands: str) -> None:
    """Queue stack commands; BlueSky processes them at the start of the next step."""
    bs = _require()
    for cmd in commands:
        bs.stack.stack(cmd)


def time_s() -> float:
    return float(_require().sim.simt)


def _pairs(pairs: Iterable[tuple[str, str]]) -> tuple[tuple[str, str], ...]:
    # BlueSky lists each conflict once per ownship; keep each unordered pair once.
    return tuple(sorted({(a, b) if a < b else (b, a) for a, b in pairs}))


def snapshot(centre_lat_deg: float | None = None, centre_lon_deg: float | None = None) -> Snapshot:
    """Read every aircraft's state; positions are east/north of the given centre (default: their mean)."""
    bs = _require()
    traf = bs.traf
    n = traf.ntraf
    perf = traf.perf
    # One copy of the per-aircraft floats, one call rather than ten; each field is a contiguous row of it.
    floats = np.array((traf.lat[:n], traf.lon[:n], traf.alt[:n], traf.hdg[:n], traf.cas[:n], traf.tas[:n],
                       perf.vmin[:n], perf.vmax[:n], traf.gseast[:n], traf.gsnorth[:n]), dtype=float).reshape(10, n)
    lat, lon = floats[0], floats[1]
    if centre_lat_deg is None or centre_lon_deg is None:
        centre_lat_deg = float(lat.mean()) if n else 0.0
        centre_lon_deg = float(lon.mean()) if n else 0.0
    east, north = geo.latlon_to_enu(lat, lon, centre_lat_deg, centre_lon_deg)
    pos = np.empty((n, 2))  # np.stack costs several times these two copies at a few aircraft
    pos[:, 0], pos[:, 1] = east, north
    vel = floats[8:10].T.copy()  # (N, 2) C-ordered like pos
    # Route progress in one pass over BlueSky's route objects: (2, N) active waypoint, waypoint count.
    wp = np.fromiter((v for r in traf.ap.route for v in (r.iactwp, r.nwp)), dtype=np.int64, count=2 * n)
    wp = wp.reshape(n, 2).T
    cd = traf.cd
    return Snapshot(
        time_s=float(bs.sim.simt),
        callsigns=tuple(traf.id),
        actypes=tuple(traf.type),
        lat_deg=lat,
        lon_deg=lon,
        pos_m=pos,
        alt_m=floats[2],
        vel_mps=vel,
        heading_deg=floats[3],
        cas_mps=floats[4],
        tas_mps=floats[5],
        vmin_mps=floats[6],
        vmax_mps=floats[7],
        lnav=np.array(traf.swlnav[:n], dtype=bool),
        active_wp=wp[0],
        n_wp=wp[1],
        conf_pairs=_pairs(cd.confpairs) if n and len(cd.confpairs) else (),
        los_pairs=_pairs(cd.lospairs) if n and len(cd.lospairs) else (),
        centre_lat_deg=float(centre_lat_deg),
        centre_lon_deg=float(centre_lon_deg),
    )


def route_remaining_m(callsign: str) -> float:
    """Distance (m) from the aircraft along its remaining waypoints to the last; 0 without a route."""
    bs = _require()
    idx = bs.traf.id2idx(callsign)
    if idx < 0:
        raise KeyError(f"unknown aircraft {callsign!r}")
    route = bs.traf.ap.route[idx]
    if route.nwp == 0:
        return 0.0
    lats = np.array([bs.traf.lat[idx], *route.wplat[route.iactwp :]], dtype=float)
    lons = np.array([bs.traf.lon[idx], *route.wplon[route.iactwp :]], dtype=float)
    east, north = geo.latlon_to_enu(lats, lons, float(lats[0]), float(lons[0]))
    return float(np.hypot(np.diff(east), np.diff(north)).sum())


def set_cas_targets(callsigns: Sequence[str], cas_mps: np.ndarray) -> None:
    """Set the autopilot CAS target of each aircraft (m/s), as BlueSky's ``SPD`` command does.

    Unknown callsigns raise KeyError naming them; the others are still set.
    """
    bs = _require()
    traf = bs.traf
    values = np.array(cas_mps, dtype=float, copy=True).reshape(-1)
    ids = traf.id
    if len(ids) == len(callsigns) and tuple(ids) == tuple(callsigns):
        # The usual case (the rows of the last snapshot, less what it removed): no lookup per callsign.
        idx, missing = slice(None, len(ids)), []
    else:
        row = {cs: k for k, cs in enumerate(ids)}
        missing = [cs for cs in callsigns if cs not in row]
        idx = np.fromiter((row[cs] for cs in callsigns if cs in row), dtype=np.int64)
        if missing:
            values = values[[cs in row for cs in callsigns]]
    # BlueSky would read a target in its Mach band as a Mach number (the band's top is its casmach_thr).
    values = outside_mach_band(values, float(bs.tools.aero.casmach_thr))
    if len(values):
        traf.selspd[idx] = values
        # As SPD does: a manual speed overrides the route's speed constraints.
        traf.swvnavspd[idx] = False
    if missing:
        raise KeyError(f"unknown aircraft {missing}: they may have left the simulation")


def current_callsigns() -> tuple[str, ...]:
    """The callsigns in the simulation now (cheaper than a snapshot)."""
    return tuple(_require().traf.id)


def resolution_method() -> str:
    """BlueSky's active conflict resolution method: 'OFF' (none) or its name, e.g. 'MVP'."""
    cr = _require().traf.cr
    name = type(getattr(cr, "_refobj", None) or cr).__name__
    return "OFF" if name == "ConflictResolution" else name.upper()


def performance_substitute(actype: str) -> str | None:
    """The type BlueSky's OpenAP performance model flies instead of ``actype`` when it does not know it, else None.

    BlueSky 1.1.1 (traffic/performance/openap/perfoap.py ``create``) replaces an unknown type by a B744 without a
    word. Other performance models are not checked (None)."""
    coeff = getattr(_require().traf.perf, "coeff", None)
    rotor, fixwing = getattr(coeff, "actypes_rotor", None), getattr(coeff, "actypes_fixwing", None)
    if rotor is None or fixwing is None:
        return None
    name = str(actype).upper()
    return None if name in rotor or name.lower() in fixwing else "B744"


def delete(callsigns: Iterable[str]) -> None:
    """Remove aircraft now (not at the next step), so that a snapshot taken after sees them gone."""
    bs = _require()
    for cs in callsigns:
        idx = bs.traf.id2idx(cs)
        if idx >= 0:
            bs.traf.delete(idx)


@dataclass(frozen=True)
class SimSettings:
    """Simulator settings stacked after every reset (BlueSky's reset clears them)."""

    dt_s: float = 1.0  # the paper's agents act once per simulated second
    asas: bool = False  # BlueSky's own conflict detection; marl_sa computes its own, so off for speed
    reso: str = "OFF"  # "MVP" with speed-only resolution is the classical baseline
    zone_r_m: float = 5.0 * NM_TO_M
    zone_h_m: float = 1000.0 * FT_TO_M  # half-height of the zone: within 1000 ft vertically is a loss
    lookahead_s: float = 120.0

    def commands(self) -> list[str]:
        cmds = [f"DT {self.dt_s:g}"]
        if self.asas or self.reso.upper() != "OFF":
            cmds += [
                "ASAS ON",
                f"ZONER {self.zone_r_m / NM_TO_M:g}",
                f"ZONEDH {self.zone_h_m / FT_TO_M:g}",
                f"DTLOOK {self.lookahead_s:g}",
            ]
            if self.reso.upper() == "MVP":
                cmds += ["RESO MVP", "RMETHH SPD"]
            else:
                cmds.append("RESO OFF")
        else:
            cmds.append("ASAS OFF")
        return cmds


class Simulation:
    """The BlueSky simulation owned by this process: reset, step, read, command."""

    def __init__(self, workdir: str | os.PathLike | None = None, *, verbose: bool = False,
                 plugins: Sequence[str] = ("MARLSA",), hold: str | None = None):
        """``hold``: a name for the user that must have this process's BlueSky to itself (until `release`)."""
        global _holder, _shared
        if _holder is not None:
            raise BlueSkyError(f"this process's BlueSky is held by {_holder}, and a process has one simulation: "
                               "close that first, or make this one in another process (several environments at "
                               "once: marl_sa.envs.vector.VectorEnv, one process each)")
        if hold is not None and _shared:
            raise BlueSkyError(f"{hold} needs this process's BlueSky to itself, but another simulation was made "
                               "in this process before (a SeparationEnv?); make it in a fresh process")
        self.bs = init(workdir, verbose=verbose, plugins=plugins)
        self.hold = hold
        if hold is None:
            _shared = True
        else:
            _holder = hold
        self.centre_lat_deg = 0.0
        self.centre_lon_deg = 0.0
        self.settings = SimSettings()

    def reset(self, seed: int, settings: SimSettings | None = None,
              centre_lat_deg: float = 0.0, centre_lon_deg: float = 0.0) -> None:
        """Clear traffic, reseed BlueSky, stack the settings, and start the clock at 0 s."""
        bs = self.bs
        self.settings = settings or SimSettings()
        self.centre_lat_deg, self.centre_lon_deg = centre_lat_deg, centre_lon_deg
        with contextlib.redirect_stdout(io.StringIO()):  # navdb.reset prints "Loading ..." each time
            bs.sim.reset()
        take_messages()
        # BlueSky's SEED seeds numpy's and random's global generators, which its models draw from.
        stack(f"SEED {int(seed) % (2**32)}", *self.settings.commands())
        bs.stack.process()
        take_messages()
        # Without traffic the sim would stay in INIT and not advance time; an empty sector is a valid start.
        bs.sim.op()

    def release(self) -> None:
        """Give up the hold on this process's BlueSky (if this simulation has it): others may be made again."""
        global _holder
        if self.hold is not None and _holder == self.hold:
            _holder = None
        self.hold = None

    def step(self) -> None:
        """Advance one step (``dt_s``; 1 s by default). Queued stack commands apply first."""
        self.bs.sim.step()

    def snapshot(self) -> Snapshot:
        return snapshot(self.centre_lat_deg, self.centre_lon_deg)

    def time_s(self) -> float:
        return float(self.bs.sim.simt)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m marl_sa.adapter.sim --prepare-workdir DIR``: a BlueSky workdir that starts with MARLSA loaded."""
    parser = argparse.ArgumentParser(
        prog="python -m marl_sa.adapter.sim",
        description="Prepare a BlueSky workdir whose plugins/ finds MARLSA and whose settings.cfg enables it, "
        "then run: bluesky --headless --workdir DIR --scenfile /absolute/path/to/file.scn",
    )
    parser.add_argument("--prepare-workdir", metavar="DIR", required=True, type=Path,
                        help="the workdir to create or update (plugins link, settings.cfg)")
    parser.add_argument("--ports", metavar=("RECV", "SEND"), nargs=2, type=int, default=None,
                        help="server ports instead of BlueSky's 11000 11001 (to run beside another server)")
    args = parser.parse_args(argv)
    workdir = prepare_workdir(args.prepare_workdir)
    cfg = write_settings(workdir, ports=tuple(args.ports) if args.ports else None)
    print(f"BlueSky workdir {workdir}: plugins/ finds MARLSA, {cfg.name} enables it. Run:\n"
          f"  bluesky --headless --workdir {workdir} --scenfile /absolute/path/to/file.scn")
    return 0


if __name__ == "__main__":
    sys.exit(main())
