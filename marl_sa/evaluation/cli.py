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
import csv
import math
import os
import re
import signal
import sys
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from marl_sa.core import airspace
from marl_sa.evaluation import runner
from marl_sa.evaluation.pool import run_batch
from marl_sa.evaluation.results import (
    BASELINES,
    COLUMNS,
    METRIC_COLUMNS,
    Policy,
    Run,
    episode_row,
    open_rows,
    read_rows,
    recorded_path,
    recorder,
)
from marl_sa.evaluation.scn import (
    CDR_COMMANDS,
    Command,
    Scenario,
    find_scenarios,
    load_scenario,
    switches_resolution_on,
    time_limit_s,
)
from marl_sa.evaluation.tables import (
    ENVIRONMENT_LABELS,
    METRIC_DECIMALS,
    METRICS,
    SUMMARY_METRICS,
    episodes_frame,
    paired_differences,
    write_summary,
    write_table,
)
from marl_sa.procs import clip
from marl_sa.rl.policy_file import CheckpointError, check_policy, checkpoint_paths, run_name, run_policy
from marl_sa.scenarios import MAX_EPISODES, write_set
from marl_sa.usage import EXIT_USAGE, OneLineParser, UsageError, fail

EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 130  # and EXIT_USAGE (2), marl_sa.usage's
PROG = "python -m marl_sa.evaluate"
MAX_TIME_LIMIT_S = 7 * 24 * 3600.0  # a week of simulated time: beyond any scenario, within any clock's range
WORKERS_PER_CORE_MAX = 4  # each worker is a BlueSky of a few hundred MB at full speed on a core
TRACKS_AUTO_MAX = 50  # tracks are on by default for batches of up to this many episodes
DEVICES = ("cpu", "cuda", "auto")  # marl_sa.rl.policy.DEVICES, named here so that the command line needs no torch


def _tag_safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", text).strip("_") or "policy"


def resolve_checkpoint(spec: str) -> Path:
    """The checkpoint file a spec names: the path itself, ``PATH.safetensors``, or ``DIR/policy.safetensors``."""
    path = Path(spec).expanduser()
    candidates = [path]
    if path.is_dir():
        candidates = [checkpoint_paths(run_policy(path))[0]]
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
            tag = run_name(path)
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


def fast_groups(jobs: list[tuple[Policy, Scenario, dict]], run: Run):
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


def _run_fast(jobs: list[tuple[Policy, Scenario, dict]], run: Run, writer, rows_file, echo, args, n_workers: int,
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
    (replay or run_batch)(replay_jobs, Run(out, total=len(replay_jobs)), buffer, n_workers, workdir, (),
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
        if any(switches_resolution_on(part) for part in c.text.split(";")):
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
        progress_s=runner.PROGRESS_S,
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
    done_rows, rows_file = open_rows(rows_path, args.retry_failed)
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
        run = Run(out, total=len(todo))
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
                writer.writerow(episode_row(p, s, job, None, f"failed: {reason}"))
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
    write_summary(out, rows, policies=column_order([p.tag for p in policies], rows))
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
    write_table(csv_path, table)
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


def column_order(tags: Sequence[str], rows: Sequence[dict]) -> list[str]:
    """The summary's policy columns: the --policy order, then any other policy a resumed episodes.csv holds
    (in the order its rows give them), so that the columns do not follow the order the workers finished in."""
    present = list(dict.fromkeys(r["policy"] for r in rows))
    first = [t for t in dict.fromkeys(tags) if t in present]
    return first + [p for p in present if p not in first]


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
    write_table(out_dir / "episodes.csv", merged)
    write_summary(out_dir, merged)
    print(f"merged {len(merged)} episodes of {len(dirs)} folders into {out_dir / 'episodes.csv'}, "
          f"{out_dir / 'summary.md'}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__,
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
    _add_rename(p, "with --merge: ")
    return p


def _add_rename(p: argparse.ArgumentParser, when: str = "") -> None:
    """Add merge's --rename of policy columns; ``when`` opens its help where it applies only with another option."""
    p.add_argument("--rename", action="append", default=[], metavar="OLD=NEW",
                   help=f"{when}rename a policy column (rename several to one name to pool them)")


def _subcommand_parser(name: str, description: str) -> OneLineParser:
    return OneLineParser(prog=f"{PROG} {name}", description=description)


def build_merge_parser() -> argparse.ArgumentParser:
    p = _subcommand_parser("merge", "Put several evaluation folders side by side: one episodes.csv (with a source "
                          "column) and one summary. Rows are not deduplicated: pooling the same scenarios evaluated "
                          "with several weight seeds is the point of --rename.")
    p.add_argument("dirs", nargs="+", metavar="DIR")
    p.add_argument("--out", required=True, metavar="DIR")
    _add_rename(p)
    return p


def build_compare_parser() -> argparse.ArgumentParser:
    p = _subcommand_parser("compare", "Policy A minus policy B on the episodes both flew ok in one evaluation "
                          "folder: the mean difference in NMACs, speed adherence and LoS time per case and overall, "
                          "with a 95% bootstrap interval over the paired scenarios. Writes DIR/compare-A-vs-B.csv.")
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
        return fail(e, EXIT_USAGE)
    except RuntimeError as e:
        return fail(e, EXIT_FAILED)
    except OSError as e:  # --out a file or under one, a folder one cannot write to
        if e.filename is None:  # not about a file or folder
            raise
        return fail(f"cannot write {e.filename}: {e.strerror}: give an --out you can write to", EXIT_USAGE)
