"""``python -m marl_sa.evaluate``: replay BlueSky scenario files with the MARLSA plugin advising, and write
the paper's results table (``tab:model-safety``).

    python -m marl_sa.evaluate --policy none mvp runs/transformer-1-s0/policy.safetensors \\
        --scenarios scenarios/a scenarios/b --out runs/eval
    python -m marl_sa.evaluate --policy none --cases a,b,c --episodes 20 --seed 0 --out runs/eval
    python -m marl_sa.evaluate merge runs/eval-1 runs/eval-2 --out runs/eval-all

Each ``.scn`` file is one episode, replayed in a detached BlueSky (one per worker process, reused across
episodes with a reset between them) with the plugin loaded and driven through its stack commands only:
``MARLSA POLICY``, ``MARLSA ON``, ``MARLSA LOG`` (tracks), ``MARLSA METRICS`` at the end. The file's
commands are fed to BlueSky's stack at their time stamps, exactly when ``IC`` would release them (at the
first step that starts at or after the stamp), at ``DT 1``. The harness does not use ``IC`` itself: IC
resets the simulation inside the stack pass, which drops the commands stacked during that pass (MVP's
``ASAS ON`` among them), it rewrites a file's suffix to lower-case ``.scn`` (``CIRCLE12.SCN`` is "not
found") and it skips lines it cannot read with a print nobody sees; reading the file here lets a bad line
be reported with its number. A line BlueSky rejects, or a file that creates no aircraft, makes the episode
a ``failed: <reason>`` row (``--lenient``: a warning instead); so does a worker that dies or hangs, and
the other episodes go on. A file that sets up BlueSky's own conflict resolution (ASAS, RESO, RMETHH, ...)
gets a BlueSky of its own, since BlueSky's reset does not undo all of that (see ``CDR_COMMANDS``).

An episode ends when every command has been issued and no aircraft is left, or at its time limit: by
default the generator's expected duration plus the plugin's 20 min arrival buffer and 5 min (files of
marl_sa.core.airspace), else 4 h of simulated time. Outputs in ``--out``:

- ``episodes.csv``: one row per (policy, scenario), appended and flushed as each episode finishes, so an
  interrupted run leaves a valid file and the same command resumes it;
- ``tracks/<policy>/<scenario>.csv``: per-second trajectories (the plugin's log), by default for batches
  of up to 50 episodes;
- ``summary.csv`` and ``summary.md``: mean +- std (population) of NMACs, speed adherence and LoS time per
  case and density bin, per case and overall, one column group per policy;
- ``logs/worker-<k>.log``: what BlueSky printed in each worker.

Exit status: 0 when every row of episodes.csv is ok; 1 when any row failed (its status says why) or a
policy could not be loaded in BlueSky; 2 for bad arguments or input, a --policy checkpoint that cannot be loaded
among them (its files, header, SHA-256 and shapes are checked before any worker starts); 130 when interrupted
(rerun to resume). Worker
processes die with the evaluation: killing it leaves none behind.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import glob
import math
import multiprocessing as mp
import os
import re
import signal
import sys
import tempfile
import time
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import wait as wait_for
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from marl_sa.core import airspace
from marl_sa.procs import clip, die_with_parent
from marl_sa.rl.policy_file import CheckpointError, check_policy
from marl_sa.scenarios import MAX_EPISODES, write_set

if TYPE_CHECKING:
    import pandas as pd

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

DEFAULT_TIME_LIMIT_S = 4.0 * 3600.0  # files whose expected duration is unknown
MAX_TIME_LIMIT_S = 7 * 24 * 3600.0  # a week of simulated time: beyond any scenario, within any clock's range
WORKERS_PER_CORE_MAX = 4  # each worker is a BlueSky of a few hundred MB at full speed on a core
ETA_BUFFER_S = 20.0 * 60.0  # the plugin removes an aircraft this long after its expected arrival
TIME_LIMIT_MARGIN_S = 5.0 * 60.0
TRACKS_AUTO_MAX = 50  # tracks are on by default for batches of up to this many episodes
STALL_STEPS = 200  # steps without simulated time advancing: the file held or quit the simulation
# A worker says how far its simulation has got every PROGRESS_S of wall time. One whose simulated time has not
# advanced for WALL_GUARD_BASE_S (plus an allowance for stacking a long file's commands, which happens inside
# single steps) is hung; one that advances, however slowly, is not.
PROGRESS_S = 5.0
WALL_GUARD_BASE_S, WALL_GUARD_PER_COMMAND_S = 120.0, 0.01
BASELINES = ("none", "mvp")
DEVICES = ("cpu", "cuda", "auto")  # marl_sa.rl.policy.DEVICES, named here so that the command line needs no torch
# A file that sets up BlueSky's own conflict detection or resolution runs in a BlueSky of its own, started
# for it and retired after it: BlueSky's reset leaves some of that state behind (MVP's RMETHH/RMETHV switches
# live on the resolver and survive a reset; measured on super16.scn: LoS 4 s in a fresh BlueSky, 7,510 s
# after an episode of the mvp baseline; funnel3.5.scn: LoS 635 s fresh, 590 s after CIRCLE12.SCN).
# The files of marl_sa.core.airspace hold none of these commands and share one BlueSky per worker.
CDR_COMMANDS = frozenset({"ASAS", "CDMETHOD", "RESO", "RESOOFF", "NORESO", "RMETHH", "RMETHV", "RFACH", "RESOFACH",
                          "HRFAC", "HRESOFAC", "RFACV", "RESOFACV", "RSZONER", "RESOZONER", "RSZONEDH",
                          "RESOZONEDH", "PRIORULES"})

# speed_adherence counts |cas - desired| <= 10 kt (inclusive, with metrics.ADHERENCE_MARGIN_MPS so that float noise
# cannot decide it); speed_adherence_strict counts < 10 kt: the paper's "within 10 kt" allows both.
METRIC_COLUMNS = ("density", "aircraft", "nmacs", "los_time_s", "speed_adherence", "speed_adherence_strict",
                  "sim_time_s", "hover_share", "removed_destination", "removed_eta", "removed_nmac",
                  "removed_stopped_in_los")
COLUMNS = ("policy", "weights_seed", "scenario", "case", "seed", "index", "nominal_density", *METRIC_COLUMNS,
           "actions", "stop_in_los", "backend", "wall_s", "status", "ended", "time_limit_s", "warnings", "policy_spec",
           "path")

# The summary's metrics, in the paper's column order, with the labels of tab:model-safety.
SUMMARY_METRICS = (("nmacs", "NMACs"), ("speed_adherence", "Speed Adher."), ("los_time_s", "LoS Time (s)"))
ENVIRONMENT_LABELS = {"training": "Training", "a": "Case (a)", "b": "Case (b)", "c": "Case (c)", "": "Other"}
# Density bins of tab:model-safety: (upper bound inclusive, label); case c has fewer aircraft.
DENSITY_BINS = {"c": ((3, "<=3"), (6, "4-6"), (math.inf, "7+"))}
DEFAULT_DENSITY_BINS = ((5, "<=5"), (10, "6-10"), (math.inf, "11+"))


class UsageError(Exception):
    """A bad argument or input: reported as one line on stderr, exit code 2."""


# ----------------------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Policy:
    """A policy column: ``tag`` names it in the outputs, ``spec`` is what ``MARLSA POLICY`` is given, ``seed``
    which of the column's weight seeds it is ("" for a column of one)."""

    tag: str
    spec: str
    seed: str = ""

    @property
    def label(self) -> str:
        return f"{self.tag}-s{self.seed}" if self.seed else self.tag


@dataclass(frozen=True)
class Command:
    time_s: float
    line_no: int
    text: str


@dataclass(frozen=True)
class Scenario:
    """One .scn file read as BlueSky's scenario reader would, plus what is known of its origin."""

    path: Path
    name: str
    case: str = ""
    seed: int | None = None
    index: int | None = None
    commands: tuple[Command, ...] = ()
    problems: tuple[str, ...] = ()  # lines BlueSky's reader would skip without a word, or refuse
    expected_duration_s: float | None = None
    unreadable: str | None = None  # why the file cannot be read at all
    nominal_density: int | None = None  # airspace.nominal_density of its plan, when it is a marl_sa file
    notes: tuple[str, ...] = ()  # what the harness changed that BlueSky would not notice (repeated lines)


def _tag_safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", text).strip("_") or "policy"


def resolve_checkpoint(spec: str) -> Path:
    """The checkpoint file a spec names: the path itself, ``PATH.safetensors``, or ``DIR/policy.safetensors``."""
    path = Path(spec).expanduser()
    candidates = [path]
    if path.is_dir():
        candidates = [path / "policy.safetensors"]
    elif path.suffix not in (".safetensors", ".json"):
        candidates.append(path.with_name(path.name + ".safetensors"))
    for c in candidates:
        if c.is_file():
            return c.resolve()
    raise UsageError(f"--policy {spec}: no checkpoint at {path} (give a .safetensors file written by "
                     "python -m marl_sa.train, its run folder, or one of the baselines none, mvp)")


def resolve_policies(specs: Sequence[str], seeds: Sequence[str] = ()) -> list[Policy]:
    """``none``, ``mvp``, a checkpoint, or ``TAG=checkpoint``; tags are unique and safe as folder names.

    A checkpoint path with ``{seed}`` in it is one column of several weight seeds, one per entry of ``seeds``
    (``checkpoints/transformer-1-s{seed}`` with seeds 0, 1, 2); its tag leaves the seed out."""
    out: list[Policy] = []
    templated = False
    for raw in specs:
        tag, sep, spec = raw.partition("=")
        if not sep or not tag or Path(raw).exists():
            tag, spec = "", raw
        if spec.lower() in BASELINES:
            out.append(Policy(_tag_safe(tag) if tag else spec.lower(), spec.lower()))
            continue
        if "{seed}" in spec:
            templated = True
            if not seeds:
                raise UsageError(f"--policy {raw}: {{seed}} in a path needs --seeds (for example --seeds 0,1,2)")
            for seed in seeds:
                path = resolve_checkpoint(spec.replace("{seed}", seed))
                name = Path(spec).name if Path(spec).suffix not in (".safetensors", ".json") else \
                    Path(spec).parent.name
                default = re.sub(r"[-_.]*s?\{seed\}", "", name).strip("-_.") or "policy"
                out.append(Policy(_tag_safe(tag or default), str(path), seed))
            continue
        path = resolve_checkpoint(spec)
        if not tag:
            # runs/transformer-1-s0/policy.safetensors -> transformer-1-s0
            tag = path.parent.name if path.stem in ("policy", "checkpoint_last") else path.stem
        out.append(Policy(_tag_safe(tag), str(path)))
    if seeds and not templated:
        raise UsageError("--seeds: no --policy path holds {seed} (for example checkpoints/transformer-1-s{seed})")
    labels = [p.label for p in out]
    dup = sorted({t for t in labels if labels.count(t) > 1})
    if dup:
        raise UsageError(f"--policy: two policies would both be called {dup[0]!r}; name them with TAG=PATH")
    return out


def check_policy_files(policies: Sequence[Policy]) -> None:
    """Refuse a checkpoint that the plugin could not load, before any worker starts: its files, its header and
    JSON, the layout and SHA-256 of its weights and their shapes against its config, all read without torch
    (marl_sa.rl.policy_file). What only torch can judge (the config's own rules) is found by the worker."""
    for p in policies:
        if p.spec not in BASELINES:
            try:
                check_policy(p.spec)
            except CheckpointError as err:
                raise UsageError(f"--policy {p.label}: {err}") from None


def find_scenarios(patterns: Iterable[str]) -> list[Path]:
    """Files named by folders (their *.scn, any case), files, or glob patterns; sorted, unique."""
    found: list[Path] = []
    for pattern in patterns:
        p = Path(pattern).expanduser()
        if p.is_dir():
            matches = [q for q in p.iterdir() if q.is_file() and q.suffix.lower() == ".scn"]
        elif p.is_file():
            matches = [p]
        else:
            matches = [Path(q) for q in glob.glob(str(p), recursive=True) if Path(q).is_file()]
        if not matches:
            raise UsageError(f"--scenarios {pattern}: no .scn files there")
        found += sorted(matches, key=_natural_key)
    unique = list(dict.fromkeys(q.resolve() for q in found))
    by_name: dict[str, Path] = {}
    for q in unique:
        name = scenario_name(q)
        if name in by_name:
            raise UsageError(f"two scenario files are both called {name!r} ({by_name[name]} and {q}): "
                             "evaluate them into separate --out folders")
        by_name[name] = q
    return unique


def scenario_name(path: Path) -> str:
    return path.stem


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def parse_scn(text: str) -> tuple[list[Command], list[str]]:
    """The commands of a scenario file as BlueSky's reader takes them, and the lines it would skip.

    As ``bluesky.stack.simstack.readscn``: blank, short (< 10 characters) and ``#`` lines are skipped, a
    trailing backslash continues a line, ``#`` starts a comment, ``HH:MM:SS.ss>`` stamps each line, and the
    commands are sorted by time (stably). Where BlueSky silently drops a line without a readable stamp, the
    line is reported here.
    """
    commands: list[Command] = []
    problems: list[str] = []
    prev, prev_no = "", 0
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if len(line) < 10 or line[0] == "#":
            continue
        start_no = prev_no or no
        line = prev + line
        if line[-1] == "\\":
            prev, prev_no = f"{line[:-1].strip()} ", start_no
            continue
        prev, prev_no = "", 0
        line = line.split("#")[0].strip()
        try:
            i = line.index(">")
            h, m, s = line[:i].strip().split(":")
            t_s = int(h) * 3600.0 + int(m) * 60.0 + float(s)
        except ValueError:
            problems.append(f"line {start_no}: no time stamp HH:MM:SS.ss> in {clip(line)!r}")
            continue
        cmd = line[i + 1:].strip()
        if cmd:
            commands.append(Command(t_s, start_no, cmd))
    commands.sort(key=lambda c: c.time_s)
    return commands, problems


def drop_repeats(commands: Sequence[Command]) -> tuple[list[Command], list[str], list[str]]:
    """The commands less repeats, the problem they make (a line BlueSky would refuse), and a note on the rest.

    A second ``CRE`` of a callsign at the time stamp of its first (no ``DEL`` between) fails in BlueSky with
    "already exists", but not before the waypoints that follow pile onto the first aircraft's route, whose
    cost grows with its length (a file of repeated blocks took minutes, then hung). So both go: such a ``CRE``
    (a problem, as any refused line) and any later line that repeats an earlier one word for word at the same
    time stamp (a note: BlueSky would do the same thing twice). Linear in the length of the file."""
    kept: list[Command] = []
    created: dict[str, tuple[float, int]] = {}  # callsign -> (time stamp, line) of its live CRE
    seen: set[tuple[int, float, str]] = set()
    deletes = 0  # a line after a DEL may mean something again: repeats count between DELs only
    dup_cre: list[tuple[Command, int]] = []
    repeats: list[Command] = []
    for c in commands:
        text = " ".join(c.text.upper().replace(",", " ").split())
        words = text.split()
        if words and words[0] in ("CRE", "CREATE") and len(words) > 1:
            first = created.get(words[1])
            if first is not None and first[0] == c.time_s:
                dup_cre.append((c, first[1]))
                continue
            created[words[1]] = (c.time_s, c.line_no)
        elif words and words[0] in ("DEL", "DELETE"):
            for cs in words[1:]:
                created.pop(cs, None)
            deletes += 1
        key = (deletes, c.time_s, text)
        if key in seen:
            repeats.append(c)
            continue
        seen.add(key)
        kept.append(c)
    problems, notes = [], []
    if dup_cre:
        c, first = dup_cre[0]
        more = f" ({len(dup_cre) - 1} more such lines)" if len(dup_cre) > 1 else ""
        problems.append(f"line {c.line_no}: {clip(c.text, 60)!r} creates {c.text.replace(',', ' ').split()[1]} "
                        f"again at the time of line {first}: BlueSky refuses it (already exists){more}")
    if repeats:
        more = f" ({len(repeats) - 1} more such lines)" if len(repeats) > 1 else ""
        notes.append(f"line {repeats[0].line_no}: {clip(repeats[0].text, 60)!r} repeats an earlier line at the same "
                     f"time stamp and is left out{more}")
    return kept, problems, notes


def _resolve_calls(command: Command, folder: Path) -> Command:
    """``PCALL``/``CALL`` of a neighbour file, made absolute: BlueSky resolves a relative name against its own
    scenario folder (the harness's workdir), where the caller's neighbours are not. BlueSky forces the
    ``.scn`` suffix, as here; a name that is no file beside the caller is left for BlueSky to look up."""
    parts = []
    for part in command.text.split(";"):
        words = part.split()
        if len(words) >= 2 and words[0].upper() in ("PCALL", "CALL"):
            # PCALL KL204 myproc (a procedure file called for an aircraft) names the file second.
            for k in (1, 2)[: len(words) - 1]:
                name = words[k].strip('"')
                candidate = (folder / name).with_suffix(".scn")
                if not Path(name).is_absolute() and candidate.is_file():
                    words[k] = _quote(str(candidate.resolve()))
                    part = " ".join(words)
                    break
        parts.append(part)
    text = ";".join(parts)
    return command if text == command.text else Command(command.time_s, command.line_no, text)


_NAME_RE = re.compile(r"^(?P<case>[A-Za-z]+)_(?P<seed>\d+)_(?P<index>\d+)$")


def load_scenario(path: Path) -> Scenario:
    """Read a file: its commands, its origin (marl_sa header, else the file name) and expected duration."""
    name = scenario_name(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        return Scenario(path, name, unreadable=f"not a text file (byte {e.start} is not UTF-8)")
    except OSError as e:
        return Scenario(path, name, unreadable=f"cannot read the file ({e.strerror})")
    commands, problems = parse_scn(text)
    commands, refused, notes = drop_repeats(commands)
    problems += refused
    commands = [_resolve_calls(c, path.parent) for c in commands]
    case, seed, index, expected, nominal = "", None, None, None, None
    try:
        meta = airspace.parse_scn_header(text)
        case, seed, index = str(meta["case"]), int(meta["seed"]), int(meta["index"])
        if isinstance(meta.get("expected_duration_s"), float):
            expected = meta["expected_duration_s"]
        if meta.get("generator_version") == airspace.GENERATOR_VERSION and case in airspace.CASES:
            plan = airspace.plan_episode(case, seed, index)
            if airspace.to_scn(plan) == text:  # the very file the generator writes: its plan is known
                expected = airspace.expected_duration_s(plan) if expected is None else expected
                nominal = airspace.nominal_density(plan)
    except (ValueError, KeyError):
        m = _NAME_RE.match(name)
        if m and m["case"] in airspace.CASES:
            case, seed, index = m["case"], int(m["seed"]), int(m["index"])
    return Scenario(path, name, case, seed, index, tuple(commands), tuple(problems), expected, notes=tuple(notes),
                    nominal_density=nominal)


def time_limit_s(scenario: Scenario, override_s: float | None) -> float:
    if override_s is not None:
        return float(override_s)
    if scenario.expected_duration_s is not None:
        return math.ceil(scenario.expected_duration_s + ETA_BUFFER_S + TIME_LIMIT_MARGIN_S)
    return DEFAULT_TIME_LIMIT_S


# --------------------------------------------------------------------------------- the worker side


def _quote(text: str) -> str:
    return f'"{text}"' if re.search(r"[\s,]", text) else text


def run_episode(simulation, job: dict, progress=None) -> dict:
    """Replay one scenario in this process's BlueSky; returns the plugin's metrics or an error.

    ``simulation`` is a :class:`marl_sa.adapter.sim.Simulation`; ``job`` holds the policy spec, the commands
    ``[(time_s, line_no, text)]``, the time limit, the track and metrics paths and ``strict``.
    ``progress(sim_time_s)``, if given, is called every ``job["progress_s"]`` (default PROGRESS_S) of wall time.
    """
    from marl_sa.adapter import sim
    from marl_sa.deploy.advisor import current_host

    t_wall = time.perf_counter()
    commands = [Command(*c) for c in job["commands"]]
    # BlueSky echoes a failed command as "<command line>\n<what was wrong>": map lines back to the file.
    line_of: dict[str, int] = {}
    for c in commands:
        for part in c.text.split(";"):
            line_of.setdefault(part.strip(), c.line_no)
    own = [f"MARLSA POLICY {_quote(job['policy_spec'])}", "MARLSA ON"]
    if job.get("stop_in_los"):
        own.append("MARLSA STOPLOS ON")
    if job.get("sample_seed") is not None:
        own.append(f"MARLSA SAMPLE ON {job['sample_seed']}")
    if job.get("track_path"):
        own.append(f"MARLSA LOG {_quote(job['track_path'])}")
    rejected: list[str] = list(job.get("file_problems", ()))  # lines skipped by the reader or refused by BlueSky
    warnings: list[str] = rejected + list(job.get("file_warnings", ()))
    result = {"ended": "", "error": None, "policy_error": None, "warnings": warnings, "metrics": None}

    def check(messages: list[str]) -> str | None:
        for msg in messages:
            head, _, said = msg.partition("\n")
            head, said = head.strip(), said.removeprefix("Syntax error: ").strip()
            why = clip(said, 300)
            if why and head in own:
                if head.startswith("MARLSA POLICY"):
                    # Said once per policy, so whole (its hint is at the end); the plugin's fallback ("keeping
                    # policy none") does not happen here: the policy is dropped from the evaluation.
                    result["policy_error"] = said.split("; keeping policy ")[0]
                return f"{' '.join(head.split()[:2])} failed: {why}"
            if why and head in line_of:
                problem = f"line {line_of[head]} {clip(head, 60)!r}: {why}"
                if job["strict"]:
                    return problem
                warnings.append(problem)
                rejected.append(problem)
            elif msg.startswith("MARLSA: advisory cycle failed"):
                if job["strict"]:
                    return clip(msg, 300)
                warnings.append(clip(msg, 200))
        return None

    simulation.reset(job["bluesky_seed"])
    sim.take_messages()
    host = current_host()  # the plugin's: what it said once this episode is in host.notices
    sim.stack(*own)
    i, n_cmd = 0, len(commands)
    limit_s = job["time_limit_s"]
    last_t, stalled = -1.0, 0
    error = None
    progress_s = float(job.get("progress_s", PROGRESS_S))
    next_progress = time.perf_counter() + progress_s
    while True:
        now = simulation.time_s()
        while i < n_cmd and commands[i].time_s <= now:
            sim.stack(commands[i].text)
            i += 1
        simulation.step()
        error = check(sim.take_messages())
        if error:
            break
        if host is not None and host.invalid_states:
            error = host.invalid_states[0].removeprefix("MARLSA: ")
            break
        now = simulation.time_s()
        if progress is not None and time.perf_counter() >= next_progress:
            progress(now)
            next_progress = time.perf_counter() + progress_s
        stalled = stalled + 1 if now <= last_t else 0
        last_t = now
        if stalled >= STALL_STEPS:
            error = f"the simulation stopped advancing at {now:g} s (HOLD or QUIT in the file?)"
            break
        if i == n_cmd and simulation.snapshot().n == 0:
            result["ended"] = "all_gone"
            break
        if now >= limit_s:
            result["ended"] = "time_limit"
            break
    # Collect the metrics whatever happened, then leave the plugin idle for the next episode's reset.
    metrics_path = Path(job["metrics_path"])
    metrics_path.unlink(missing_ok=True)
    sim.stack(f"MARLSA METRICS {_quote(str(metrics_path))}", "MARLSA LOG OFF", "MARLSA OFF", "MARLSA STOPLOS OFF",
              "MARLSA SAMPLE OFF")
    simulation.step()
    sim.take_messages()
    if metrics_path.exists():
        with open(metrics_path, newline="") as f:
            result["metrics"] = next(csv.DictReader(f), None)
    if host is not None:  # the plugin's notices (resolution on, unknown types, ...) belong to the row
        warnings += [clip(t.removeprefix("MARLSA: "), 300) for t in host.notices
                     if not t.startswith(("MARLSA: advisory cycle failed", "MARLSA: invalid state"))]
    if error is None and result["metrics"] is None:
        error = "MARLSA METRICS wrote no metrics file"
    if error is None and int(float(result["metrics"]["aircraft"])) == 0:
        if rejected:
            error = (f"the file created no aircraft; {len(rejected)} of its lines were skipped or rejected (see "
                     f"warnings), first {rejected[0]}")
        else:
            used = list(dict.fromkeys(c.text.split()[0].upper() for c in commands if c.text.split()))
            error = (f"the file created no aircraft (its commands: {', '.join(used[:8])}"
                     + (", ..." if len(used) > 8 else "") + "; BlueSky drops a command it does not know, such as "
                     "one of a plugin that is not loaded: see --plugins)")
    result["error"] = error
    result["wall_s"] = time.perf_counter() - t_wall
    return result


def _worker_main(conn, workdir: str, log_path: str, plugins: tuple[str, ...] = (), parent_pid: int | None = None
                 ) -> None:
    """A worker process: one BlueSky, episodes in, results out, until told to stop or the pipe closes."""
    if parent_pid is not None:
        die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us
    # The workers are the parallelism: a policy's torch threads beyond one only fight BlueSky and each
    # other for the cores (measured: a 1-layer network's tick took 5 to 10 times longer with 2 threads
    # than with 1 on a 2-core machine with two workers busy). Set before anything imports torch.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    log = open(log_path, "a", buffering=1)  # noqa: SIM115 - the process's stdout/stderr until it exits
    os.dup2(log.fileno(), 1)
    os.dup2(log.fileno(), 2)
    sys.stdout = sys.stderr = log
    try:
        from marl_sa.adapter import sim

        t0 = time.perf_counter()
        simulation = sim.Simulation(workdir, plugins=("MARLSA", *plugins))
        conn.send(("ready", time.perf_counter() - t0))
    except Exception as exc:
        conn.send(("init_failed", f"{type(exc).__name__}: {exc}"))
        return
    with tempfile.TemporaryDirectory(prefix="marl-sa-eval-") as tmp:
        while True:
            try:
                job = conn.recv()
            except EOFError:
                job = None
            if job is None:
                break
            job["metrics_path"] = str(Path(tmp) / "metrics.csv")
            try:
                result = run_episode(simulation, job, progress=lambda t: conn.send(("progress", t)))
            except Exception as exc:
                import traceback

                traceback.print_exc()
                why = f"{type(exc).__name__}: {clip(exc, 200)}"
                result = {"error": f"the simulation broke ({why}; traceback in logs/{Path(log_path).name})",
                          "metrics": None, "ended": "",
                          "warnings": [], "policy_error": None, "wall_s": 0.0, "restart": True}
                conn.send(("done", result))
                break  # BlueSky may be left half-updated: the parent starts a fresh worker
            conn.send(("done", result))
    log.flush()
    os._exit(0)  # nothing of BlueSky's needs saving; its interpreter teardown alone takes a second or more


# --------------------------------------------------------------------------------- the parent side


@dataclass
class _Worker:
    k: int
    process: mp.Process
    conn: object
    ready: bool = False
    job: tuple | None = None
    started_s: float = 0.0
    sim_time_s: float = -1.0  # how far the job's simulation has got, as last reported
    advanced_s: float = 0.0  # when (monotonic) it last advanced
    episodes: int = 0
    ran_alone: bool = False  # it ran a file that needs a BlueSky of its own: it takes no other

    def fits(self, job: dict) -> bool:
        return self.episodes == 0 or not (job["fresh"] or self.ran_alone)


@dataclass
class _Run:
    """Book-keeping of one evaluation: episodes done and failed, policies the plugin could not load."""

    out: Path
    total: int
    done: int = 0
    failed: int = 0
    broken_policies: dict[str, str] = field(default_factory=dict)


def read_rows(path: Path) -> list[dict]:
    """The rows of an episodes.csv (a torn last line, from a kill mid-write, is dropped)."""
    if not path.exists():
        return []
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    return list(csv.DictReader(text.splitlines()))


def _open_rows(path: Path, retry_failed: bool) -> tuple[list[dict], object]:
    """Existing rows (for resume) and the file opened for appending, header written when new."""
    rows = []
    if path.exists() and path.stat().st_size:
        with open(path, newline="") as f:
            header = next(csv.reader(f), [])
        if tuple(header) != COLUMNS:
            raise UsageError(f"{path} has other columns than this version writes (a merged or older "
                             "folder?): choose another --out")
        rows = read_rows(path)
        keep = [r for r in rows if not (retry_failed and r["status"] != "ok")]
        text = path.read_text()
        if len(keep) != len(rows) or (text and not text.endswith("\n")):
            _write_rows(path, keep)
        rows = keep
    f = open(path, "a", newline="")  # noqa: SIM115 - appended to as episodes finish
    if f.tell() == 0:
        csv.writer(f).writerow(COLUMNS)
        f.flush()
    return rows, f


def _write_rows(path: Path, rows: Sequence[dict], columns: Sequence[str] = COLUMNS) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return str(value)


def recorded_path(path: str | Path) -> str:
    """A file as a row records it: relative to the working directory where it lies under it, so that a
    committed results folder names the committed checkpoints and scenarios wherever the repository is cloned
    (``python -m marl_sa.verify`` flies such rows again); absolute otherwise, and a baseline's name as it is."""
    if str(path).lower() in BASELINES:
        return str(path)
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _episode_row(policy: Policy, scenario: Scenario, job: dict, result: dict | None, status: str) -> dict:
    row = {c: "" for c in COLUMNS}
    row.update(policy=policy.tag, weights_seed=policy.seed, scenario=scenario.name, case=scenario.case,
               seed=_fmt(scenario.seed), index=_fmt(scenario.index), nominal_density=_fmt(scenario.nominal_density),
               status=status, time_limit_s=_fmt(float(job["time_limit_s"])),
               policy_spec=recorded_path(policy.spec), path=recorded_path(scenario.path), actions=job["actions"],
               backend=job.get("backend", "bluesky"),
               stop_in_los="on" if job["stop_in_los"] else "off")
    if result is not None:
        row["wall_s"] = f"{result.get('wall_s', 0.0):.2f}"
        row["ended"] = result.get("ended") or ""
        row["warnings"] = " | ".join(result.get("warnings") or [])
        if status == "ok" and result.get("metrics"):
            for c in METRIC_COLUMNS:
                row[c] = result["metrics"].get(c, "")
    return row


def recorder(writer, rows_file, run: _Run, echo):
    """``record(policy, scenario, job, result, status, note=None)``: the episode's row appended and flushed at
    once (a kill loses no finished episode), counted in ``run`` and said in one line, ending in ``note`` or
    the wall time; it returns the row. Every runner of episodes writes its rows through one."""

    def record(policy: Policy, scenario: Scenario, job: dict, result: dict | None, status: str,
               note: str | None = None) -> dict:
        row = _episode_row(policy, scenario, job, result, status)
        writer.writerow(row)
        rows_file.flush()
        run.done += 1
        run.failed += status != "ok"
        metrics = (f"nmacs {_float(row['nmacs']):.0f}, LoS {_float(row['los_time_s']):.0f} s, adherence "
                   f"{_float(row['speed_adherence']):.3f}, density {_float(row['density']):.0f}"
                   if status == "ok" else status)
        echo(f"[{run.done}/{run.total}] {policy.label} {scenario.name}: {metrics} "
             f"({note or (row['wall_s'] or '-') + ' s'})")
        return row

    return record


def _spawn(ctx, k: int, workdir: Path, logs: Path, plugins: tuple[str, ...]) -> _Worker:
    parent, child = ctx.Pipe()
    p = ctx.Process(target=_worker_main, args=(child, str(workdir), str(logs / f"worker-{k}.log"), plugins,
                                               os.getpid()), name=f"marl-sa-eval-{k}", daemon=True)
    p.start()
    child.close()
    return _Worker(k, p, parent)


def _stop(workers: Iterable[_Worker]) -> None:
    workers = list(workers)
    for w in workers:
        with contextlib.suppress(OSError, BrokenPipeError):
            w.conn.send(None)
    deadline = time.monotonic() + 3.0
    for w in workers:
        w.process.join(max(0.0, deadline - time.monotonic()))
        if w.process.is_alive():
            w.process.terminate()
            w.process.join(2.0)
        if w.process.is_alive():
            w.process.kill()
            w.process.join()


def _poll(w: _Worker, ready: list) -> tuple[str, object] | None:
    """What a worker has to say: ("ready" | "done" | "init_failed", payload), ("lost", why), or None.

    Progress reports are taken here and never returned."""
    while w.conn in ready or w.process.sentinel in ready:
        if w.conn.poll():
            with contextlib.suppress(EOFError, OSError):
                kind, payload = w.conn.recv()
                if kind != "progress":
                    return kind, payload
                if payload > w.sim_time_s:
                    w.sim_time_s, w.advanced_s = float(payload), time.monotonic()
                continue
        if w.process.is_alive() and w.process.sentinel not in ready:
            break
        w.process.join(1.0)
        return "lost", f"the worker process died (exit code {w.process.exitcode})" + _reached(w)
    if w.job is not None and time.monotonic() - w.advanced_s > _wall_guard_s(w.job[2]):
        return "lost", (f"hung: its simulated time did not advance for {time.monotonic() - w.advanced_s:.0f} s "
                        "of wall time" + _reached(w))
    return None


def _reached(w: _Worker) -> str:
    if w.job is None:
        return ""
    limit = w.job[2]["time_limit_s"]
    return (f" (simulated {w.sim_time_s:.0f} of {limit:.0f} s when last heard of)" if w.sim_time_s >= 0
            else " (before its first progress report)")


def _wall_guard_s(job: dict) -> float:
    return WALL_GUARD_BASE_S + len(job["commands"]) * WALL_GUARD_PER_COMMAND_S


def run_batch(jobs: list[tuple[Policy, Scenario, dict]], run: _Run, rows_file, n_workers: int,
              workdir: Path, plugins: tuple[str, ...] = (), echo=print) -> None:
    """Run ``jobs`` on ``n_workers`` worker processes, appending one row per finished episode."""
    ctx = mp.get_context("spawn")  # never fork a process that might hold BlueSky or torch threads
    logs = run.out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    writer = csv.DictWriter(rows_file, fieldnames=list(COLUMNS))
    pending = list(jobs)
    workers = {k: _spawn(ctx, k, workdir, logs, plugins) for k in range(min(n_workers, len(pending)))}
    next_k = len(workers)
    init_failures = 0
    record = recorder(writer, rows_file, run, echo)

    try:
        while workers:
            pending = [j for j in pending if j[0].label not in run.broken_policies]
            for w in list(workers.values()):
                if not w.ready or w.job is not None or not pending:
                    continue
                k = next((n for n, j in enumerate(pending) if w.fits(j[2])), None)
                if k is None:  # what is left needs a fresh BlueSky: retire this one
                    _stop([w])
                    del workers[w.k]
                    workers[next_k] = _spawn(ctx, next_k, workdir, logs, plugins)
                    next_k += 1
                    continue
                w.job = pending.pop(k)
                w.episodes += 1
                w.ran_alone |= w.job[2]["fresh"]
                w.started_s = w.advanced_s = time.monotonic()
                w.sim_time_s = -1.0
                try:
                    w.conn.send(w.job[2])
                except OSError:  # it died since it said ready: the episode goes to another worker
                    pending.insert(0, w.job)
                    w.job, w.ready = None, False  # polled next, found dead, replaced
            busy = [w for w in workers.values() if w.job is not None or not w.ready]
            if not busy:
                break
            timeout = min((w.advanced_s + _wall_guard_s(w.job[2]) - time.monotonic()
                           for w in busy if w.job is not None), default=60.0)
            ready = wait_for([w.conn for w in busy] + [w.process.sentinel for w in busy],
                             timeout=max(0.1, timeout))
            for w in busy:
                event = _poll(w, ready)
                if event is None:
                    continue
                kind, payload = event
                if kind == "ready":
                    w.ready, init_failures = True, 0
                    continue
                if kind == "done":
                    policy, scenario, job = w.job
                    w.job = None
                    if payload.get("policy_error"):  # not the file's fault: no row, the policy is dropped
                        run.broken_policies[policy.label] = payload["policy_error"]
                        continue
                    record(policy, scenario, job, payload,
                           "ok" if not payload.get("error") else f"failed: {payload['error']}")
                    if not payload.get("restart"):
                        continue
                    payload = "restart"
                if kind == "init_failed":
                    init_failures += 1
                    payload = f"BlueSky did not start: {payload}"
                if w.job is not None:
                    record(*w.job, None, f"failed: {payload}")
                _stop([w])
                del workers[w.k]
                if init_failures >= 2:
                    raise RuntimeError(f"{payload}; see {logs}")
                if any(j[0].label not in run.broken_policies for j in pending):
                    workers[next_k] = _spawn(ctx, next_k, workdir, logs, plugins)
                    next_k += 1
    finally:
        _stop(workers.values())


def _check_fast(jobs: list[tuple[Policy, Scenario, dict]], args) -> None:
    """Refuse what the fast backend does not fly, before anything runs."""
    from marl_sa.evaluation.fast import FastBackendError, plan_of

    mvp = sorted({p.label for p, _, _ in jobs if p.spec == "mvp"})
    if mvp:
        raise UsageError("--backend fast: mvp is BlueSky's own resolution; evaluate it with --backend bluesky "
                         "(and the other policies on the fast backend into the same --out)")
    if args.tracks:
        raise UsageError("--backend fast writes no tracks: replay the episodes you want to draw with --backend "
                         "bluesky --tracks")
    for _, s, _ in jobs:
        try:
            plan_of(s)
        except FastBackendError as err:
            raise UsageError(f"--backend fast: {err}") from None


def _full(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return repr(float(value)) if isinstance(value, float | np.floating) else str(value)


def fast_groups(jobs: list[tuple[Policy, Scenario, dict]], run: _Run):
    """The fast backend's jobs by (policy, case, early termination), each flown as one batch: yields
    ``(case, stop_in_los, group, model)``, model None for a baseline; a checkpoint that does not load is noted
    in ``run.broken_policies`` and its group left out."""
    groups: dict[tuple, list] = {}
    for p, s, job in jobs:
        groups.setdefault((p.label, s.case, job["stop_in_los"]), []).append((p, s, job))
    for (_, case, stop), group in groups.items():
        policy = group[0][0]
        model = None
        if policy.spec not in BASELINES:
            from marl_sa.rl.checkpoint import load_policy

            try:
                model = load_policy(policy.spec)[0].eval()
            except CheckpointError as err:
                run.broken_policies[policy.label] = str(err)
                continue
        yield case, stop, group, model


def sample_seeds_of(group: list[tuple[Policy, Scenario, dict]]) -> tuple[int, ...] | None:
    """Each episode's seed for its sampled advisories (`fast.fly`), None when they are greedy."""
    return None if group[0][2]["sample_seed"] is None else tuple(job["sample_seed"] for _, _, job in group)


def fast_result(job: dict, metrics: dict) -> dict:
    """A fast-backend episode's metrics as the result a row is made of."""
    # Full precision, as the plugin's METRICS file writes them: the cross-check compares the numbers.
    return {"metrics": {c: _full(metrics.get(c)) for c in METRIC_COLUMNS}, "wall_s": 0.0, "warnings": [],
            "ended": "time_limit" if metrics["sim_time_s"] >= job["time_limit_s"] else "all_gone"}


def _run_fast(jobs: list[tuple[Policy, Scenario, dict]], run: _Run, writer, rows_file, echo, args, n_workers: int,
              workdir: Path, out: Path) -> bool:
    """The jobs on the fast backend, one row each as it ends; then the BlueSky cross-check. True: it failed.

    On the CPU with more than one worker, the episodes are shared among ``n_workers`` processes
    (`fast.fly_parallel`); on a GPU, or with one worker, they are flown here."""
    from marl_sa.evaluation.fast import Flight, fly, fly_parallel, limits_of, plan_of

    record = recorder(writer, rows_file, run, echo)
    fast_rows: list[tuple[dict, tuple]] = []
    groups = list(fast_groups(jobs, run))

    def finished(group: list, k: int, metrics: dict) -> None:
        p, s, job = group[k]
        fast_rows.append((record(p, s, job, fast_result(job, metrics), "ok", note="fast"), group[k]))

    if n_workers > 1 and args.device == "cpu":
        flights = [Flight(None if model is None else group[0][0].spec, tuple(plan_of(s) for _, s, _ in group),
                          case, stop, tuple(job["time_limit_s"] for _, _, job in group), sample_seeds_of(group))
                   for case, stop, group, model in groups]

        def lost(f: int, k: int, why: str) -> None:
            p, s, job = groups[f][2][k]
            record(p, s, job, None, f"failed: {why}", note="fast")

        fly_parallel(flights, n_workers, lambda f, k, metrics: finished(groups[f][2], k, metrics), lost)
    else:
        for case, stop, group, model in groups:
            plans = [plan_of(s) for _, s, _ in group]
            fly(model, plans, case=case, stop_in_los=stop, sample_seeds=sample_seeds_of(group), device=args.device,
                limit_s=limits_of(plans, [job["time_limit_s"] for _, _, job in group]),
                progress=lambda k, metrics, group=group: finished(group, k, metrics))
    return crosscheck(fast_rows, args, n_workers, workdir, out)


def crosscheck(fast_rows: list[tuple[dict, tuple]], args, n_workers: int | None, workdir: Path, out: Path,
               replay=None) -> bool:
    """Replay a sample (``args.crosscheck``) of the fast rows' greedy episodes in BlueSky with ``replay``
    (default: this module's `run_batch`) and print what disagrees. True: something did."""
    from marl_sa.evaluation.fast import crosscheck_mismatches, crosscheck_sample

    checkable = [(row, j) for row, j in fast_rows if row["actions"] != "sampled"]
    picks = crosscheck_sample(len(checkable), args.crosscheck, np.random.default_rng(0))
    if not picks:
        if fast_rows:
            print("cross-check: none (" + ("sampled actions are not replayed" if not checkable else "--crosscheck 0")
                  + ")", flush=True)
        return False
    print(f"cross-check: {len(picks)} of the {len(checkable)} fast episodes replayed in BlueSky", flush=True)
    import io

    buffer = io.StringIO()
    csv.writer(buffer).writerow(COLUMNS)
    replay_jobs = [(p, s, dict(job, backend="bluesky", track_path=None)) for _, (p, s, job) in
                   (checkable[k] for k in picks)]
    (replay or run_batch)(replay_jobs, _Run(out, total=len(replay_jobs)), buffer, n_workers, workdir, (),
                          echo=lambda text: print(f"  {text}", flush=True))
    bluesky_rows = list(csv.DictReader(buffer.getvalue().splitlines()))
    problems = crosscheck_mismatches([checkable[k][0] for k in picks], bluesky_rows)
    for line in problems:
        print(f"cross-check mismatch: {line}", file=sys.stderr)
    print(f"cross-check: {len(picks) - len(problems)} of {len(picks)} episodes agree with BlueSky"
          + ("" if problems else " (NMACs, LoS seconds, adherence, removals by cause)"), flush=True)
    return bool(problems)


def _interrupt(signum, frame):
    raise KeyboardInterrupt  # SIGTERM stops a run as Ctrl-C does: rows so far kept, summary written


def _switches_resolution_on(text: str) -> bool:
    """``RESO <method>`` other than OFF: the stack command that makes BlueSky resolve conflicts itself."""
    words = text.replace(",", " ").split()
    return len(words) >= 2 and words[0].upper() == "RESO" and words[1].upper() not in ("OFF", "NONE")


def _own_resolution(policy: Policy, scenario: Scenario, file_reso: str) -> tuple[list[Command], list[str]]:
    """The file's commands as this policy's episode replays them, and what the row should say about it.

    A file that switches BlueSky's own resolution on (BlueSky's example files mostly do: ``RESO MVP``) would
    make ``none`` no longer none and let MVP steer beside the policy. Unless ``file_reso`` is "on", a ``RESO
    OFF`` follows each such command for every policy but mvp, whose resolution it is."""
    commands, said = list(scenario.commands), []
    if file_reso == "on" or policy.spec.lower() == "mvp":
        return commands, said
    out = []
    for c in commands:
        out.append(c)
        if any(_switches_resolution_on(part) for part in c.text.split(";")):
            out.append(Command(c.time_s, c.line_no, "RESO OFF"))
            said.append(f"line {c.line_no} {clip(c.text, 60)!r}: the file's own conflict resolution is switched "
                        f"off under policy {policy.tag} (--file-reso on keeps it)")
    return out, said


def _scenario_job(policy: Policy, scenario: Scenario, args, tracks: bool, out: Path) -> dict:
    limit = time_limit_s(scenario, args.time_limit)
    rule = args.early_termination
    network = policy.spec.lower() not in BASELINES
    commands, reso_said = _own_resolution(policy, scenario, getattr(args, "file_reso", "off"))
    return dict(
        stop_in_los=rule == "on" or (rule == "auto" and scenario.case in airspace.EARLY_TERMINATION_CASES),
        # Each episode's own draw, the same for every policy and rerun: seeded by the file's name.
        sample_seed=zlib.crc32(b"sample:" + scenario.name.encode()) if args.sample and network else None,
        actions=("sampled" if args.sample else "greedy") if network else "",
        policy_spec=policy.spec,
        commands=[(c.time_s, c.line_no, c.text) for c in commands],
        file_warnings=[*scenario.notes, *reso_said],
        time_limit_s=limit,
        progress_s=PROGRESS_S,
        strict=not args.lenient,
        bluesky_seed=zlib.crc32(scenario.name.encode()),
        fresh=any(part.split()[0].upper() in CDR_COMMANDS for c in scenario.commands
                  for part in c.text.split(";") if part.split()),
        track_path=str((out / "tracks" / policy.label / f"{scenario.name}.csv").resolve()) if tracks else None,
    )


def evaluate(args) -> int:
    """The evaluation command (parsed ``args``); returns the exit code."""
    out = Path(args.out)
    seeds = [x.strip() for x in (args.seeds or "").split(",") if x.strip()]
    if any(not re.fullmatch(r"[A-Za-z0-9_.-]+", x) for x in seeds) or len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds {args.seeds}: expected distinct names or numbers, comma-separated (0,1,2)")
    policies = resolve_policies(args.policy, seeds)
    check_policy_files(policies)
    patterns = list(args.scenarios or [])
    # Checked before --cases writes its scenario files: a refused run leaves nothing behind.
    max_workers = WORKERS_PER_CORE_MAX * (os.cpu_count() or 1)
    # On Ray the cluster's CPUs, not this machine's, bound the workers.
    if args.workers is not None and (args.workers < 1 or (args.ray is None and args.workers > max_workers)):
        raise UsageError(f"--workers must be 1 to {max_workers} ({WORKERS_PER_CORE_MAX} per core), got {args.workers}")
    if args.time_limit is not None and not 0 < args.time_limit <= MAX_TIME_LIMIT_S:
        raise UsageError(f"--time-limit must be positive seconds, at most {MAX_TIME_LIMIT_S:.0f} (a week), "
                         f"got {args.time_limit:g}")
    if args.device == "cuda" and args.backend == "bluesky":
        raise UsageError("--device cuda: with --backend bluesky the policy runs inside the BlueSky plugin, on the "
                         "CPU; give --backend fast for cuda, or --device cpu")
    if args.device != "cpu" and args.backend == "fast":
        from marl_sa.rl.policy import resolve_device  # torch, for a device other than the CPU only

        try:
            resolve_device(args.device)
        except ValueError as err:
            raise UsageError(f"--device: {err}") from None
    if args.cases:

        cases = [c.strip() for c in args.cases.split(",") if c.strip()]
        bad = [c for c in cases if c not in airspace.CASES]
        if bad or not cases:
            raise UsageError(f"--cases {args.cases}: expected a comma-separated list of {', '.join(airspace.CASES)}")
        if not 1 <= args.episodes <= MAX_EPISODES or args.seed < 0:
            raise UsageError(f"--episodes must be 1 to {MAX_EPISODES} per case and --seed non-negative, got "
                             f"{args.episodes} and {args.seed}")
        (out / "scenarios").mkdir(parents=True, exist_ok=True)
        for case in cases:
            paths = write_set(case, args.episodes, args.seed, out / "scenarios")
            patterns += [str(p) for p in paths]
    if not patterns:
        raise UsageError("nothing to evaluate: give --scenarios DIR_OR_GLOB... or --cases a,b,c")
    files = find_scenarios(patterns)
    out.mkdir(parents=True, exist_ok=True)
    rows_path = out / "episodes.csv"
    done_rows, rows_file = _open_rows(rows_path, args.retry_failed)
    progress = None
    crosscheck_failed = False
    try:
        known = {(r["policy"], r["weights_seed"]): r["policy_spec"] for r in done_rows}
        choice = {(r["policy"], r["weights_seed"]): r["actions"] for r in done_rows if r["actions"]}
        for p in policies:
            key = (p.tag, p.seed)
            if key in known and known[key] not in (p.spec, recorded_path(p.spec)):
                raise UsageError(f"{rows_path} already has policy {p.label!r} from {known[key]}; name this one "
                                 f"differently with --policy OTHER={p.spec}")
            now = "sampled" if args.sample else "greedy"
            if choice.get(key, now) != now:
                raise UsageError(f"{rows_path} has policy {p.label!r} with {choice[key]} actions; this run's are "
                                 f"{now}: name it differently with --policy OTHER={p.spec}, or use another --out")
        done = {(r["policy"], r["weights_seed"], r["scenario"]) for r in done_rows}
        scenarios = [load_scenario(f) for f in files]
        todo = [(p, s) for s in scenarios for p in policies if (p.tag, p.seed, s.name) not in done]
        tracks = args.tracks if args.tracks is not None else len(scenarios) * len(policies) <= TRACKS_AUTO_MAX
        run = _Run(out, total=len(todo))
        skipped = len(scenarios) * len(policies) - len(todo)
        print(f"{len(todo)} episodes to run ({len(scenarios)} files x {len(policies)} policies"
              + (f", {skipped} already in {rows_path}" if skipped else "") + ")", flush=True)
        writer = csv.DictWriter(rows_file, fieldnames=list(COLUMNS))
        # A bar with an ETA on a terminal (stderr); one line per episode on stdout either way.
        progress = tqdm(total=len(todo), unit="episode", file=sys.stderr, disable=None, dynamic_ncols=True)

        def echo(text: str) -> None:
            progress.update(1)
            progress.write(text, file=sys.stdout)

        jobs = []
        for p, s in todo:
            job = _scenario_job(p, s, args, tracks, out)
            reason = s.unreadable or (None if args.lenient or not s.problems else s.problems[0])
            if reason is None and not s.commands:
                reason = "the file holds no commands"
            if reason:  # nothing BlueSky could be given: a row now, no worker needed
                writer.writerow(_episode_row(p, s, job, None, f"failed: {reason}"))
                rows_file.flush()
                run.done += 1
                run.failed += 1
                hint = "" if s.unreadable or not s.problems else " (mend the line, or run it without: --lenient)"
                progress.update(1)
                progress.write(f"[{run.done}/{run.total}] {p.label} {s.name}: failed: {reason}{hint}", file=sys.stdout)
                continue
            job["file_problems"] = list(s.problems)
            job["backend"] = args.backend
            jobs.append((p, s, job))
        if args.backend == "fast":
            _check_fast(jobs, args)
        n_workers = args.workers or (None if args.ray is not None else os.cpu_count() or 1)
        interrupted = False
        previous = signal.signal(signal.SIGTERM, _interrupt)
        # A background job starts with SIGINT ignored (so no KeyboardInterrupt): take it explicitly too.
        previous_int = signal.signal(signal.SIGINT, _interrupt)
        from marl_sa.adapter import sim

        workdir = Path(args.bluesky_dir) if args.bluesky_dir else sim.DEFAULT_WORKDIR
        plugins = tuple(p.strip().upper() for p in (args.plugins or "").split(",") if p.strip())
        try:
            if jobs and args.ray is not None:
                from marl_sa.evaluation import ray as ray_backend

                with ray_backend.connected(args.ray or None):
                    if args.backend == "fast":
                        crosscheck_failed = ray_backend.run_fast(jobs, run, writer, rows_file, echo, args, n_workers,
                                                                 workdir, out)
                    else:
                        ray_backend.run_batch(jobs, run, rows_file, n_workers, workdir, plugins, echo=echo)
            elif jobs and args.backend == "fast":
                crosscheck_failed = _run_fast(jobs, run, writer, rows_file, echo, args, n_workers, workdir, out)
            elif jobs:
                run_batch(jobs, run, rows_file, n_workers, workdir, plugins, echo=echo)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            signal.signal(signal.SIGTERM, previous)
            signal.signal(signal.SIGINT, previous_int)
    finally:
        rows_file.close()
        if progress is not None:
            progress.close()
    rows = read_rows(rows_path)
    write_summary(out, rows)
    print(f"{run.done} episodes run ({run.failed} failed); {rows_path}, {out / 'summary.md'}"
          + (": the status column says why; --retry-failed reruns them" if run.failed else ""))
    if interrupted:
        print(f"interrupted: rerun the same command to resume ({rows_path} holds every finished episode)",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    for tag, msg in run.broken_policies.items():
        print(f"error: policy {tag} could not be loaded in BlueSky: {msg}", file=sys.stderr)
    failed = sum(r["status"] != "ok" for r in rows)
    if failed:
        print(f"error: {failed} of the {len(rows)} rows of {rows_path} failed (see their status column)",
              file=sys.stderr)
    return EXIT_FAILED if run.broken_policies or failed or crosscheck_failed else EXIT_OK


# --------------------------------------------------------------------------------------- summaries
# The tables are pandas frames. pandas is imported where a table is made, not at the top of the module: a command
# refused for its arguments or its --policy files is answered without waiting for it.


def density_bins(case: str) -> tuple[tuple[float, str], ...]:
    return DENSITY_BINS.get(case, DEFAULT_DENSITY_BINS)


def density_bin(case: str, density: int) -> str:
    """The tab:model-safety bin of an episode's density (most aircraft in the sector at once)."""
    return next(label for upper, label in density_bins(case) if density <= upper)


# Where a bin's density comes from, best first: a property of the scenario, so that a bin holds the same
# episodes in every policy's column.
BIN_BASES = {"nominal": "the plan's nominal density (marl_sa files: most flights in the sector at once at their "
                        "desired CAS)",
             "none": "the density policy none reached on the file",
             "own": "the policy's own density (a file with neither: its bins may differ between policies)"}


def _case_order(case: str) -> tuple:
    return (airspace.CASES.index(case), "") if case in airspace.CASES else (len(airspace.CASES), case)


def _float(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


BOOTSTRAP_RESAMPLES = 2000
CI_LEVEL = 0.95


def bootstrap_ci(groups: Sequence[Sequence[float]], rng: np.random.Generator,
                 resamples: int = BOOTSTRAP_RESAMPLES) -> tuple[float, float]:
    """A percentile interval (CI_LEVEL) of the mean over all values of ``groups`` (one group per weight seed).

    With one group, episodes are resampled; with several, seeds are resampled and then episodes within each
    drawn seed, so that the interval holds the spread between seeds as well as between episodes."""
    groups = [np.asarray([v for v in g if not math.isnan(v)], dtype=float) for g in groups]
    groups = [g for g in groups if g.size]
    if not groups:
        return math.nan, math.nan
    k = len(groups)
    sums, counts = np.zeros(resamples), np.zeros(resamples)
    picks = rng.integers(0, k, size=(resamples, k)) if k > 1 else np.zeros((resamples, 1), dtype=np.int64)
    for slot in range(k):
        for j, g in enumerate(groups):
            reps = np.flatnonzero(picks[:, slot] == j)
            if reps.size:
                draw = g[rng.integers(0, g.size, size=(reps.size, g.size))]
                sums[reps] += draw.sum(axis=1)
                counts[reps] += g.size
    lo, hi = np.quantile(sums / counts, [(1 - CI_LEVEL) / 2, (1 + CI_LEVEL) / 2])
    return float(lo), float(hi)


METRICS = tuple(key for key, _ in SUMMARY_METRICS)
CELL_COLUMNS = ("episodes", "seeds", "density_mean",
                *(f"{key}_{s}" for key in METRICS for s in ("mean", "std", "ci_low", "ci_high")))


def episodes_frame(rows: Sequence[dict] | pd.DataFrame) -> pd.DataFrame:
    """Rows of episodes.csv (dicts of its text, or a frame of them) as a frame of text in the columns of COLUMNS, in
    their order; "" where a row, or a file of an older version, has no value."""
    import pandas as pd

    return pd.DataFrame(rows).reindex(columns=list(COLUMNS), fill_value="").fillna("")


def _numbers(frame: pd.DataFrame, columns: Iterable[str]) -> pd.DataFrame:
    """``frame`` with ``columns`` as floats: NaN where a cell is empty or no number."""
    import pandas as pd

    return frame.assign(**{c: pd.to_numeric(frame[c], errors="coerce").astype(float) for c in columns})


def ok_episodes(frame: pd.DataFrame) -> pd.DataFrame:
    """The ok episodes of an `episodes_frame`, their metrics as numbers (NaN where empty), each in its density bin.

    ``bin_density`` is the scenario's: its plan's nominal density where a row of it has one, else the density
    policy none reached on it, else the episode's own; ``basis`` says which (a key of BIN_BASES)."""
    frame = _numbers(frame, ("density", "nominal_density", *METRICS))
    ok = frame[frame.status == "ok"]
    scenario = ["case", "scenario"]
    nominal = frame.dropna(subset=["nominal_density"]).groupby(scenario).nominal_density.last()
    of_none = ok[ok.policy == "none"].groupby(scenario).density.last()
    ok = ok.join(nominal.rename("by_plan"), on=scenario).join(of_none.rename("by_none"), on=scenario)
    ok["basis"] = np.select([ok.by_plan.notna(), ok.by_none.notna()], ["nominal", "none"], "own")
    ok["bin_density"] = np.trunc(ok.by_plan.fillna(ok.by_none).fillna(ok.density))
    ok["bin"] = [density_bin(c, d) for c, d in zip(ok.case, ok.bin_density, strict=True)]
    return ok


def _cell(episodes: pd.DataFrame, rng: np.random.Generator) -> dict:
    """One policy's cell of the table: its episodes, weight seeds and own mean density, and per metric the mean,
    the population std (the spread of the episodes and seeds evaluated) and the bootstrap interval (by seed)."""
    cell = {"episodes": len(episodes), "seeds": episodes.weights_seed.nunique(),
            "density_mean": episodes.density.mean()}
    for key in METRICS:
        values = episodes[key].dropna()
        cell[f"{key}_mean"], cell[f"{key}_std"] = values.mean(), values.std(ddof=0)
        by_seed = [g.to_numpy() for _, g in episodes[key].groupby(episodes.weights_seed, sort=False)]
        cell[f"{key}_ci_low"], cell[f"{key}_ci_high"] = bootstrap_ci(by_seed, rng)
    return cell


def summary_table(ok: pd.DataFrame, policies: Sequence[str]) -> pd.DataFrame:
    """The table of `ok_episodes`: one row per (case, density bin), a case Average, and Overall; columns
    `summary_columns(policies)`: ``environment``, ``case``, ``density``, ``basis`` (of its episodes' bins, "+"
    between several) and, per policy P, ``P/<cell column>`` (CELL_COLUMNS)."""
    import pandas as pd

    slots = []  # (environment, case, density bin, its episodes), in the table's order
    for case in sorted(set(ok.case), key=_case_order):
        env, of_case = ENVIRONMENT_LABELS.get(case, case), ok[ok.case == case]
        slots += [(env, case, label, of_case[of_case.bin == label]) for _, label in density_bins(case)]
        slots.append((env, case, "Average", of_case))
    slots.append(("Overall", "", "Average", ok))
    counted = pd.concat([episodes.assign(slot=k) for k, (*_, episodes) in enumerate(slots)])
    counted["policy"] = pd.Categorical(counted.policy, categories=policies)
    # One generator for the table, drawn from in its order (slot, then policy): the same rows, the same intervals.
    rng = np.random.default_rng(0)
    cells = {key: _cell(episodes, rng) for key, episodes in counted.groupby(["slot", "policy"], observed=True)}
    every = pd.MultiIndex.from_product([range(len(slots)), policies], names=["slot", "policy"])
    wide = pd.DataFrame.from_dict(cells, orient="index", columns=list(CELL_COLUMNS), dtype=float)
    wide = wide.reindex(every).unstack("policy")
    wide.columns = [f"{p}/{column}" for column, p in wide.columns]
    counts = [f"{p}/{c}" for p in policies for c in ("episodes", "seeds")]
    wide[counts] = wide[counts].fillna(0).astype(int)
    table = pd.DataFrame([slot[:3] for slot in slots], columns=["environment", "case", "density"])
    table["basis"] = ["+".join(sorted(set(episodes.basis), key=list(BIN_BASES).index)) for *_, episodes in slots]
    return table.join(wide)[summary_columns(policies)]


def summary_columns(policies: Sequence[str]) -> list[str]:
    return ["environment", "case", "density", "basis", *(f"{p}/{c}" for p in policies for c in CELL_COLUMNS)]


# The paper's number formats: NMACs and adherence to 3 decimals, LoS in whole seconds.
METRIC_DECIMALS = {"nmacs": 3, "speed_adherence": 3, "los_time_s": 0}


def _mean_std(mean: float, std: float, key: str = "nmacs") -> str:
    d = METRIC_DECIMALS[key]
    return "-" if math.isnan(mean) else f"{mean:.{d}f} ± {std:.{d}f}"


def summary_markdown(table: pd.DataFrame, policies: Sequence[str], ok: pd.DataFrame, failed: int) -> str:
    """summary.md: `summary_table`'s means and stds in the layout of tab:model-safety, and how it was made from
    ``ok`` (`ok_episodes`); ``failed`` episodes were left out."""
    used = ok.groupby("basis", sort=False).size()
    seeds = ok.groupby("policy").weights_seed.nunique().reindex(policies, fill_value=0)
    pooled = bool((seeds > 1).any())
    lines = [
        "# Evaluation summary (layout of tab:model-safety)",
        "",
        "Mean ± std (population) over ok episodes" + (" and weight seeds" if pooled else "")
        + "; 95% bootstrap intervals in summary.csv. "
        "Density bins by " + "; ".join(f"{BIN_BASES[b]} for {n} episode(s)" for b, n in used.items()) + ". "
        "Speed adherence: share of aircraft-seconds within 10 kt of the desired CAS, 10 kt included. LoS time: "
        "pair-seconds in loss of separation (5 NM). NMACs: aircraft pairs closer than 500 ft. Episodes: ok "
        "episodes per policy" + (f". {failed} failed episode(s) are not counted (see episodes.csv)." if failed
                                 else "."),
        "",
    ]
    if pooled:
        lines[2:2] = ["Weight seeds: " + ", ".join(f"{p} {n}" for p, n in seeds.items()) + ".", ""]
    head = ["Environment", "Density", "Episodes", *(f"{p} {label}" for p in policies for _, label in SUMMARY_METRICS)]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("| " + " | ".join(["---"] * 3 + ["---:"] * (len(head) - 3)) + " |")
    shown = table.environment.where(table.environment != table.environment.shift(), "")  # once per environment
    for env, row in zip(shown, table.to_dict("records"), strict=True):
        counts = [str(row[f"{p}/episodes"]) for p in policies]
        cells = [env, row["density"].replace("<=", "≤"), counts[0] if len(set(counts)) == 1 else "/".join(counts)]
        cells += [_mean_std(row[f"{p}/{k}_mean"], row[f"{p}/{k}_std"], k) for p in policies for k in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _write_table(path: Path, table: pd.DataFrame) -> None:
    """``table`` as CSV, numbers to 6 significant digits and NaN empty, moved into place at once. Lines end in
    CRLF, as the csv module ends those of episodes.csv."""
    tmp = path.with_name(path.name + ".tmp")
    table.to_csv(tmp, index=False, float_format="%.6g", lineterminator="\r\n")
    tmp.replace(path)


def write_summary(out: Path, rows: Sequence[dict] | pd.DataFrame, policies: Sequence[str] | None = None) -> None:
    """summary.csv and summary.md of episode ``rows`` (dicts or an `episodes_frame`), one column group per policy
    (by default every policy of ``rows``, in their order)."""
    frame = episodes_frame(rows)
    policies = list(dict.fromkeys(frame.policy)) if policies is None else list(policies)
    ok = ok_episodes(frame)
    table = summary_table(ok, policies)
    _write_table(out / "summary.csv", table)
    (out / "summary.md").write_text(summary_markdown(table, policies, ok, int((frame.status != "ok").sum())))


def paired_differences(rows: Sequence[dict] | pd.DataFrame, a: str, b: str) -> pd.DataFrame:
    """Policy ``a`` minus policy ``b`` on the scenarios both flew ok, per case and overall.

    Each scenario's value is its mean over the weight seeds evaluated on it. One row per case (and ``overall``)
    with ``pairs`` and, per metric, ``<metric>_diff`` (mean of a - b), ``_ci_low`` and ``_ci_high`` (bootstrap
    over the paired scenarios)."""
    import pandas as pd

    frame = episodes_frame(rows)
    ok = _numbers(frame[(frame.status == "ok") & frame.policy.isin([a, b])], METRICS)
    per_scenario = ok.groupby(["policy", "case", "scenario"])[list(METRICS)].mean().reset_index()
    pairs = per_scenario[per_scenario.policy == a].merge(per_scenario[per_scenario.policy == b],
                                                         on=["case", "scenario"], suffixes=("_a", "_b"))
    order = sorted(pairs.index, key=lambda i: (_case_order(pairs.case[i]), _natural_key(Path(pairs.scenario[i]))))
    pairs = pairs.loc[order]
    rng = np.random.default_rng(0)
    out = []
    for case, sel in [*pairs.groupby("case", sort=False), ("overall", pairs)]:
        row = {"case": case, "pairs": len(sel)}
        for metric in METRICS:
            d = (sel[f"{metric}_a"] - sel[f"{metric}_b"]).dropna()
            row[f"{metric}_diff"] = d.mean()
            row[f"{metric}_ci_low"], row[f"{metric}_ci_high"] = bootstrap_ci([d.to_numpy()], rng)
        out.append(row)
    return pd.DataFrame(out, columns=["case", "pairs", *(f"{m}_{s}" for m in METRICS
                                                         for s in ("diff", "ci_low", "ci_high"))])


def compare(folder: str, a: str, b: str) -> int:
    """``python -m marl_sa.evaluate compare DIR A B``: A - B on the same episodes, with 95% intervals."""
    path = Path(folder) / "episodes.csv"
    if not path.is_file():
        raise UsageError(f"compare: no {path} (give an evaluation folder)")
    rows = read_rows(path)
    have = list(dict.fromkeys(r["policy"] for r in rows))
    for name in (a, b):
        if name not in have:
            raise UsageError(f"compare: {path} has no policy {name!r}; it has {', '.join(have) or 'none'}")
    table = paired_differences(rows, a, b)
    if not table.pairs.iat[-1]:
        raise UsageError(f"compare: {a} and {b} have no scenario that both flew ok in {path}")
    csv_path = Path(folder) / f"compare-{_tag_safe(a)}-vs-{_tag_safe(b)}.csv"
    _write_table(csv_path, table)
    print(f"{a} minus {b}, paired on the same scenarios (each the mean over its weight seeds); 95% bootstrap "
          "interval; * where it excludes 0\n")
    print("| Case | Pairs | " + " | ".join(f"Δ {label}" for _, label in SUMMARY_METRICS) + " |")
    print("| --- | ---: | " + " | ".join("---:" for _ in SUMMARY_METRICS) + " |")
    for r in table.to_dict("records"):
        cells = []
        for m in METRICS:
            d = METRIC_DECIMALS[m]
            lo, hi, diff = r[f"{m}_ci_low"], r[f"{m}_ci_high"], r[f"{m}_diff"]
            star = "*" if lo > 0 or hi < 0 else ""
            cells.append(f"{diff:+.{d}f} [{lo:+.{d}f}, {hi:+.{d}f}]{star}")
        print(f"| {ENVIRONMENT_LABELS.get(r['case'], r['case']).replace('Other', r['case'] or 'Other')} | "
              f"{r['pairs']} | " + " | ".join(cells) + " |")
    print(f"\n{csv_path}")
    return EXIT_OK


def merge(dirs: Sequence[str], out: str, renames: Sequence[str] = ()) -> int:
    """Put several evaluation folders side by side: their episodes in one file, one summary."""
    import pandas as pd

    mapping = {}
    for r in renames:
        old, sep, new = r.partition("=")
        if not sep or not old or not new:
            raise UsageError(f"--rename {r}: expected OLD=NEW")
        mapping[old] = _tag_safe(new)
    frames = []
    for d in dirs:
        path = Path(d) / "episodes.csv"
        if not path.is_file():
            raise UsageError(f"{d}: no episodes.csv there (not an evaluation folder)")
        frames.append(episodes_frame(read_rows(path)).assign(source=str(Path(d))))
    merged = pd.concat(frames, ignore_index=True)
    merged["policy"] = merged.policy.map(lambda p: mapping.get(p, p))
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_table(out_dir / "episodes.csv", merged)
    write_summary(out_dir, merged)
    print(f"merged {len(merged)} episodes of {len(dirs)} folders into {out_dir / 'episodes.csv'}, "
          f"{out_dir / 'summary.md'}")
    return EXIT_OK


# -------------------------------------------------------------------------------------------- CLI


class _OneLineParser(argparse.ArgumentParser):
    """argparse, but an error is one line on stderr, exit code 2."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(prog="python -m marl_sa.evaluate", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", nargs="+", action="extend", metavar="POLICY",
                   help="none, mvp, a checkpoint (.safetensors of python -m marl_sa.train, or its run folder), "
                        "or TAG=checkpoint to name its column; several side by side")
    p.add_argument("--backend", choices=("bluesky", "fast"), default="bluesky",
                   help="bluesky (default): each file replayed in BlueSky through the plugin; fast: the files of "
                        "marl_sa.scenarios flown by marl_sa.envs.fastsim, many at once, with a BlueSky cross-check "
                        "of a sample (--crosscheck); mvp and foreign files stay on bluesky")
    p.add_argument("--crosscheck", type=int, default=None, metavar="K",
                   help="with --backend fast: replay K of its episodes in BlueSky, which must agree on every one "
                        "(default 2%%, at least 3; 0: none); a mismatch fails the run's exit status")
    p.add_argument("--device", choices=DEVICES, default="cpu",
                   help="with --backend fast: where the policy's batched forward pass runs: cpu (the default), cuda, "
                        "or auto (cuda where torch sees a GPU, else cpu). With --backend bluesky the policy runs "
                        "inside the BlueSky plugin, on the CPU: cuda is refused there and auto is the CPU")
    p.add_argument("--seeds", default="", metavar="0,1,2",
                   help="weight seeds of the checkpoint paths that hold {seed}: each becomes one column evaluated "
                        "with every seed's weights (rows say which in weights_seed); its cells are over episodes "
                        "and seeds, as in the paper's table")
    p.add_argument("--scenarios", nargs="+", action="extend", metavar="DIR_OR_GLOB",
                   help="scenario folders (their *.scn), files or glob patterns")
    p.add_argument("--cases", metavar="a,b,c", help="generate the paper's evaluation sets of these cases "
                   "(training, a, b, c) into OUT/scenarios and evaluate them")
    p.add_argument("--episodes", type=int, default=1000, metavar="K", help="episodes per case for --cases, "
                   f"1 to {MAX_EPISODES} (default 1000, the paper's)")
    p.add_argument("--seed", type=int, default=0, help="seed of the --cases sets (default 0)")
    p.add_argument("--out", default="runs/evaluate", metavar="DIR", help="output folder (default runs/evaluate); "
                   "rerunning with the same folder skips the episodes already in its episodes.csv")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help=f"worker processes, one BlueSky each, at most {WORKERS_PER_CORE_MAX} per core (default: the "
                        "machine's cores)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S", help="simulated seconds per episode, at "
                   "most a week (default: expected duration + 25 min for marl_sa files, else 4 h)")
    p.add_argument("--tracks", action=argparse.BooleanOptionalAction, default=None,
                   help=f"write OUT/tracks/<policy>/<scenario>.csv (default: on for up to {TRACKS_AUTO_MAX} episodes)")
    p.add_argument("--sample", action="store_true", help="network policies draw each advisory from their action "
                   "probabilities (seeded per episode) instead of taking the most likely one; the actions column "
                   "says which")
    p.add_argument("--early-termination", choices=("auto", "on", "off"), default="auto",
                   help="case (c)'s rule: remove an aircraft in loss of separation that is at most 5 kt from a stop "
                        "(removed_stopped_in_los); auto: on for the files of case c, off for the rest")
    p.add_argument("--file-reso", choices=("off", "on"), default="off",
                   help="a file's own BlueSky conflict resolution (RESO MVP, ...): off (default) switches it off for "
                        "every policy but mvp, so that none is none and a network policy advises alone; on keeps "
                        "it as the file says. The warnings column says which, per row")
    p.add_argument("--lenient", action="store_true", help="run files with lines BlueSky rejects (listed in the "
                   "warnings column) instead of failing them")
    p.add_argument("--retry-failed", action="store_true", help="rerun the episodes that failed before")
    p.add_argument("--bluesky-dir", default=None, metavar="DIR", help="BlueSky workdir (navdata cache, "
                   "settings; default .bluesky or $MARL_SA_BLUESKY_DIR)")
    p.add_argument("--plugins", default="", metavar="A,B", help="more BlueSky plugins to load in every worker, "
                   "for files that use their commands (e.g. SYNTHETIC for SYN); BlueSky drops commands it does "
                   "not know without a word")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run the episodes on Ray (pip install 'marl-sa[ray]'): one task per BlueSky episode, one per "
                        "chunk of episodes with --backend fast; no ADDRESS: a local Ray on this machine's cores, else "
                        "the cluster at ADDRESS (ray start --head prints it; auto: the one running here); --workers "
                        "defaults to the cluster's CPUs; files, checkpoints and --out must be at the same paths on "
                        "every node")
    p.add_argument("--merge", nargs="+", metavar="DIR", help="merge these evaluation folders into --out instead "
                   "(same as the merge subcommand)")
    p.add_argument("--rename", action="append", default=[], metavar="OLD=NEW",
                   help="with --merge: rename a policy column (rename several to one to pool them)")
    return p


def build_merge_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(prog="python -m marl_sa.evaluate merge",
                       description="Put several evaluation folders side by side: one episodes.csv (with a "
                       "source column) and one summary. Rows are not deduplicated: pooling the same "
                       "scenarios evaluated with several weight seeds is the point of --rename.")
    p.add_argument("dirs", nargs="+", metavar="DIR")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--rename", action="append", default=[], metavar="OLD=NEW",
                   help="rename a policy column (rename several to one name to pool them)")
    return p


def build_compare_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(prog="python -m marl_sa.evaluate compare",
                       description="Policy A minus policy B on the episodes both flew ok in one evaluation folder: "
                       "the mean difference in NMACs, speed adherence and LoS time per case and overall, with a 95% "
                       "bootstrap interval over the paired scenarios. Writes DIR/compare-A-vs-B.csv.")
    p.add_argument("dir", metavar="DIR", help="an evaluation folder (its episodes.csv)")
    p.add_argument("a", metavar="A", help="a policy column of DIR")
    p.add_argument("b", metavar="B", help="another policy column of DIR")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv[:1] == ["merge"]:
            a = build_merge_parser().parse_args(argv[1:])
            return merge(a.dirs, a.out, a.rename)
        if argv[:1] == ["compare"]:
            a = build_compare_parser().parse_args(argv[1:])
            return compare(a.dir, a.a, a.b)
        args = build_parser().parse_args(argv)
        if args.merge:
            return merge(args.merge, args.out, args.rename)
        if not args.policy:
            raise UsageError("--policy is required (none, mvp or a checkpoint)")
        return evaluate(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_FAILED
    except OSError as e:  # --out a file or under one, a folder one cannot write to
        if e.filename is None:  # not about a file or folder
            raise
        print(f"error: cannot write {e.filename}: {e.strerror}: give an --out you can write to", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
