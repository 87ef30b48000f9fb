"""Ray for the evaluation (``pip install marl-sa[ray]``): its episodes as Ray tasks, on one machine or across
a cluster. Ray itself and the trainer's Ray actors are :mod:`marl_sa.envs.ray`'s.

Nothing here imports ``ray`` until a function is called: ``import marl_sa.evaluation.cli`` and ``marl_sa.rl.train``
stay free of it. Every entry point takes ``address``: None starts a local Ray with this machine's cores (and
shuts it down after); an address (``ray start --head`` printed it, or ``auto``) joins that cluster. Where Ray
is already running in this process (a caller's ``ray.init``), it is used as it is and left running.

Evaluation (`run_batch`, `run_fast`): the drop-ins for ``pool.run_batch`` and ``cli._run_fast``,
same arguments, same rows, written to episodes.csv as each episode ends; resuming is ``cli.evaluate``'s, which skips
the rows already there. On BlueSky each episode is one Ray task, a call of `EpisodeActor.run`: the actor is
the pool's worker, one BlueSky kept across episodes as the pool keeps it (a plain task would start a BlueSky
per episode, or depend on Ray reusing its worker processes), a file that sets up BlueSky's own resolution
given a fresh one, its episode replayed by ``runner.run_episode``. A task whose actor dies, or whose
simulated time stands still for evaluate's wall guard, becomes a failed row saying so, and a new actor takes
the next episode. On the fast backend a task flies a chunk of episodes (``evaluation.fast.fly``); one that dies
or overruns ``task_timeout_s`` makes failed rows of its chunk. The BlueSky cross-check of a sample runs on
Ray too.

Paths travel as they are: a cluster needs the checkpoints, scenario files, ``--out`` and the BlueSky workdir
at the same place on every node (a shared file system), and marl-sa installed on each.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import signal
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from marl_sa.envs.ray import as_actor, cluster_cpus, connected, death, import_ray, kill
from marl_sa.evaluation import cli, pool, results, runner
from marl_sa.procs import clip

FAST_TASK_TIMEOUT_S = 3600.0  # wall time for one chunk of fast-backend episodes before its rows fail


# ----------------------------------------------------------------------------------- evaluation: BlueSky


class Progress:
    """A Ray actor the episode actors report to: how far each running episode's simulation has got."""

    def __init__(self):
        self.sim_time_s: dict[int, float] = {}

    def report(self, key: int, sim_time_s: float) -> None:
        self.sim_time_s[key] = sim_time_s

    def read(self) -> dict[int, float]:
        return dict(self.sim_time_s)


class EpisodeActor:
    """A Ray actor holding one BlueSky with the MARLSA plugin: the evaluation pool's worker process.

    Its output goes to ``log_path`` where that folder can be written on its node, else to Ray's log."""

    def __init__(self, workdir: str, plugins: tuple[str, ...], log_path: str):
        # A policy's torch threads beyond one only fight BlueSky for the cores (runner.worker_main):
        # set before anything imports torch.
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = "1"
        with contextlib.suppress(OSError):
            Path(log_path).parent.mkdir(parents=True, exist_ok=True)
            log = open(log_path, "a", buffering=1)  # noqa: SIM115 - the process's stdout/stderr until it exits
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            sys.stdout = sys.stderr = log
        self.log_name = Path(log_path).name
        self.init_error = None
        try:
            from marl_sa.adapter import sim

            self.simulation = sim.Simulation(workdir, plugins=("MARLSA", *plugins))
        except Exception as exc:
            self.init_error = f"{type(exc).__name__}: {exc}"
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver handles Ctrl-C and stops the actors
        self.tmp = tempfile.mkdtemp(prefix="marl-sa-eval-")

    def ready(self) -> tuple[int, str, str | None]:
        """(pid, node address, why BlueSky did not start or None)."""
        return os.getpid(), import_ray().util.get_node_ip_address(), self.init_error

    def run(self, job: dict, progress, key: int) -> dict:
        """One episode (``runner.run_episode``); its simulated time goes to ``progress`` as it advances."""
        job = dict(job, metrics_path=str(Path(self.tmp) / "metrics.csv"))
        try:
            return runner.run_episode(self.simulation, job, progress=lambda t: progress.report.remote(key, t))
        except Exception as exc:
            traceback.print_exc()
            why = f"{type(exc).__name__}: {clip(exc, 200)}"
            # BlueSky may be left half-updated: the driver retires this actor.
            return {"error": f"the simulation broke ({why}; traceback in logs/{self.log_name})", "metrics": None,
                    "ended": "", "warnings": [], "policy_error": None, "wall_s": 0.0, "restart": True}


@dataclass
class _Runner:
    """The driver's record of one EpisodeActor (the pool's ``_Worker``)."""

    k: int
    actor: object
    ready_ref: object | None
    pid: int | None = None
    node: str = ""
    job: tuple | None = None
    ref: object | None = None  # the running episode's result
    key: int = -1  # the running episode's progress key
    sim_time_s: float = -1.0
    advanced_s: float = 0.0
    episodes: int = 0
    ran_alone: bool = False

    fits = pool.Worker.fits  # the pool's rule: a file that needs a fresh BlueSky gets one

    def name(self) -> str:
        return f"actor {self.k}" + (f" (pid {self.pid} on {self.node})" if self.pid else "")


def run_batch(jobs: list[tuple], run, rows_file, n_workers: int | None, workdir: Path,
              plugins: tuple[str, ...] = (), echo=print, *, address: str | None = None) -> None:
    """``pool.run_batch`` on Ray: ``jobs`` on up to ``n_workers`` EpisodeActors (None: one per CPU of the
    cluster), one row appended to ``rows_file`` per finished episode."""
    ray = import_ray()
    with connected(address):
        logs = run.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        writer = csv.DictWriter(rows_file, fieldnames=list(results.COLUMNS))
        pending = list(jobs)
        n = min(n_workers or cluster_cpus(), cluster_cpus(), len(pending))
        actor_cls = as_actor(EpisodeActor, num_cpus=1, max_restarts=0, max_task_retries=0)
        board = as_actor(Progress, num_cpus=0).remote()
        keys = iter(range(sys.maxsize))

        def spawn(k: int) -> _Runner:
            actor = actor_cls.remote(str(workdir), tuple(plugins), str(logs / f"ray-{k}.log"))
            return _Runner(k, actor, actor.ready.remote())

        runners = {k: spawn(k) for k in range(n)}
        next_k = n
        init_failures = 0

        record = results.recorder(writer, rows_file, run, echo)

        def retire(r: _Runner) -> None:
            nonlocal next_k
            kill(r.actor)
            del runners[r.k]
            if any(j[0].label not in run.broken_policies for j in pending):
                runners[next_k] = spawn(next_k)
                next_k += 1

        try:
            while True:
                pending = [j for j in pending if j[0].label not in run.broken_policies]
                for r in list(runners.values()):
                    if r.ready_ref is not None or r.job is not None or not pending:
                        continue
                    i = next((i for i, j in enumerate(pending) if r.fits(j[2])), None)
                    if i is None:  # what is left needs a fresh BlueSky: retire this one
                        retire(r)
                        continue
                    r.job = pending.pop(i)
                    r.episodes += 1
                    r.ran_alone |= r.job[2]["fresh"]
                    r.key, r.sim_time_s, r.advanced_s = next(keys), -1.0, time.monotonic()
                    r.ref = r.actor.run.remote(r.job[2], board, r.key)
                busy = [r for r in runners.values() if r.job is not None]
                if not busy and (not pending or not runners):
                    break
                refs = {r.ready_ref if r.ready_ref is not None else r.ref: r for r in runners.values()
                        if r.ready_ref is not None or r.ref is not None}
                if not refs:
                    break
                timeout = min([runner.PROGRESS_S] + [r.advanced_s + pool.wall_guard_s(r.job[2]) - time.monotonic()
                                                for r in busy])
                done, _ = ray.wait(list(refs), num_returns=1, timeout=max(0.1, timeout))
                if busy:
                    reports = ray.get(board.read.remote())
                    for r in busy:
                        t = reports.get(r.key, -1.0)
                        if t > r.sim_time_s:
                            r.sim_time_s, r.advanced_s = t, time.monotonic()
                for ref in done:
                    r = refs[ref]
                    if ref == r.ready_ref:
                        r.ready_ref = None
                        try:
                            r.pid, r.node, why = ray.get(ref)
                        except ray.exceptions.RayError as exc:
                            why = death(exc)
                        if why is None:
                            init_failures = 0
                            continue
                        init_failures += 1
                        retire(r)
                        if init_failures >= 2:
                            raise RuntimeError(f"BlueSky did not start: {why}; see {logs}")
                        continue
                    policy, scenario, job = r.job
                    reached = pool.reached(r)
                    r.job, r.ref = None, None
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        record(policy, scenario, job, None,
                               f"failed: the worker process died ({r.name()}: {death(exc)}){reached}")
                        retire(r)
                        continue
                    if result.get("policy_error"):  # not the file's fault: no row, the policy is dropped
                        run.broken_policies[policy.label] = result["policy_error"]
                        continue
                    record(policy, scenario, job, result,
                           "ok" if not result.get("error") else f"failed: {result['error']}")
                    if result.get("restart"):
                        retire(r)
                for r in [r for r in runners.values() if r.job is not None]:
                    stalled_s = time.monotonic() - r.advanced_s
                    if stalled_s > pool.wall_guard_s(r.job[2]):
                        record(*r.job, None, f"failed: hung: its simulated time did not advance for "
                                             f"{stalled_s:.0f} s of wall time{pool.reached(r)}")
                        r.job, r.ref = None, None
                        retire(r)
        finally:
            for r in runners.values():
                kill(r.actor)
            kill(board)


# -------------------------------------------------------------------------------- evaluation: fast backend


def fly_chunk(model, plans: list, case: str, stop_in_los: bool, sample_seeds: tuple[int, ...] | None,
              limits_s: list[float]) -> list[dict]:
    """A Ray task's chunk of fast-backend episodes: ``evaluation.fast.fly`` over ``plans``, their metrics rows."""
    from marl_sa.evaluation.fast import fly, limits_of

    return fly(model, plans, case=case, stop_in_los=stop_in_los, sample_seeds=sample_seeds,
               limit_s=limits_of(plans, limits_s))


def run_fast(jobs: list[tuple], run, writer, rows_file, echo, args, n_workers: int | None, workdir: Path,
             out: Path, *, address: str | None = None, episodes_per_task: int | None = None,
             task_timeout_s: float = FAST_TASK_TIMEOUT_S) -> bool:
    """``cli._run_fast`` on Ray: the fast-backend episodes in tasks of ``episodes_per_task`` (default: an
    even share of the cluster's CPUs, at most evaluation.fast.ENVS_AT_ONCE), as many at once as the cluster has
    CPUs, one row each as its task ends; then the BlueSky cross-check of a sample (`run_batch`). A task that dies
    or runs past ``task_timeout_s`` makes a failed row of each of its episodes. True: the cross-check failed.

    Rows equal the in-process path's, greedy or sampled (each episode draws from its own generator)."""
    from marl_sa.evaluation.fast import ENVS_AT_ONCE, plan_of

    ray = import_ray()
    with connected(address):
        task = ray.remote(num_cpus=1, max_retries=0)(fly_chunk)
        cpus = cluster_cpus()
        per_task = episodes_per_task or max(1, min(ENVS_AT_ONCE, math.ceil(len(jobs) / cpus)))
        queue = []  # (its episodes, the arguments of its task)
        for case, stop, group, model in cli.fast_groups(jobs, run):
            model_ref = ray.put(model)
            for i in range(0, len(group), per_task):
                chunk = group[i:i + per_task]
                queue.append((chunk, (model_ref, [plan_of(s) for _, s, _ in chunk], case, stop,
                                      cli.sample_seeds_of(chunk), [job["time_limit_s"] for _, _, job in chunk])))
        # No more tasks than CPUs in flight, so that a task's wall time is its own, not its wait in Ray's queue.
        in_flight: dict = {}  # ref -> (its episodes, when it was submitted)
        fast_rows: list[tuple[dict, tuple]] = []
        record = results.recorder(writer, rows_file, run, echo)
        try:
            while queue or in_flight:
                while queue and len(in_flight) < cpus:
                    chunk, task_args = queue.pop(0)
                    in_flight[task.remote(*task_args)] = (chunk, time.monotonic())
                deadline = min(t0 for _, t0 in in_flight.values()) + task_timeout_s
                done, _ = ray.wait(list(in_flight), num_returns=1, timeout=max(0.1, deadline - time.monotonic()))
                late = [ref for ref, (_, t0) in in_flight.items()
                        if ref not in done and time.monotonic() - t0 >= task_timeout_s]
                for ref in done + late:
                    chunk, _ = in_flight.pop(ref)
                    rows, why = None, f"its task ran past {task_timeout_s:g} s of wall time"
                    if ref in done:
                        try:
                            rows = ray.get(ref)
                        except ray.exceptions.RayError as exc:
                            why = f"its task died ({death(exc)})"
                    else:
                        ray.cancel(ref, force=True)
                    for k, (p, s, job) in enumerate(chunk):
                        if rows is None:
                            record(p, s, job, None, f"failed: {why}", note="fast")
                        else:
                            fast_rows.append((record(p, s, job, cli.fast_result(job, rows[k]), "ok", note="fast"),
                                              (p, s, job)))
        finally:
            for ref in in_flight:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
        return cli.crosscheck(fast_rows, args, n_workers, workdir, out, replay=run_batch)
