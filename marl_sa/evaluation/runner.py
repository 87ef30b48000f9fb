"""One episode replayed in this process's BlueSky with the plugin advising (`run_episode`), and the worker
process that replays them one after another (`worker_main`): the worker side of the pool."""

from __future__ import annotations

import csv
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

from marl_sa.evaluation.scn import Command, quote
from marl_sa.procs import clip, die_with_parent

# A worker says how far its simulation has got every PROGRESS_S of wall time (the pool's wall guard reads it).
PROGRESS_S = 5.0
STALL_STEPS = 200  # steps without simulated time advancing: the file held or quit the simulation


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
    own = [f"MARLSA POLICY {quote(job['policy_spec'])}", "MARLSA ON"]
    if job.get("stop_in_los"):
        own.append("MARLSA STOPLOS ON")
    if job.get("sample_seed") is not None:
        own.append(f"MARLSA SAMPLE ON {job['sample_seed']}")
    if job.get("track_path"):
        own.append(f"MARLSA LOG {quote(job['track_path'])}")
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
    sim.stack(f"MARLSA METRICS {quote(str(metrics_path))}", "MARLSA LOG OFF", "MARLSA OFF", "MARLSA STOPLOS OFF",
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


def worker_main(conn, workdir: str, log_path: str, plugins: tuple[str, ...] = (), parent_pid: int | None = None
                 ) -> None:
    """A worker process: one BlueSky, episodes in, results out, until told to stop or the pipe closes."""
    if parent_pid is not None:
        die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us
    # The workers are the parallelism: a policy's torch threads beyond one only fight BlueSky and each
    # other for the cores, and make a tick slower, not faster (docs/performance.md, "Figures that code
    # comments state"). Set before anything imports torch.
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
