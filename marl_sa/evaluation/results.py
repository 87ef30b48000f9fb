"""episodes.csv: the policy columns, the columns of a row, and the rows read, resumed and written (each
appended and flushed as its episode ends, so that an interrupted evaluation leaves a valid file)."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from marl_sa.evaluation.scn import Scenario
from marl_sa.usage import UsageError

BASELINES = ("none", "mvp")
# speed_adherence counts |cas - desired| <= 10 kt (inclusive, with metrics.ADHERENCE_MARGIN_MPS so that float noise
# cannot decide it); speed_adherence_strict counts < 10 kt: the paper's "within 10 kt" allows both.
METRIC_COLUMNS = ("density", "aircraft", "nmacs", "los_time_s", "speed_adherence", "speed_adherence_strict",
                  "sim_time_s", "hover_share", "removed_destination", "removed_eta", "removed_nmac",
                  "removed_stopped_in_los")
COLUMNS = ("policy", "weights_seed", "scenario", "case", "seed", "index", "nominal_density", *METRIC_COLUMNS,
           "actions", "stop_in_los", "backend", "wall_s", "status", "ended", "time_limit_s", "warnings", "policy_spec",
           "path")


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


@dataclass
class Run:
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


def open_rows(path: Path, retry_failed: bool) -> tuple[list[dict], object]:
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
            write_rows(path, keep)
        rows = keep
    f = open(path, "a", newline="")  # noqa: SIM115 - appended to as episodes finish
    if f.tell() == 0:
        csv.writer(f).writerow(COLUMNS)
        f.flush()
    return rows, f


def write_rows(path: Path, rows: Sequence[dict], columns: Sequence[str] = COLUMNS) -> None:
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


def episode_row(policy: Policy, scenario: Scenario, job: dict, result: dict | None, status: str) -> dict:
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


def recorder(writer, rows_file, run: Run, echo):
    """``record(policy, scenario, job, result, status, note=None)``: the episode's row appended and flushed at
    once (a kill loses no finished episode), counted in ``run`` and said in one line, ending in ``note`` or
    the wall time; it returns the row. Every runner of episodes writes its rows through one."""

    def record(policy: Policy, scenario: Scenario, job: dict, result: dict | None, status: str,
               note: str | None = None) -> dict:
        row = episode_row(policy, scenario, job, result, status)
        writer.writerow(row)
        rows_file.flush()
        run.done += 1
        run.failed += status != "ok"
        metrics = (f"nmacs {as_float(row['nmacs']):.0f}, LoS {as_float(row['los_time_s']):.0f} s, adherence "
                   f"{as_float(row['speed_adherence']):.3f}, density {as_float(row['density']):.0f}"
                   if status == "ok" else status)
        echo(f"[{run.done}/{run.total}] {policy.label} {scenario.name}: {metrics} "
             f"({note or (row['wall_s'] or '-') + ' s'})")
        return row

    return record


def as_float(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan
