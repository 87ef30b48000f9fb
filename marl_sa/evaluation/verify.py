"""Re-fly rows of an evaluation folder and check that the current code and files give them again, exactly.

    python -m marl_sa.verify experiments/results/recipe [--rows 2] [--seed 0] [--policy TAG...]

A committed results table is only worth its numbers if they come out of the committed code, checkpoints and
scenario files. This command takes ``--rows`` ok rows per policy column (and weight seed) of DIR/episodes.csv,
drawn with ``--seed``, flies each again with ``python -m marl_sa.evaluate`` under the options the row records
(its backend, greedy or sampled actions, early termination, time limit, policy file) and compares every metric
column as written. A row whose scenario file is gone is flown from the file that ``marl_sa.core.airspace`` writes
for its case, seed and index, as ``evaluate --cases`` wrote it. Exit status: 0 when every row came out the
same, 1 when any differed or could not be flown again (each printed), 2 on a usage error.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from marl_sa.core import airspace
from marl_sa.evaluation import cli, results
from marl_sa.usage import EXIT_USAGE, OneLineParser, UsageError

EXIT_OK, EXIT_DIFFERED = 0, 1  # and EXIT_USAGE (2), marl_sa.usage's
# What a row's episode produced; identity and bookkeeping columns (wall time, paths, warnings) are not compared.
COMPARED = (*results.METRIC_COLUMNS, "status", "ended", "stop_in_los", "actions", "backend", "time_limit_s")
MAX_ROWS = 1000


def pick_rows(rows: Sequence[dict], per_column: int, rng: np.random.Generator,
              policies: Sequence[str] = ()) -> list[dict]:
    """``per_column`` ok rows of each (policy, weight seed) column, drawn without replacement, in file order."""
    columns: dict[tuple[str, str], list[int]] = {}
    for i, r in enumerate(rows):
        if r.get("status") == "ok" and (not policies or r["policy"] in policies):
            columns.setdefault((r["policy"], r.get("weights_seed", "")), []).append(i)
    chosen: list[int] = []
    for key in sorted(columns):
        idx = columns[key]
        take = min(per_column, len(idx))
        chosen += sorted(rng.choice(idx, size=take, replace=False).tolist())
    return [rows[i] for i in sorted(chosen)]


def scenario_file(row: dict, folder: Path, spare: Path) -> Path:
    """The row's scenario: its recorded file (relative to the results folder or the working directory), else
    the file the generator writes for its case, seed and index."""
    recorded = Path(row["path"])
    for candidate in (recorded, folder / recorded, folder / "scenarios" / recorded.name):
        if candidate.is_file():
            return candidate
    if row.get("case") in airspace.CASES and row.get("seed") != "" and row.get("index") != "":
        plan = airspace.plan_episode(row["case"], int(row["seed"]), int(row["index"]))
        path = spare / airspace.scn_filename(row["case"], int(row["seed"]), int(row["index"]))
        path.write_text(airspace.to_scn(plan))
        return path
    raise FileNotFoundError(f"{row['scenario']}: its file {row['path']} is gone and it is not a generated "
                            "episode (no case, seed and index)")


def _policy_spec(row: dict, folder: Path) -> str:
    spec = row["policy_spec"]
    if spec.lower() in results.BASELINES:
        return spec.lower()
    for candidate in (Path(spec), folder / spec):
        if candidate.exists():
            return str(candidate)
    raise FileNotFoundError(f"policy {row['policy']}: its checkpoint {spec} is gone")


def rerun_argv(row: dict, scenario: Path, spec: str, out: Path, bluesky_dir: str | None) -> list[str]:
    """The evaluate command line that flies ``row`` again into ``out``."""
    tag = "policy" if spec in results.BASELINES else "rerun"
    argv = ["--policy", f"{tag}={spec}", "--scenarios", str(scenario), "--out", str(out), "--workers", "1",
            "--backend", row.get("backend") or "bluesky", "--time-limit", row["time_limit_s"],
            "--early-termination", row.get("stop_in_los") or "off", "--no-tracks"]
    if row.get("backend") == "fast":
        argv += ["--crosscheck", "0"]
    if row.get("actions") == "sampled":
        argv.append("--sample")
    if bluesky_dir:
        argv += ["--bluesky-dir", bluesky_dir]
    return argv


def differences(committed: dict, now: dict) -> list[str]:
    return [f"{c}: committed {committed.get(c, '')!r}, now {now.get(c, '')!r}" for c in COMPARED
            if committed.get(c, "") != now.get(c, "")]


def verify(folder: Path, per_column: int, seed: int, policies: Sequence[str] = (),
           bluesky_dir: str | None = None) -> int:
    rows = results.read_rows(folder / "episodes.csv")
    if not rows:
        raise UsageError(f"{folder / 'episodes.csv'} holds no rows: give an evaluation folder")
    unknown = sorted(set(policies) - {r["policy"] for r in rows})
    if unknown:
        raise UsageError(f"--policy {unknown[0]}: not a policy column of {folder / 'episodes.csv'}")
    chosen = pick_rows(rows, per_column, np.random.default_rng(seed), policies)
    bad = 0
    with tempfile.TemporaryDirectory(prefix="marl_sa-verify-") as tmp:
        for k, row in enumerate(chosen):
            name = f"{row['policy']}{'-s' + row['weights_seed'] if row.get('weights_seed') else ''} {row['scenario']}"
            where = Path(tmp) / str(k)
            where.mkdir()
            try:
                argv = rerun_argv(row, scenario_file(row, folder, where), _policy_spec(row, folder), where / "out",
                                  bluesky_dir)
            except (FileNotFoundError, ValueError) as e:
                print(f"[{k + 1}/{len(chosen)}] {name}: cannot fly it again: {e}", flush=True)
                bad += 1
                continue
            log = where / "evaluate.log"
            with open(log, "w") as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
                code = cli.main(argv)
            again = results.read_rows(where / "out" / "episodes.csv")
            if len(again) != 1:
                tail = " | ".join(log.read_text().strip().splitlines()[-3:])
                print(f"[{k + 1}/{len(chosen)}] {name}: evaluate gave {len(again)} rows (exit {code}): {tail}",
                      flush=True)
                bad += 1
                continue
            diff = differences(row, again[0])
            bad += bool(diff)
            print(f"[{k + 1}/{len(chosen)}] {name}: " + ("same" if not diff else "DIFFERS: " + "; ".join(diff)),
                  flush=True)
    print(f"{len(chosen) - bad} of {len(chosen)} rows of {folder / 'episodes.csv'} came out the same")
    return EXIT_DIFFERED if bad else EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="python -m marl_sa.verify", description=__doc__,
                          formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", metavar="DIR", help="an evaluation folder (its episodes.csv)")
    p.add_argument("--rows", type=int, default=2, metavar="K",
                   help=f"rows per policy column and weight seed, 1 to {MAX_ROWS} (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the draw of rows (default 0)")
    p.add_argument("--policy", nargs="+", default=[], metavar="TAG", help="only these policy columns")
    p.add_argument("--bluesky-dir", default=None, metavar="DIR", help="BlueSky workdir (as evaluate's)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if not 1 <= args.rows <= MAX_ROWS or args.seed < 0:
            raise UsageError(f"--rows must be 1 to {MAX_ROWS} and --seed non-negative, got {args.rows}, {args.seed}")
        return verify(Path(args.dir), args.rows, args.seed, args.policy, args.bluesky_dir)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
