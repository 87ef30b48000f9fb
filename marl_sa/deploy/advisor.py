"""The MARLSA plugin's logic: a policy host, its stack subcommands, trajectory logging and metrics files.

``plugins/marlsa.py`` adapts this to BlueSky (a timed function and one stack command); everything that
can be wrong lives here, where it is tested. A command never raises into BlueSky: it answers
``(ok, message)``; a failing advisory cycle is reported once and the simulation goes on.

Separation events are counted in 3-D, as BlueSky's own detection does: a loss of separation needs a
horizontal distance of at most 5 NM and less than 1000 ft vertically, an NMAC at most 500 ft
horizontally and less than 100 ft vertically (see :mod:`marl_sa.core.metrics`). Aircraft are identified
by callsign; BlueSky's rows shift on every delete.
"""

from __future__ import annotations

import csv
import inspect
import math
import re
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from marl_sa.adapter import sim
from marl_sa.core import geo
from marl_sa.core.episode import DECREASE, HOLD, INCREASE, EpisodeRules, EpisodeTracker, Tick
from marl_sa.core.snapshot import Snapshot
from marl_sa.core.units import KT_TO_MPS, NM_TO_M

LOG_COLUMNS = ("time_s", "callsign", "east_m", "north_m", "lat_deg", "lon_deg", "alt_m", "cas_mps",
               "desired_cas_mps", "action", "removed")
NO_ACTION = -1  # logged when no advisory was issued that second
POLICY_DT_S = 1.0  # the paper's agents act once per simulated second

_current: Host | None = None


def current_host() -> Host | None:
    """The most recently created host: in a BlueSky process, the MARLSA plugin's."""
    return _current


def local_view(snap: Snapshot, lat0_deg: float, lon0_deg: float) -> Snapshot:
    """The snapshot on a stereographic projection about (lat0, lon0): distances true for any scene.

    BlueSky scenarios are not all 30 NM sectors: ``0-demo-scenario.scn`` spans Europe. The snapshot's own
    equirectangular offsets scale east-west distances by cos(lat0) everywhere, 12 % too long at 45 N about a
    51 N centre; this conformal projection keeps every pair's distance to within 1 / cos^2(c / 2) - 1 of the
    truth (0.3 % for aircraft 600 km from the centre, 1e-5 in a 30 NM sector, where both agree). Velocities
    and headings are turned by each aircraft's grid convergence, so that they stay consistent with it
    (`geo.stereographic_view`, which the fast backend's plugin_replay mode flies too).
    """
    if snap.n == 0:
        return snap
    pos, vel, heading = geo.stereographic_view(snap.lat_deg, snap.lon_deg, snap.vel_mps, snap.heading_deg,
                                               lat0_deg, lon0_deg)
    return replace(snap, pos_m=pos, vel_mps=vel, heading_deg=heading, centre_lat_deg=float(lat0_deg),
                   centre_lon_deg=float(lon0_deg))


class Advisor:
    """What issues advisories: ``actions(tick)`` gives one action (0, 1, 2) per row of ``tick``, or None.

    ``needs_features``: the tick must carry the paper's features (a network); a stub that only needs the
    callsigns and speeds may set it False and skip their cost.
    """

    name = "?"
    issues_advisories = True
    owns_resolution = False  # it switches BlueSky's conflict resolution on itself (mvp)
    needs_features = True
    commands_on: tuple[str, ...] = ()  # stack commands that switch its BlueSky side on
    commands_off: tuple[str, ...] = ()

    def actions(self, tick: Tick) -> np.ndarray | None:
        raise NotImplementedError


class NoAdvisor(Advisor):
    """``none``: no advisories; every aircraft keeps the speed its scenario gives it."""

    name = "none"
    issues_advisories = False
    needs_features = False

    def actions(self, tick):
        return None


class MvpAdvisor(Advisor):
    """``mvp``: BlueSky's Modified Voltage Potential resolution restricted to speed changes."""

    name = "mvp"
    issues_advisories = False
    needs_features = False
    # The one MVP recipe (sim.SimSettings), less its time step: the scenario or the user owns DT.
    commands_on = tuple(c for c in sim.SimSettings(reso="MVP").commands() if not c.startswith("DT "))
    owns_resolution = True
    commands_off = ("RESO OFF",)

    def actions(self, tick):
        return None


class NetworkAdvisor(Advisor):
    """A trained policy (a checkpoint written by ``python -m marl_sa.train``), greedy by default.

    Loading one sets torch's thread count for this process (`policy.advising_threads`): in a BlueSky node
    the process is BlueSky's, and the network is the only torch user in it.
    """

    def __init__(self, model, name: str, deterministic: bool = True, cfg=None, extra=None,
                 threads: int | None = None):
        import torch

        from marl_sa.rl.policy import advising_threads

        torch.set_num_threads(threads or advising_threads())
        self.model = model.eval()
        self.name = name
        self.cfg = cfg
        self.extra = extra
        self.deterministic = deterministic
        self.generator = None

    def sample(self, seed: int | None) -> None:
        """Draw each action from the policy with a generator seeded with `seed`; None: the most likely one."""
        import torch

        self.deterministic = seed is None
        self.generator = None if seed is None else torch.Generator().manual_seed(seed)

    @classmethod
    def load(cls, path: str | Path, deterministic: bool = True) -> NetworkAdvisor:
        from marl_sa.rl.checkpoint import load_policy  # torch is only needed once a network is loaded

        model, cfg, extra = load_policy(path)
        return cls(model, str(path), deterministic, cfg, extra)

    def actions(self, tick):
        from marl_sa.rl.policy import policy_actions

        if not tick.callsigns:
            return np.zeros(0, dtype=np.int64)
        return policy_actions(self.model, tick.ownship, tick.intruders, tick.mask,
                              deterministic=self.deterministic, generator=self.generator)


class PolicyError(ValueError):
    """A policy spec that cannot be loaded; the message says what to do."""


def make_advisor(spec: str) -> Advisor:
    """``none``, ``mvp`` or a checkpoint path; raises PolicyError with a message that says what to do."""
    key = spec.strip()
    if key.lower() == "none":
        return NoAdvisor()
    if key.lower() == "mvp":
        return MvpAdvisor()
    path = Path(key).expanduser()
    try:
        from marl_sa.rl import checkpoint
    except ImportError as exc:
        raise PolicyError(f"checkpoints cannot be loaded in this installation ({exc})") from exc
    try:
        return NetworkAdvisor.load(path)
    except checkpoint.CheckpointError as exc:  # missing, damaged, another architecture: its message says
        raise PolicyError(f"cannot load checkpoint {path}: {exc}") from exc
    except Exception as exc:  # anything else a file can do to a loader: say so, never crash the simulation
        raise PolicyError(f"cannot load checkpoint {path}: {type(exc).__name__}: {exc}") from exc


HELP = {
    "POLICY": "MARLSA POLICY path|none|mvp: the advisor: a checkpoint of python -m marl_sa.train, none "
              "(no advisories) or mvp (BlueSky's MVP resolution, speed changes only)",
    "ON": "MARLSA ON: advise every simulated second (CAS -5/0/+5 kt, within [0, vmax] and the aircraft's "
          "envelope)",
    "OFF": "MARLSA OFF: stop advising (state extraction, removals and metrics go on)",
    "DESIRED": "MARLSA DESIRED acid kt: set an aircraft's desired CAS (default: the CAS it was created with)",
    "METRICS": "MARLSA METRICS path.csv: write the metrics so far as one CSV row (nmacs, los_time_s, "
               "speed_adherence, density, aircraft, sim_time_s, removed_<cause>)",
    "LOG": "MARLSA LOG path.csv|OFF: log every aircraft every second from now on (time, callsign, "
           "position, CAS, desired CAS, action)",
    "STATUS": "MARLSA STATUS: policy, advisories, aircraft, metrics so far",
    "RANGE": "MARLSA RANGE nm: intruders beyond this horizontal range are not seen by the policy "
             "(default 60 NM)",
    "REMOVE": "MARLSA REMOVE ON|OFF: remove aircraft past their last waypoint, past their expected arrival "
              "+ 20 min, or in NMAC (default ON)",
    "STOPLOS": "MARLSA STOPLOS ON|OFF: case (c)'s early termination: remove an aircraft in loss of separation "
               "that is at most 5 kt from a stop (removal cause stopped_in_los; default OFF)",
    "SAMPLE": "MARLSA SAMPLE ON [seed]|OFF: a network policy draws each advisory from its action "
              "probabilities (seeded) instead of taking the most likely one (default OFF: the most likely)",
    "RESET": "MARLSA RESET: zero the metrics (a simulation reset or IC does this too)",
    "HELP": "MARLSA HELP [subcommand]: this help",
}

# BlueSky's own argument splitting: quoted strings, otherwise words separated by blanks or one comma.
_ARG = re.compile(r"""\s*(?:"([^"]*)"|'([^']*)'|([^\s,]+))\s*,?""")


def split_args(argline: str) -> list[str]:
    """Split a stack command's argument text as BlueSky does (``DESIRED KL204,250`` works too)."""
    args, pos, text = [], 0, (argline or "").strip()
    while pos < len(text):
        m = _ARG.match(text, pos)
        if m is None or m.end() == pos:
            raise ValueError(f"cannot read the arguments at {text[pos:]!r}")
        args.append(next(g for g in m.groups() if g is not None))
        pos = m.end()
    return args


class Host:
    """The state of one MARLSA plugin instance: its episode tracker, advisor, log and messages."""

    def __init__(self, echo: Callable[[str], None] | None = None):
        global _current
        self.echo = echo or (lambda text: None)
        self.cfg = EpisodeRules()
        self.advisor: Advisor = NoAdvisor()
        self.enabled = False
        self._log_file = None
        self._log_writer = None
        self._log_path: Path | None = None
        self.warnings: set[str] = set()  # what has been said once (keys), for tests and STATUS
        self.notices: list[str] = []  # what was said once this episode, in order: the evaluation's warnings
        self.invalid_states: list[str] = []  # aircraft left out for a state no simulation can have
        self._pending: list[str] = []  # stack commands to issue at the next tick
        self.sample_seed: int | None = None  # MARLSA SAMPLE: None, the most likely advisory
        self.reset()
        _current = self

    # --- lifecycle ------------------------------------------------------------------------------------
    def reset(self) -> None:
        """A new episode: BlueSky reset (RESET, IC) or MARLSA RESET. The policy and ON/OFF stay."""
        self.tracker = EpisodeTracker(self.cfg)
        self.ticks = 0
        self._centre: tuple[float, float] | None = None
        self.warnings.clear()
        self.notices = []
        self.invalid_states = []
        if self._log_file is not None:
            path = self._log_path
            self._close_log()
            self.echo(f"MARLSA: trajectory log {path} closed by the reset; MARLSA LOG starts a new one")
        # BlueSky's reset clears its CD&R settings with the rest: the advisor's own go in again.
        if self.enabled:
            self._pending = list(self.advisor.commands_on)

    def close(self) -> None:
        self._close_log()

    def created(self, callsigns, cas_mps, actypes=None) -> None:
        """New aircraft: their desired CAS is the CAS they were created with (a reused callsign starts over)."""
        for cs, cas in zip(callsigns, np.asarray(cas_mps, dtype=float), strict=True):
            self.tracker.register(cs, float(cas))
        for cs, actype in zip(callsigns, actypes or (), strict=False):
            substitute = sim.performance_substitute(actype)
            if substitute is not None:
                self.warn_once(f"actype:{actype}", f"MARLSA: aircraft type {actype} (first {cs}) is unknown to "
                               f"BlueSky's performance model, which flies it as a {substitute}")

    def warn_once(self, key: str, text: str) -> None:
        if key not in self.warnings:
            self.warnings.add(key)
            self.notices.append(text)
            self.echo(text)

    # --- the per-second work --------------------------------------------------------------------------
    def tick(self, dt_s: float = POLICY_DT_S) -> tuple[tuple[str, ...], np.ndarray] | None:
        """One advisory cycle (``dt_s``: the simulated time it stands for): extract, remove, advise.

        Returns the advisories issued (callsigns, actions) or None. Never raises into BlueSky.
        """
        try:
            return self._tick(float(dt_s))
        except Exception as exc:  # a bad aircraft or policy must not stop somebody's simulation
            self.warn_once(f"tick:{type(exc).__name__}:{exc}",
                           f"MARLSA: advisory cycle failed ({type(exc).__name__}: {exc}); the simulation goes "
                           "on, and this message is shown once")
            return None

    def _tick(self, dt_s: float):
        if self._pending:
            sim.stack(*self._pending)
            self._pending = []
        if abs(dt_s - POLICY_DT_S) > 1e-6:
            self.warn_once("dt", f"MARLSA: advising every {dt_s:g} s, not every {POLICY_DT_S:g} s: the simulation "
                           "step (DT) does not divide 1 s; the policy was trained at 1 s")
        snap = self._valid_only(sim.snapshot(*self._centre) if self._centre else sim.snapshot())
        if self._centre is None and snap.n:
            # One fixed origin per episode, so that logged east/north positions are trajectories.
            self._centre = (snap.centre_lat_deg, snap.centre_lon_deg)
        if self._centre is not None:
            snap = local_view(snap, *self._centre)
        advising = self.enabled and self.advisor.issues_advisories
        prior_desired = self._known_desired(snap) if self._log_writer is not None else None
        tick = self.tracker.update(snap, with_features=advising and self.advisor.needs_features,
                                      route_remaining_m=sim.route_remaining_m, dt_s=dt_s)
        self.ticks += 1
        if tick.removed:
            sim.delete(tick.removed)
        actions = None
        if tick.callsigns and not self.advisor.owns_resolution:
            self._check_resolution()
        if advising and tick.callsigns:
            actions = self._valid_actions(self.advisor.actions(tick), len(tick.callsigns))
        if actions is not None:
            targets = self.tracker.cas_targets(tick, actions)
            self._warn_envelope(snap, tick, actions)
            sim.set_cas_targets(tick.callsigns, targets)
        if self._log_writer is not None:
            self._log(snap, tick, actions, prior_desired)
        return (tick.callsigns, actions) if actions is not None else None

    def _valid_actions(self, actions, n: int) -> np.ndarray | None:
        if actions is None:
            return None
        arr = np.asarray(actions)
        if arr.shape != (n,) or not np.issubdtype(arr.dtype, np.number):
            raise ValueError(f"policy {self.advisor.name} gave actions of shape {arr.shape} for {n} aircraft")
        if n and (not np.all(np.isin(arr, (DECREASE, HOLD, INCREASE)))):
            raise ValueError(f"policy {self.advisor.name} gave actions outside 0 (decrease), 1 (hold), "
                             "2 (increase)")
        return arr.astype(np.int64)

    def _check_resolution(self) -> None:
        method = sim.resolution_method()
        if method != "OFF":
            self.warn_once(f"reso:{method}", f"MARLSA: BlueSky's own conflict resolution (RESO {method}) is on under "
                           f"policy {self.advisor.name}: it steers the aircraft beside (and over) MARLSA's "
                           "advisories; RESO OFF leaves them to MARLSA")

    def _valid_only(self, snap: Snapshot) -> Snapshot:
        """The snapshot less aircraft whose state is not a position on Earth (NaN, infinite, |lat| > 90 deg).

        BlueSky can produce them (its MVP divides by zero for two coincident aircraft; CRE takes any latitude),
        and one of them would make every distance of the tick NaN. Each is said once per episode."""
        if snap.n == 0:
            return snap
        ok = (np.isfinite(snap.lat_deg) & np.isfinite(snap.lon_deg) & (np.abs(snap.lat_deg) <= 90.0)
              & np.isfinite(snap.alt_m) & np.isfinite(snap.cas_mps) & np.isfinite(snap.tas_mps)
              & np.isfinite(snap.vel_mps).all(axis=1))
        if ok.all():
            return snap
        for k in np.flatnonzero(~ok):
            cs = snap.callsigns[k]
            text = (f"MARLSA: invalid state: {cs} at {snap.time_s:.0f} s has latitude {snap.lat_deg[k]:g} deg, "
                    f"longitude {snap.lon_deg[k]:g} deg, altitude {snap.alt_m[k]:g} m, CAS {snap.cas_mps[k]:g} m/s; "
                    "MARLSA leaves it out from now on")
            if f"state:{cs}" not in self.warnings:
                self.invalid_states.append(text)
            self.warn_once(f"state:{cs}", text)
        keep = np.flatnonzero(ok)
        kept = {snap.callsigns[k] for k in keep}
        lat, lon = snap.lat_deg[keep], snap.lon_deg[keep]
        centre = (snap.centre_lat_deg, snap.centre_lon_deg) if self._centre else (
            (float(lat.mean()), float(lon.mean())) if keep.size else (0.0, 0.0))
        east, north = geo.latlon_to_enu(lat, lon, *centre)
        return replace(
            snap, callsigns=tuple(snap.callsigns[k] for k in keep), actypes=tuple(snap.actypes[k] for k in keep),
            lat_deg=lat, lon_deg=lon, pos_m=np.stack([east, north], axis=1), alt_m=snap.alt_m[keep],
            vel_mps=snap.vel_mps[keep], heading_deg=snap.heading_deg[keep], cas_mps=snap.cas_mps[keep],
            tas_mps=snap.tas_mps[keep], vmin_mps=snap.vmin_mps[keep], vmax_mps=snap.vmax_mps[keep],
            lnav=snap.lnav[keep], active_wp=snap.active_wp[keep], n_wp=snap.n_wp[keep],
            conf_pairs=tuple(p for p in snap.conf_pairs if p[0] in kept and p[1] in kept),
            los_pairs=tuple(p for p in snap.los_pairs if p[0] in kept and p[1] in kept),
            centre_lat_deg=centre[0], centre_lon_deg=centre[1])

    def _warn_envelope(self, snap: Snapshot, tick: Tick, actions: np.ndarray) -> None:
        """Say once per aircraft type that it cannot fly below its envelope (fixed-wing stall limits)."""
        wanted = tick.cas_mps + (actions - HOLD) * self.cfg.step_mps
        below = np.flatnonzero((tick.vmin_mps > 0.0) & (wanted < tick.vmin_mps - 1e-6))
        if below.size == 0:
            return
        row_of = snap.index()
        for k in below:
            actype = snap.actypes[row_of[tick.callsigns[k]]]
            self.warn_once(f"envelope:{actype}",
                           f"MARLSA: {actype} aircraft (first {tick.callsigns[k]}) cannot fly below "
                           f"{tick.vmin_mps[k] / KT_TO_MPS:.0f} kt CAS in their performance model; they are "
                           "advised within their envelope (said once per type)")

    def _known_desired(self, snap: Snapshot) -> dict[str, float]:
        c = self.tracker
        return {cs: c.desired(cs) for cs in snap.callsigns if c.known(cs)}

    def _log(self, snap: Snapshot, tick: Tick, actions, prior_desired: dict[str, float]) -> None:
        row_of = snap.index()
        kept = {cs: k for k, cs in enumerate(tick.callsigns)}
        act = actions.tolist() if actions is not None else None
        write = self._log_writer.writerow
        for cs in snap.callsigns:
            k = row_of[cs]
            j = kept.get(cs)
            if j is not None:
                desired = tick.desired_cas_mps[j]
                action = act[j] if act is not None else NO_ACTION
            else:
                desired = prior_desired.get(cs, math.nan)
                action = NO_ACTION
            write((
                f"{snap.time_s:.2f}", cs, f"{snap.pos_m[k, 0]:.1f}", f"{snap.pos_m[k, 1]:.1f}",
                f"{snap.lat_deg[k]:.7f}", f"{snap.lon_deg[k]:.7f}", f"{snap.alt_m[k]:.1f}",
                f"{snap.cas_mps[k]:.3f}", f"{desired:.3f}", action, tick.removed.get(cs, ""),
            ))
        self._log_file.flush()

    # --- the stack command ----------------------------------------------------------------------------
    def command(self, argline: str = "") -> tuple[bool, str]:
        """``MARLSA <subcommand> [args]``; bare ``MARLSA`` prints the help of every subcommand."""
        try:
            args = split_args(argline)
        except ValueError as exc:
            return False, f"MARLSA: {exc}"
        if not args:
            return True, self._help()
        sub, rest = args[0].upper(), args[1:]
        handler = getattr(self, f"_cmd_{sub.lower()}", None)
        if handler is None or sub not in HELP:
            return False, f"MARLSA: unknown subcommand {args[0]!r}; one of {', '.join(HELP)}. Type MARLSA for help"
        try:
            inspect.signature(handler).bind(*rest)
        except TypeError:
            few = len(rest) < len([p for p in inspect.signature(handler).parameters.values()
                                   if p.default is inspect.Parameter.empty])
            return False, f"MARLSA {sub}: {'missing' if few else 'too many'} arguments. Usage: {HELP[sub]}"
        try:
            return handler(*rest)
        except Exception as exc:  # whatever went wrong, the simulation goes on
            return False, f"MARLSA {sub} failed ({type(exc).__name__}: {exc}). Usage: {HELP[sub]}"

    def _help(self) -> str:
        return "MARLSA subcommands:\n" + "\n".join(HELP.values())

    def _cmd_help(self, sub: str = ""):
        if not sub:
            return True, self._help()
        text = HELP.get(sub.upper())
        if text is None:
            return False, f"MARLSA HELP: unknown subcommand {sub!r}; one of {', '.join(HELP)}"
        return True, text

    def _cmd_policy(self, spec: str):
        try:
            advisor = make_advisor(spec)
        except PolicyError as exc:
            return False, f"MARLSA POLICY: {exc}; keeping policy {self.advisor.name}"
        if self.enabled:
            self._switch(self.advisor.commands_off, advisor.commands_on)
        if isinstance(advisor, NetworkAdvisor):
            advisor.sample(self.sample_seed)
        self.advisor = advisor
        return True, (f"MARLSA: policy {advisor.name} loaded; advisories are "
                      f"{'on' if self.enabled else 'off (MARLSA ON starts them)'}")

    def _cmd_on(self):
        if not self.enabled:
            self._switch((), self.advisor.commands_on)
        self.enabled = True
        if isinstance(self.advisor, NoAdvisor):
            return True, "MARLSA: advisories on, but policy none issues none: load one with MARLSA POLICY"
        return True, f"MARLSA: advisories on (policy {self.advisor.name})"

    def _cmd_off(self):
        if self.enabled:
            self._switch(self.advisor.commands_off, ())
        self.enabled = False
        return True, "MARLSA: advisories off"

    def _switch(self, off: tuple[str, ...], on: tuple[str, ...]) -> None:
        # Stacked now, processed by BlueSky right after this command.
        if off or on:
            sim.stack(*off, *on)

    def _cmd_desired(self, acid: str, kt: str):
        cs = acid.upper()
        try:
            value = float(kt)
        except ValueError:
            return False, f"MARLSA DESIRED: {kt!r} is not a speed in kt. Usage: {HELP['DESIRED']}"
        if not (math.isfinite(value) and 0.0 <= value < 1000.0):
            return False, f"MARLSA DESIRED: {kt} kt is outside 0..1000 kt"
        if self.tracker.known(cs):
            self.tracker.set_desired(cs, value * KT_TO_MPS)
        elif cs in sim.current_callsigns():
            self.tracker.register(cs, value * KT_TO_MPS)
        else:
            return False, f"MARLSA DESIRED: no aircraft {cs} in the simulation"
        return True, f"MARLSA: desired CAS of {cs} set to {value:g} kt"

    def _cmd_metrics(self, path: str):
        row = self.metrics_row()
        out = Path(path).expanduser()
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            w.writeheader()
            w.writerow(row)
        tmp.replace(out)
        return True, f"MARLSA: metrics written to {out.resolve()}"

    def _cmd_log(self, path: str):
        if path.upper() == "OFF":
            was = self._log_path
            self._close_log()
            return True, f"MARLSA: trajectory log {was} closed" if was else "MARLSA: no trajectory log was open"
        out = Path(path).expanduser()
        out.parent.mkdir(parents=True, exist_ok=True)
        f = open(out, "w", newline="")  # noqa: SIM115 - kept open across ticks, closed by LOG OFF / reset
        self._close_log()
        self._log_file, self._log_path = f, out.resolve()
        self._log_writer = csv.writer(f)
        self._log_writer.writerow(LOG_COLUMNS)
        f.flush()
        return True, f"MARLSA: logging trajectories to {self._log_path} every second"

    def _cmd_status(self):
        row = self.metrics_row()
        n = len(sim.current_callsigns())
        log = f"log {self._log_path}" if self._log_path else "no log"
        return True, (f"MARLSA: policy {self.advisor.name}, advisories {'on' if self.enabled else 'off'}, "
                      f"{n} aircraft, {self.ticks} cycles, range {self.cfg.max_range_m / NM_TO_M:g} NM, "
                      f"removals {'on' if self.cfg.remove_nmac else 'off'}, "
                      f"stop-in-LoS {'on' if self.cfg.remove_stopped_in_los else 'off'}, "
                      f"advisories {'most likely' if self.sample_seed is None else 'sampled'}, {log}; "
                      + ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))

    def _cmd_range(self, nm: str):
        try:
            value = float(nm)
        except ValueError:
            return False, f"MARLSA RANGE: {nm!r} is not a distance in NM. Usage: {HELP['RANGE']}"
        if not (math.isfinite(value) and value > 0):
            return False, "MARLSA RANGE: the range must be a positive number of NM"
        self._reconfigure(max_range_m=value * NM_TO_M)
        return True, f"MARLSA: intruder range {value:g} NM"

    def _cmd_remove(self, flag: str):
        if flag.upper() not in ("ON", "OFF"):
            return False, f"MARLSA REMOVE: expected ON or OFF, got {flag!r}"
        on = flag.upper() == "ON"
        self._reconfigure(remove_nmac=on, remove_destination=on, remove_eta=on)
        return True, f"MARLSA: removals {'on' if on else 'off'}"

    def _cmd_stoplos(self, flag: str):
        if flag.upper() not in ("ON", "OFF"):
            return False, f"MARLSA STOPLOS: expected ON or OFF, got {flag!r}. Usage: {HELP['STOPLOS']}"
        on = flag.upper() == "ON"
        self._reconfigure(remove_stopped_in_los=on)
        return True, f"MARLSA: early termination of aircraft stopped in LoS {'on' if on else 'off'}"

    def _cmd_sample(self, flag: str, seed: str = "0"):
        if flag.upper() not in ("ON", "OFF"):
            return False, f"MARLSA SAMPLE: expected ON or OFF, got {flag!r}. Usage: {HELP['SAMPLE']}"
        try:
            value = int(seed)
        except ValueError:
            return False, f"MARLSA SAMPLE: the seed {seed!r} is not an integer. Usage: {HELP['SAMPLE']}"
        self.sample_seed = value if flag.upper() == "ON" else None
        if isinstance(self.advisor, NetworkAdvisor):
            self.advisor.sample(self.sample_seed)
        if self.sample_seed is None:
            return True, "MARLSA: advisories are the policy's most likely ones"
        return True, f"MARLSA: advisories drawn from the policy, seed {value}"

    def _cmd_reset(self):
        self.reset()
        return True, "MARLSA: metrics reset"

    # --- helpers --------------------------------------------------------------------------------------
    def _reconfigure(self, **changes) -> None:
        self.cfg = replace(self.cfg, **changes)
        self.tracker.cfg = self.cfg

    def metrics_row(self) -> dict:
        return self.tracker.summary()

    def _close_log(self) -> None:
        if self._log_file is not None:
            self._log_file.close()
        self._log_file = self._log_writer = self._log_path = None
