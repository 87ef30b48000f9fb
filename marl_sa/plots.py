"""``python -m marl_sa.plots``: pictures of evaluated episodes and of training runs.

    python -m marl_sa.plots episode runs/eval a_0_3 [--policy none] [--gif] [--out PNG]
    python -m marl_sa.plots curves runs/transformer-1-s0 runs/transformer-1-s1 ... --out curves.png

``episode`` draws one replayed episode top-down from its track (``DIR/tracks/<policy>/<scenario>.csv``,
written by ``python -m marl_sa.evaluate``): the routes (when the scenario file is found), each aircraft's
track coloured by CAS, the stretches flown in loss of separation, NMACs, and the 5 NM protection zones of
the closest pair at its closest approach; axes in NM east/north of the sector centre. ``--gif`` also
writes an animation. ``curves`` is the paper's training-curves figure: lambda-return and policy entropy per
update from each run's ``metrics.csv``, smoothed by an exponential moving average (alpha 0.05), the mean
over the seeds of a configuration as a line and their min-max as a band.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from marl_sa.core import airspace, geo  # noqa: E402
from marl_sa.core.metrics import separation_masks  # noqa: E402
from marl_sa.core.reward import DEFAULT_REWARD_CONFIG  # noqa: E402
from marl_sa.core.units import KT_TO_MPS, NM_TO_M, R_PZ_M  # noqa: E402
from marl_sa.usage import EXIT_USAGE, OneLineParser, UsageError  # noqa: E402

EXIT_OK = 0  # and EXIT_USAGE (2), marl_sa.usage's
EMA_ALPHA = 0.05  # the paper's smoothing of its training curves
PAPER_ROLLOUT = (8, 4096)  # environments x seconds per update, the trainer's defaults
GIF_FRAMES = 120
GIF_TRAIL_S = 300.0


# ------------------------------------------------------------------------------------------ episode


@dataclass
class Episode:
    """One replayed episode in east/north NM about the sector centre, sorted by (time, callsign)."""

    time_s: np.ndarray  # (R,)
    callsign: np.ndarray  # (R,) str
    east_nm: np.ndarray
    north_nm: np.ndarray
    alt_m: np.ndarray
    cas_kt: np.ndarray
    routes_nm: list[np.ndarray]  # polylines (W, 2)
    sector_radius_nm: float | None
    meta: dict  # the episodes.csv row, when found

    @property
    def callsigns(self) -> list[str]:
        return list(dict.fromkeys(self.callsign.tolist()))


def _episode_row(out_dir: Path, policy: str | None, scenario: str) -> dict | None:
    path = out_dir / "episodes.csv"
    if not path.exists():
        return None
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("scenario") == scenario
                and (policy is None or r.get("policy") == policy)]
    return rows[-1] if rows else None


def find_track(out_dir: Path, scenario: str, policy: str | None) -> tuple[Path, str]:
    """The track CSV of (policy, scenario); with no policy given, the only one there is."""
    tracks = out_dir / "tracks"
    if policy is not None:
        path = tracks / policy / f"{scenario}.csv"
        if not path.is_file():
            raise UsageError(f"no track {path}: evaluate with --tracks (policies there: "
                             f"{', '.join(sorted(p.name for p in tracks.glob('*') if p.is_dir())) or 'none'})")
        return path, policy
    found = sorted(tracks.glob(f"*/{scenario}.csv"))
    if not found:
        raise UsageError(f"no track of {scenario!r} under {tracks}: evaluate with --tracks, or check the name")
    if len(found) > 1:
        raise UsageError(f"{scenario!r} has tracks of several policies ({', '.join(p.parent.name for p in found)}): "
                         "choose one with --policy")
    return found[0], found[0].parent.name


def _numbers(tokens: Sequence[str]) -> list[float] | None:
    try:
        return [float(t) for t in tokens]
    except ValueError:
        return None


def scenario_routes(path: Path) -> tuple[dict[str, list[tuple[float, float]]], dict]:
    """Each aircraft's route as (lat, lon) points (creation point, then numeric ADDWPTs) and the header."""
    text = path.read_text(errors="replace")
    try:
        meta = airspace.parse_scn_header(text)
    except ValueError:
        meta = {}
    routes: dict[str, list[tuple[float, float]]] = {}
    for raw in text.splitlines():
        line = raw.split("#")[0]
        if ">" not in line:
            continue
        for cmd in line.split(">", 1)[1].split(";"):
            tok = [t for t in re.split(r"[\s,]+", cmd.strip()) if t]
            if len(tok) >= 5 and tok[0].upper() == "CRE":
                latlon = _numbers(tok[3:5])
                if latlon:
                    routes[tok[1].upper()] = [tuple(latlon)]
            elif len(tok) >= 4 and tok[0].upper() == "ADDWPT" and tok[1].upper() in routes:
                latlon = _numbers(tok[2:4])
                if latlon:
                    routes[tok[1].upper()].append(tuple(latlon))
    return routes, meta


def load_episode(out_dir: Path, scenario: str, policy: str | None = None) -> tuple[Episode, str]:
    track_path, tag = find_track(out_dir, scenario, policy)
    with open(track_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise UsageError(f"{track_path} holds no positions (the episode created no aircraft?)")
    t = np.array([float(r["time_s"]) for r in rows])
    cs = np.array([r["callsign"] for r in rows])
    lat = np.array([float(r["lat_deg"]) for r in rows])
    lon = np.array([float(r["lon_deg"]) for r in rows])
    meta = _episode_row(out_dir, tag, scenario) or {}
    routes_ll, header = {}, {}
    scn = Path(meta.get("path", "")) if meta.get("path") else None
    if scn is not None and scn.is_file():
        routes_ll, header = scenario_routes(scn)
    if "centre_lat_deg" in header:
        lat0, lon0 = float(header["centre_lat_deg"]), float(header["centre_lon_deg"])
    else:
        lat0, lon0 = float(lat.mean()), float(lon.mean())
    east, north = geo.latlon_to_enu(lat, lon, lat0, lon0)
    routes = []
    for pts in routes_ll.values():
        if len(pts) >= 2:
            arr = np.array(pts)
            e, n = geo.latlon_to_enu(arr[:, 0], arr[:, 1], lat0, lon0)
            routes.append(np.stack([e, n], axis=1) / NM_TO_M)
    order = np.lexsort((cs, t))
    ep = Episode(
        time_s=t[order], callsign=cs[order], east_nm=east[order] / NM_TO_M, north_nm=north[order] / NM_TO_M,
        alt_m=np.array([float(r["alt_m"]) for r in rows])[order],
        cas_kt=np.array([float(r["cas_mps"]) for r in rows])[order] / KT_TO_MPS,
        routes_nm=_unique_routes(routes), sector_radius_nm=header.get("sector_radius_nm"), meta=meta,
    )
    return ep, tag


def _unique_routes(routes: list[np.ndarray]) -> list[np.ndarray]:
    seen, out = set(), []
    for r in routes:
        key = tuple(np.round(r, 3).ravel())
        if key not in seen:
            seen.add(key)
            out.append(r)
    return out


@dataclass
class Separation:
    """Per track row: in LoS / NMAC with anyone; and the closest pair of the episode."""

    los: np.ndarray  # (R,) bool
    nmac: np.ndarray  # (R,) bool
    closest: tuple[float, int, int] | None  # (distance NM, row of a, row of b)


def separation(ep: Episode) -> Separation:
    """LoS and NMAC by the metrics' own definition (marl_sa.core.metrics.separation_masks), each second."""
    los = np.zeros(len(ep.time_s), dtype=bool)
    nmac = np.zeros(len(ep.time_s), dtype=bool)
    best = None
    starts = np.flatnonzero(np.r_[True, np.diff(ep.time_s) != 0])
    for a, b in zip(starts, np.r_[starts[1:], len(ep.time_s)], strict=True):
        if b - a < 2:
            continue
        pos_m = np.stack([ep.east_nm[a:b], ep.north_nm[a:b]], axis=1) * NM_TO_M
        los_ab, nmac_ab = separation_masks(pos_m, ep.alt_m[a:b])
        los[a:b] = los_ab.any(axis=1)
        nmac[a:b] = nmac_ab.any(axis=1)
        d = np.hypot(*(pos_m[:, None, :] - pos_m[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        if best is None or d[i, j] / NM_TO_M < best[0]:
            best = (float(d[i, j] / NM_TO_M), a + int(i), a + int(j))
    return Separation(los, nmac, best)


def _title(ep: Episode, scenario: str, tag: str) -> str:
    m = ep.meta
    case = m.get("case") or "-"
    first = f"{scenario}: case {case}, policy {tag}"
    if m.get("status") == "ok":
        second = (f"NMACs {m['nmacs']}, LoS {float(m['los_time_s']):.0f} s, speed adherence "
                  f"{float(m['speed_adherence']):.3f}, density {m['density']}, {float(m['sim_time_s']):.0f} s")
    else:
        second = m.get("status", "no row in episodes.csv")
    return f"{first}\n{second}"


def _base_axes(ep: Episode, ax) -> None:
    if ep.sector_radius_nm:
        ax.add_patch(Circle((0, 0), float(ep.sector_radius_nm), fill=False, ls="--", lw=0.8, color="0.6"))
    for r in ep.routes_nm:
        ax.plot(r[:, 0], r[:, 1], color="0.75", lw=5, solid_capstyle="round", zorder=1)
    ax.set_aspect("equal")
    ax.set_xlabel("east (NM)")
    ax.set_ylabel("north (NM)")
    coords = np.concatenate([ep.east_nm, ep.north_nm, *[r.ravel() for r in ep.routes_nm]])
    lo, hi = float(coords.min()) - 6.0, float(coords.max()) + 6.0  # room for the 5 NM zones
    if ep.sector_radius_nm:
        lo, hi = min(lo, -float(ep.sector_radius_nm) - 2), max(hi, float(ep.sector_radius_nm) + 2)
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.grid(True, lw=0.3, alpha=0.5)


# One CAS colour scale for every picture, so that two of them side by side compare: from a hover to the EC35's top
# CAS (its TAS limit of 71.95 m/s is 136.85 kt CAS at the paper's flight level). Faster aircraft (BlueSky's
# airliner scenarios) widen it to the next CAS_SCALE_STEP_KT above their top speed.
CAS_SCALE_KT = (0.0, 140.0)
CAS_SCALE_STEP_KT = 50.0


def cas_norm(ep: Episode) -> Normalize:
    """The CAS colour scale (kt): CAS_SCALE_KT, widened only for aircraft faster than its top."""
    lo, hi = CAS_SCALE_KT
    top = float(np.nanmax(ep.cas_kt)) if ep.cas_kt.size else hi
    if top > hi:
        hi = math.ceil(top / CAS_SCALE_STEP_KT) * CAS_SCALE_STEP_KT
    return Normalize(vmin=lo, vmax=hi)


def _first_positions(ep: Episode, tol_nm: float = 1.0) -> dict[tuple[float, float], list[str]]:
    """Callsigns grouped by where they first appear (aircraft on one route share a spawn point)."""
    groups: dict[tuple[float, float], list[str]] = {}
    for cs in ep.callsigns:
        k = int(np.flatnonzero(ep.callsign == cs)[0])
        p = (float(ep.east_nm[k]), float(ep.north_nm[k]))
        key = next((q for q in groups if math.hypot(q[0] - p[0], q[1] - p[1]) < tol_nm), p)
        groups.setdefault(key, []).append(cs)
    return groups


def plot_episode(ep: Episode, scenario: str, tag: str, out_png: Path) -> Path:
    """The top-down picture of one episode as PNG."""
    fig = episode_figure(ep, scenario, tag)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png


def episode_rgb(ep: Episode, scenario: str, tag: str) -> np.ndarray:
    """The picture of `plot_episode` as an RGB array (H, W, 3) uint8: the env's ``render()``."""
    fig = episode_figure(ep, scenario, tag)
    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return rgb


def episode_figure(ep: Episode, scenario: str, tag: str):
    """The top-down picture of one episode: tracks coloured by CAS, LoS stretches, the closest approach."""
    sep = separation(ep)
    fig, ax = plt.subplots(figsize=(8.5, 8.2), dpi=120)
    _base_axes(ep, ax)
    norm = cas_norm(ep)
    cmap = plt.get_cmap("viridis")
    for cs in ep.callsigns:
        k = np.flatnonzero(ep.callsign == cs)
        xy = np.stack([ep.east_nm[k], ep.north_nm[k]], axis=1)
        if len(k) >= 2:
            segs = np.stack([xy[:-1], xy[1:]], axis=1)
            lc = LineCollection(segs, cmap=cmap, norm=norm, linewidths=1.8, zorder=3)
            lc.set_array(0.5 * (ep.cas_kt[k][:-1] + ep.cas_kt[k][1:]))
            ax.add_collection(lc)
            # LoS stretches: a translucent red band under the track
            in_los = sep.los[k][:-1] & sep.los[k][1:]
            if in_los.any():
                ax.add_collection(LineCollection(segs[in_los], colors="red", linewidths=6, alpha=0.35, zorder=2))
        ax.plot(*xy[0], marker="o", ms=4, color="k", zorder=4)
    for (x, y), names in _first_positions(ep).items():
        text = names[0] if len(names) == 1 else f"{names[0]} +{len(names) - 1}"
        ax.annotate(text, (x, y), xytext=(3, 3), textcoords="offset points", fontsize=7, color="0.25")
    nm = sep.nmac
    if nm.any():
        ax.plot(ep.east_nm[nm], ep.north_nm[nm], "x", color="red", ms=10, mew=2.5, zorder=6, label="NMAC")
    handles = [plt.Line2D([], [], color="red", lw=6, alpha=0.35, label="in loss of separation (5 NM)")]
    if sep.closest is not None:
        d_nm, i, j = sep.closest
        for r in (i, j):
            ax.add_patch(Circle((ep.east_nm[r], ep.north_nm[r]), R_PZ_M / NM_TO_M, fill=False, color="crimson",
                                lw=1.2, ls="-", zorder=5))
            ax.plot(ep.east_nm[r], ep.north_nm[r], marker="D", ms=5, color="crimson", zorder=6)
        ax.plot([ep.east_nm[i], ep.east_nm[j]], [ep.north_nm[i], ep.north_nm[j]], color="crimson", lw=1, zorder=6)
        handles.append(plt.Line2D([], [], color="crimson", marker="D", lw=1.2,
                                  label=f"closest: {ep.callsign[i]}-{ep.callsign[j]} {d_nm:.2f} NM at "
                                        f"{ep.time_s[i]:.0f} s (5 NM zones)"))
    if nm.any():
        handles.append(plt.Line2D([], [], color="red", marker="x", ls="", ms=8, mew=2, label="NMAC"))
    handles.append(plt.Line2D([], [], color="k", marker="o", ls="", ms=4, label="first position"))
    if ep.routes_nm:
        handles.append(plt.Line2D([], [], color="0.75", lw=5, label="routes"))
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, fontsize=7,
              frameon=False)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.8, label="CAS (kt)")
    ax.set_title(_title(ep, scenario, tag), fontsize=9)
    fig.tight_layout()
    return fig


def animate_episode(ep: Episode, scenario: str, tag: str, out_gif: Path, frames: int = GIF_FRAMES,
                    fps: int = 12) -> Path:
    """An animated GIF of about ``frames`` frames: aircraft as dots coloured by CAS, their 5 NM zones red
    while in LoS, the last 5 min as trails."""
    try:
        import PIL  # noqa: F401 - PillowWriter needs it
        from matplotlib.animation import PillowWriter
    except ImportError as exc:
        raise UsageError(f"--gif needs Pillow ({exc}): pip install pillow") from exc
    sep = separation(ep)
    times = np.unique(ep.time_s)
    shown = times[:: max(1, math.ceil(len(times) / max(1, frames)))]
    fig, ax = plt.subplots(figsize=(6.4, 6.0), dpi=80)
    _base_axes(ep, ax)
    norm = cas_norm(ep)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap="viridis"), ax=ax, shrink=0.8, label="CAS (kt)")
    ax.set_title(_title(ep, scenario, tag), fontsize=8)
    dots = ax.scatter([], [], c=[], cmap="viridis", norm=norm, s=18, zorder=5)
    trail = LineCollection([], colors="0.3", linewidths=0.8, zorder=3)
    ax.add_collection(trail)
    clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=9)
    fig.tight_layout()
    zones: list[Circle] = []
    writer = PillowWriter(fps=fps)
    out_gif.parent.mkdir(parents=True, exist_ok=True)
    with writer.saving(fig, str(out_gif), dpi=80):
        for t in shown:
            now = ep.time_s == t
            xy = np.stack([ep.east_nm[now], ep.north_nm[now]], axis=1)
            dots.set_offsets(xy if len(xy) else np.zeros((0, 2)))
            dots.set_array(ep.cas_kt[now])
            for z in zones:
                z.remove()
            zones = []
            for (x, y), in_los in zip(xy, sep.los[now], strict=True):
                c = Circle((x, y), R_PZ_M / NM_TO_M, fill=False, lw=0.8, color="red" if in_los else "0.6", zorder=4)
                ax.add_patch(c)
                zones.append(c)
            recent = (ep.time_s <= t) & (ep.time_s > t - GIF_TRAIL_S)
            segs = []
            for cs in np.unique(ep.callsign[now]):
                k = np.flatnonzero(recent & (ep.callsign == cs))
                if len(k) >= 2:
                    segs.append(np.stack([ep.east_nm[k], ep.north_nm[k]], axis=1))
            trail.set_segments(segs)
            clock.set_text(f"t = {t:.0f} s, {int(now.sum())} aircraft, {int(sep.los[now].sum())} in LoS")
            writer.grab_frame()
    plt.close(fig)
    return out_gif


# ------------------------------------------------------------------------------------------- curves


def ema(values: np.ndarray, alpha: float = EMA_ALPHA) -> np.ndarray:
    """Exponential moving average s_t = alpha x_t + (1 - alpha) s_{t-1}, s_0 = x_0; NaNs hold the last value."""
    out = np.empty(len(values))
    s = math.nan
    for k, x in enumerate(np.asarray(values, dtype=float)):
        if not math.isnan(x):
            s = x if math.isnan(s) else alpha * x + (1.0 - alpha) * s
        out[k] = s
    return out


_SEED_SUFFIX = re.compile(r"-s\d+$")
DEFAULT_LOOKAHEAD_S = DEFAULT_REWARD_CONFIG.lookahead_s


def configuration(run_dir: Path) -> tuple[str, str]:
    """(key, label) of a run: its config.json policy, layers, training backend, ownship feature, reward
    weights, starting weights and rollout shape, else the folder name minus -s<seed>. Runs of one key are seeds of one
    configuration; runs that differ in any of these are not."""
    cfg_path = run_dir / "config.json"
    if cfg_path.is_file():
        try:
            cfg = json.loads(cfg_path.read_text())
            policy = str(cfg["policy"])
            if policy == "attention":  # the baseline has no encoder layers to tell runs apart
                key, label = "attention", "pure attention"
            else:
                layers = int(cfg.get("layers", cfg.get("policy_config", {}).get("layers", 1)))
                key, label = f"{policy}-{layers}", f"{layers}-layer {policy}"
            if "backend" in cfg:
                key, label = f"{key}@{cfg['backend']}", f"{label}, {cfg['backend']} backend"
            if cfg.get("signed_speed_deviation"):
                key, label = f"{key}+signed", f"{label}, signed speed deviation"
            for name, default in (("alpha_v", 1.0), ("alpha_conflict", 1.0), ("alpha_los", 1.0)):
                if cfg.get(name, default) != default:
                    key, label = f"{key}+{name}={cfg[name]:g}", f"{label}, {name} {cfg[name]:g}"
            if cfg.get("lookahead_s", DEFAULT_LOOKAHEAD_S) != DEFAULT_LOOKAHEAD_S:
                key, label = f"{key}+L={cfg['lookahead_s']:g}", f"{label}, L {cfg['lookahead_s']:g} s"
            for name, value in sorted((cfg.get("policy_config") or {}).items()):
                if name not in ("kind", "layers", "signed_speed_deviation") and value != _policy_defaults().get(name):
                    key, label = f"{key}+{name}={value}", f"{label}, {name} {value}"
            for name, value in sorted((cfg.get("ppo") or {}).items()):
                if value != _ppo_defaults().get(name, value):
                    key, label = f"{key}+{name}={value}", f"{label}, {name} {value}"
            if cfg.get("init_from"):  # labelled by the run (or file) it started from, not by a local path
                from marl_sa.rl.policy_file import run_name  # the rl layer's rule, lazily as for the defaults

                key, label = f"{key}<{cfg['init_from']}", f"{label}, from {run_name(str(cfg['init_from']))}"
            shape = (cfg.get("envs"), cfg.get("horizon"))
            if None not in shape and shape != PAPER_ROLLOUT:  # the same env-seconds cut another way still differ
                key, label = f"{key}/{shape[0]}x{shape[1]}", f"{label}, {shape[0]} envs x {shape[1]} s"
            return key, label
        except (ValueError, KeyError, TypeError):
            pass
    name = _SEED_SUFFIX.sub("", run_dir.resolve().name)
    return name, name


def _ppo_defaults() -> dict:
    """The trainer's PPO defaults: a run's config.json records every field, and those it changed tell
    configurations apart (imported here, not at the top: marl_sa.rl.ppo needs torch, the episode pictures do not)."""
    from dataclasses import asdict

    from marl_sa.rl.ppo import PPOConfig

    return asdict(PPOConfig())


def _policy_defaults() -> dict:
    from marl_sa.rl.policy import PolicyConfig

    return PolicyConfig().to_dict()


def read_curves(run_dir: Path) -> dict[str, np.ndarray]:
    path = run_dir / "metrics.csv"
    if not path.is_file():
        raise UsageError(f"{run_dir}: no metrics.csv (not a run folder of python -m marl_sa.train)")
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            fieldnames, rows = reader.fieldnames, list(reader)
    except OSError as err:
        raise UsageError(f"cannot read {path}: {err.strerror}") from err
    except (UnicodeDecodeError, csv.Error) as err:
        raise UsageError(f"{path}: not CSV text ({err}); the file is damaged") from err
    if fieldnames is None:
        raise UsageError(f"{path} is empty, without even its header: the run stopped before writing it; "
                         "start the run again, or leave this folder out")
    missing = {"update", "lambda_return", "entropy"} - set(fieldnames)
    if missing:
        raise UsageError(f"{path}: lacks column(s) {', '.join(sorted(missing))}")
    if not rows:
        raise UsageError(f"{path}: no update finished yet; plot the run after its first update")

    def col(name):
        try:
            return np.array([float(r[name]) if r[name] not in ("", "nan", None) else math.nan for r in rows])
        except ValueError as err:
            raise UsageError(f"{path}: column {name}: {err}; the file is damaged") from err

    curves = {"update": col("update"), "lambda_return": col("lambda_return"), "entropy": col("entropy")}
    if "env_steps" in fieldnames:
        curves["env_steps"] = col("env_steps")
    return curves


X_AXES = {"update": "update", "env-seconds": "env-seconds (simulated aircraft-environment seconds)"}


def run_folders(paths: Sequence[Path]) -> tuple[list[Path], list[Path]]:
    """(run folders, the rest): a run folder holds a metrics.csv; ``checkpoints/*`` also matches files."""
    runs = [Path(p) for p in paths if (Path(p) / "metrics.csv").is_file()]
    return runs, [Path(p) for p in paths if Path(p) not in runs]


def plot_curves(run_dirs: Sequence[Path], out_png: Path, alpha: float = EMA_ALPHA, x: str = "update") -> Path:
    """lambda-return and entropy per update (or env-second): per configuration the EMA-smoothed mean over seeds,
    min-max band."""
    groups: dict[str, tuple[str, list[dict]]] = {}
    for d in run_dirs:
        key, label = configuration(Path(d))
        curves = read_curves(Path(d))
        if x == "env-seconds":
            if "env_steps" not in curves:
                raise UsageError(f"{d}: its metrics.csv has no env_steps column for --x env-seconds")
            curves["update"] = curves["env_steps"]
        groups.setdefault(key, (label, []))[1].append(curves)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), dpi=120)
    colours = plt.get_cmap("tab10")
    for c, (_, (label, runs)) in enumerate(sorted(groups.items())):
        updates = np.unique(np.concatenate([r["update"] for r in runs]))
        for ax, metric in zip(axes, ("lambda_return", "entropy"), strict=True):
            grid = np.full((len(runs), len(updates)), np.nan)
            for k, r in enumerate(runs):
                grid[k, np.searchsorted(updates, r["update"])] = ema(r[metric], alpha)
            with np.errstate(all="ignore"), _quiet_nan_warnings():
                mean, lo, hi = np.nanmean(grid, 0), np.nanmin(grid, 0), np.nanmax(grid, 0)
            seeds = f"{len(runs)} seed" + ("s" if len(runs) > 1 else "")
            ax.plot(updates, mean, color=colours(c % 10), lw=1.6, label=f"{label} ({seeds})")
            ax.fill_between(updates, lo, hi, color=colours(c % 10), alpha=0.2, lw=0)
    for ax, title, ylabel in zip(axes, ("(a) lambda-return", "(b) policy entropy"),
                                 ("mean lambda-return", "entropy (nats)"), strict=True):
        ax.set_title(title)
        ax.set_xlabel(X_AXES[x])
        ax.set_ylabel(ylabel)
        ax.grid(True, lw=0.3, alpha=0.5)
    # Below both panels, one configuration a line: labels are long and would hide the curves inside a panel.
    handles, labels = axes[0].get_legend_handles_labels()
    legend_in = 0.2 * len(labels) + 0.3
    fig.set_figheight(4.2 + legend_in)
    fig.legend(handles, labels, loc="lower center", ncol=1, fontsize=8, frameon=False)
    fig.suptitle(f"Training curves: mean over seeds, min-max band, EMA alpha = {alpha:g}", fontsize=10)
    fig.tight_layout(rect=(0.0, legend_in / (4.2 + legend_in), 1.0, 1.0))
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png


class _quiet_nan_warnings:
    """All-NaN columns (an update no seed reached) are expected: no RuntimeWarning for them."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", category=RuntimeWarning)

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


# ---------------------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="python -m marl_sa.plots", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    e = sub.add_parser("episode", help="one replayed episode, top-down (PNG, optionally GIF)")
    e.add_argument("dir", type=Path, help="an evaluation folder (python -m marl_sa.evaluate --out)")
    e.add_argument("scenario", help="the scenario's name (file name without .scn)")
    e.add_argument("--policy", default=None, help="whose track (needed when several policies have one)")
    e.add_argument("--gif", action="store_true", help="also write an animated GIF (beside the PNG)")
    e.add_argument("--frames", type=int, default=GIF_FRAMES, help=f"GIF frames (default {GIF_FRAMES})")
    e.add_argument("--out", type=Path, default=None, help="PNG path (default DIR/plots/<policy>/<scenario>.png)")
    c = sub.add_parser("curves", help="training curves of run folders (lambda-return, entropy)")
    c.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    c.add_argument("--out", type=Path, required=True, metavar="PNG")
    c.add_argument("--alpha", type=float, default=EMA_ALPHA, help=f"EMA smoothing (default {EMA_ALPHA})")
    c.add_argument("--x", choices=tuple(X_AXES), default="update", help="x axis: update (default) or env-seconds "
                   "(runs whose updates differ in env-seconds compare on the same axis)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "curves" and not 0.0 < args.alpha <= 1.0:
        parser.error(f"--alpha {args.alpha}: the EMA weight of each new update must lie in (0, 1]")
    if args.command == "episode" and args.gif and args.frames < 2:
        parser.error(f"--frames {args.frames}: an animation needs at least 2 frames")
    try:
        if args.command == "episode":
            ep, tag = load_episode(args.dir, args.scenario, args.policy)
            png = args.out or args.dir / "plots" / tag / f"{args.scenario}.png"
            print(plot_episode(ep, args.scenario, tag, png))
            if args.gif:
                print(animate_episode(ep, args.scenario, tag, png.with_suffix(".gif"), args.frames))
        else:
            runs, others = run_folders(args.runs)
            if not runs:
                raise UsageError(f"no run folder (with a metrics.csv of python -m marl_sa.train) among "
                                 f"{', '.join(map(str, args.runs[:4]))}" + (", ..." if len(args.runs) > 4 else ""))
            if others:
                print(f"skipped {len(others)} path(s) that are not run folders: "
                      f"{', '.join(map(str, others[:4]))}" + (", ..." if len(others) > 4 else ""), file=sys.stderr)
            print(plot_curves(runs, args.out, args.alpha, args.x))
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as e:  # --out under a file, a folder one cannot write to
        if e.filename is None:  # not about a file or folder
            raise
        print(f"error: cannot write {e.filename}: {e.strerror}: give an --out you can write to", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
