"""The .scn files an evaluation replays: found by folder, file or pattern, read as BlueSky's scenario reader
would (time stamps, repeated lines, calls of neighbour files, with each problem's line number), and their time
limits."""

from __future__ import annotations

import glob
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from marl_sa.core import airspace
from marl_sa.procs import clip
from marl_sa.usage import UsageError

DEFAULT_TIME_LIMIT_S = 4.0 * 3600.0  # files whose expected duration is unknown
ETA_BUFFER_S = 20.0 * 60.0  # the plugin removes an aircraft this long after its expected arrival
TIME_LIMIT_MARGIN_S = 5.0 * 60.0
# A file that sets up BlueSky's own conflict detection or resolution runs in a BlueSky of its own, started
# for it and retired after it: BlueSky's reset leaves some of that state behind (MVP's RMETHH/RMETHV switches
# live on the resolver and survive a reset; measured on super16.scn: LoS 4 s in a fresh BlueSky, 7,510 s
# after an episode of the mvp baseline; funnel3.5.scn: LoS 635 s fresh, 590 s after CIRCLE12.SCN).
# The files of marl_sa.core.airspace hold none of these commands and share one BlueSky per worker.
CDR_COMMANDS = frozenset({"ASAS", "CDMETHOD", "RESO", "RESOOFF", "NORESO", "RMETHH", "RMETHV", "RFACH", "RESOFACH",
                          "HRFAC", "HRESOFAC", "RFACV", "RESOFACV", "RSZONER", "RESOZONER", "RSZONEDH",
                          "RESOZONEDH", "PRIORULES"})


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
        found += sorted(matches, key=natural_key)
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


def natural_key(path: Path):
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
                    words[k] = quote(str(candidate.resolve()))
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


def quote(text: str) -> str:
    return f'"{text}"' if re.search(r"[\s,]", text) else text


def switches_resolution_on(text: str) -> bool:
    """``RESO <method>`` other than OFF: the stack command that makes BlueSky resolve conflicts itself."""
    words = text.replace(",", " ").split()
    return len(words) >= 2 and words[0].upper() == "RESO" and words[1].upper() not in ("OFF", "NONE")
