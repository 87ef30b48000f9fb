"""The evaluation's process pool: one BlueSky per worker process, episodes handed out as workers free up, a
file that needs a BlueSky of its own given a fresh one, and a worker that dies or hangs (its simulated time
stands still for the wall guard) made a failed row and replaced."""

from __future__ import annotations

import contextlib
import csv
import multiprocessing as mp
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from multiprocessing.connection import wait as wait_for
from pathlib import Path

from marl_sa.evaluation.results import COLUMNS, Policy, Run, recorder
from marl_sa.evaluation.runner import worker_main
from marl_sa.evaluation.scn import Scenario

# A worker says how far its simulation has got every runner.PROGRESS_S of wall time. One whose simulated time
# has not advanced for WALL_GUARD_BASE_S (plus an allowance for stacking a long file's commands, which happens
# inside single steps) is hung; one that advances, however slowly, is not.
WALL_GUARD_BASE_S, WALL_GUARD_PER_COMMAND_S = 120.0, 0.01


@dataclass
class Worker:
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


def _spawn(ctx, k: int, workdir: Path, logs: Path, plugins: tuple[str, ...]) -> Worker:
    parent, child = ctx.Pipe()
    p = ctx.Process(target=worker_main, args=(child, str(workdir), str(logs / f"worker-{k}.log"), plugins,
                                               os.getpid()), name=f"marl-sa-eval-{k}", daemon=True)
    p.start()
    child.close()
    return Worker(k, p, parent)


def _stop(workers: Iterable[Worker]) -> None:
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


def _poll(w: Worker, ready: list) -> tuple[str, object] | None:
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
        return "lost", f"the worker process died (exit code {w.process.exitcode})" + reached(w)
    if w.job is not None and time.monotonic() - w.advanced_s > wall_guard_s(w.job[2]):
        return "lost", (f"hung: its simulated time did not advance for {time.monotonic() - w.advanced_s:.0f} s "
                        "of wall time" + reached(w))
    return None


def reached(w: Worker) -> str:
    if w.job is None:
        return ""
    limit = w.job[2]["time_limit_s"]
    return (f" (simulated {w.sim_time_s:.0f} of {limit:.0f} s when last heard of)" if w.sim_time_s >= 0
            else " (before its first progress report)")


def wall_guard_s(job: dict) -> float:
    return WALL_GUARD_BASE_S + len(job["commands"]) * WALL_GUARD_PER_COMMAND_S


def run_batch(jobs: list[tuple[Policy, Scenario, dict]], run: Run, rows_file, n_workers: int,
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
            timeout = min((w.advanced_s + wall_guard_s(w.job[2]) - time.monotonic()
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
