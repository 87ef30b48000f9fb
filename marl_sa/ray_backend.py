"""Ray as the parallel engine (``pip install marl-sa[ray]``): the evaluation's episodes as Ray tasks and the
trainer's rollout environments as Ray actors, on one machine or across a cluster.

Nothing here imports ``ray`` until a function is called: ``import marl_sa.evaluate`` and ``marl_sa.train``
stay free of it. Every entry point takes ``address``: None starts a local Ray with this machine's cores (and
shuts it down after); an address (``ray start --head`` printed it, or ``auto``) joins that cluster. Where Ray
is already running in this process (a caller's ``ray.init``), it is used as it is and left running.

Evaluation (`run_batch`, `run_fast`): the drop-ins for ``evaluate.run_batch`` and ``evaluate._run_fast``,
same arguments, same rows, written to episodes.csv as each episode ends; resuming is evaluate()'s, which skips
the rows already there. On BlueSky each episode is one Ray task, a call of `EpisodeActor.run`: the actor is
the pool's worker, one BlueSky kept across episodes as the pool keeps it (a plain task would start a BlueSky
per episode, or depend on Ray reusing its worker processes), a file that sets up BlueSky's own resolution
given a fresh one, its episode replayed by ``evaluate.run_episode``. A task whose actor dies, or whose
simulated time stands still for evaluate's wall guard, becomes a failed row saying so, and a new actor takes
the next episode. On the fast backend a task flies a chunk of episodes (``evaluate_fast.fly``); one that dies
or overruns ``task_timeout_s`` makes failed rows of its chunk. The BlueSky cross-check of a sample runs on
Ray too.

Training (`RayVectorEnv`): ``marl_sa.vector.VectorEnv``'s interface and batches, its environments in Ray
actors (one BlueSky each, or a shard of N fast-backend environments) and the learner in this process. Each
actor asks for one CPU, or an equal share of the cluster's CPUs where it has fewer than actors. A dead actor
is a ``WorkerError`` as soon as Ray reports its process dead, as a dead worker of VectorEnv is: the trainer
stops at its last committed update, which ``--resume`` continues. The actor is not restarted and its rollout
not redone: its episode's simulation state went with it, and a redone rollout would not be the same batch.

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
import threading
import time
import traceback
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from marl_sa import evaluate as E
from marl_sa.env import EnvConfig
from marl_sa.vector import VectorEnv, WorkerError, _pack, _Server

FAST_TASK_TIMEOUT_S = 3600.0  # wall time for one chunk of fast-backend episodes before its rows fail
BACKENDS = ("bluesky", "fast")


# ------------------------------------------------------------------------------------------- Ray itself


def _ray():
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("Ray is not installed: pip install 'marl-sa[ray]'") from exc
    return ray


def connect(address: str | None = None) -> bool:
    """Connect this process to Ray; True when this call started it (the caller then shuts it down).

    ``address`` None starts a local Ray with this machine's cores; otherwise it joins that cluster. Ray's
    workers' output (BlueSky's chatter) stays in Ray's logs rather than on this terminal."""
    ray = _ray()
    if ray.is_initialized():
        return False
    previous = signal.getsignal(signal.SIGTERM)
    if address is None:
        ray.init(address="local", num_cpus=len(os.sched_getaffinity(0)), include_dashboard=False,
                 log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    # ray.init puts in a SIGTERM handler of its own (sys.exit); the caller's stays, such as evaluate's, which stops
    # a run as Ctrl-C does and still writes its summary.
    if previous is not None and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, previous)
    return True


@contextlib.contextmanager
def connected(address: str | None = None) -> Iterator[None]:
    """Ray for the duration of a ``with`` block: started (or joined) on entry, shut down on exit if started here."""
    started = connect(address)
    try:
        yield
    finally:
        if started:
            _ray().shutdown()


def cluster_cpus() -> int:
    """The CPUs of the Ray cluster this process is connected to."""
    return max(1, int(_ray().cluster_resources().get("CPU", 1)))


def _remote(cls, **options):
    return _ray().remote(**options)(cls)


def _death(exc: Exception) -> str:
    """Ray's account of a dead actor or task, in one line: its exit detail where it gives one."""
    text = str(exc)
    for marker in ("Worker exit detail: ", "The actor is dead because "):
        if marker in text:
            return E._clip(text.split(marker, 1)[1].split(". ")[0], 200)
    return E._clip(f"{type(exc).__name__}: {text}", 200)


def _killed(actor) -> None:
    with contextlib.suppress(Exception):
        _ray().kill(actor, no_restart=True)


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
        # A policy's torch threads beyond one only fight BlueSky for the cores (evaluate._worker_main):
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
            from marl_sa import sim

            self.simulation = sim.Simulation(workdir, plugins=("MARLSA", *plugins))
        except Exception as exc:
            self.init_error = f"{type(exc).__name__}: {exc}"
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver handles Ctrl-C and stops the actors
        self.tmp = tempfile.mkdtemp(prefix="marl-sa-eval-")

    def ready(self) -> tuple[int, str, str | None]:
        """(pid, node address, why BlueSky did not start or None)."""
        return os.getpid(), _ray().util.get_node_ip_address(), self.init_error

    def run(self, job: dict, progress, key: int) -> dict:
        """One episode (``evaluate.run_episode``); its simulated time goes to ``progress`` as it advances."""
        job = dict(job, metrics_path=str(Path(self.tmp) / "metrics.csv"))
        try:
            return E.run_episode(self.simulation, job, progress=lambda t: progress.report.remote(key, t))
        except Exception as exc:
            traceback.print_exc()
            why = f"{type(exc).__name__}: {E._clip(exc, 200)}"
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

    fits = E._Worker.fits  # the pool's rule: a file that needs a fresh BlueSky gets one

    def name(self) -> str:
        return f"actor {self.k}" + (f" (pid {self.pid} on {self.node})" if self.pid else "")


def run_batch(jobs: list[tuple], run, rows_file, n_workers: int | None, workdir: Path,
              plugins: tuple[str, ...] = (), echo=print, *, address: str | None = None) -> None:
    """``evaluate.run_batch`` on Ray: ``jobs`` on up to ``n_workers`` EpisodeActors (None: one per CPU of the
    cluster), one row appended to ``rows_file`` per finished episode."""
    ray = _ray()
    with connected(address):
        logs = run.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        writer = csv.DictWriter(rows_file, fieldnames=list(E.COLUMNS))
        pending = list(jobs)
        n = min(n_workers or cluster_cpus(), cluster_cpus(), len(pending))
        actor_cls = _remote(EpisodeActor, num_cpus=1, max_restarts=0, max_task_retries=0)
        board = _remote(Progress, num_cpus=0).remote()
        keys = iter(range(sys.maxsize))

        def spawn(k: int) -> _Runner:
            actor = actor_cls.remote(str(workdir), tuple(plugins), str(logs / f"ray-{k}.log"))
            return _Runner(k, actor, actor.ready.remote())

        runners = {k: spawn(k) for k in range(n)}
        next_k = n
        init_failures = 0

        record = E.recorder(writer, rows_file, run, echo)

        def retire(r: _Runner) -> None:
            nonlocal next_k
            _killed(r.actor)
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
                timeout = min([E.PROGRESS_S] + [r.advanced_s + E._wall_guard_s(r.job[2]) - time.monotonic()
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
                            why = _death(exc)
                        if why is None:
                            init_failures = 0
                            continue
                        init_failures += 1
                        retire(r)
                        if init_failures >= 2:
                            raise RuntimeError(f"BlueSky did not start: {why}; see {logs}")
                        continue
                    policy, scenario, job = r.job
                    reached = E._reached(r)
                    r.job, r.ref = None, None
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        record(policy, scenario, job, None,
                               f"failed: the worker process died ({r.name()}: {_death(exc)}){reached}")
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
                    if stalled_s > E._wall_guard_s(r.job[2]):
                        record(*r.job, None, f"failed: hung: its simulated time did not advance for "
                                             f"{stalled_s:.0f} s of wall time{E._reached(r)}")
                        r.job, r.ref = None, None
                        retire(r)
        finally:
            for r in runners.values():
                _killed(r.actor)
            _killed(board)


# -------------------------------------------------------------------------------- evaluation: fast backend


def fly_chunk(model, plans: list, case: str, stop_in_los: bool, sample_seeds: tuple[int, ...] | None,
              limits_s: list[float]) -> list[dict]:
    """A Ray task's chunk of fast-backend episodes: ``evaluate_fast.fly`` over ``plans``, their metrics rows."""
    from marl_sa.evaluate_fast import fly, limits_of

    return fly(model, plans, case=case, stop_in_los=stop_in_los, sample_seeds=sample_seeds,
               limit_s=limits_of(plans, limits_s))


def run_fast(jobs: list[tuple], run, writer, rows_file, echo, args, n_workers: int | None, workdir: Path,
             out: Path, *, address: str | None = None, episodes_per_task: int | None = None,
             task_timeout_s: float = FAST_TASK_TIMEOUT_S) -> bool:
    """``evaluate._run_fast`` on Ray: the fast-backend episodes in tasks of ``episodes_per_task`` (default: an
    even share of the cluster's CPUs, at most evaluate_fast.ENVS_AT_ONCE), as many at once as the cluster has
    CPUs, one row each as its task ends; then the BlueSky cross-check of a sample (`run_batch`). A task that dies
    or runs past ``task_timeout_s`` makes a failed row of each of its episodes. True: the cross-check failed.

    Rows equal the in-process path's, greedy or sampled (each episode draws from its own generator)."""
    from marl_sa.evaluate_fast import ENVS_AT_ONCE, plan_of

    ray = _ray()
    with connected(address):
        task = ray.remote(num_cpus=1, max_retries=0)(fly_chunk)
        cpus = cluster_cpus()
        per_task = episodes_per_task or max(1, min(ENVS_AT_ONCE, math.ceil(len(jobs) / cpus)))
        queue = []  # (its episodes, the arguments of its task)
        for case, stop, group, model in E.fast_groups(jobs, run):
            model_ref = ray.put(model)
            for i in range(0, len(group), per_task):
                chunk = group[i:i + per_task]
                queue.append((chunk, (model_ref, [plan_of(s) for _, s, _ in chunk], case, stop,
                                      E.sample_seeds_of(chunk), [job["time_limit_s"] for _, _, job in chunk])))
        # No more tasks than CPUs in flight, so that a task's wall time is its own, not its wait in Ray's queue.
        in_flight: dict = {}  # ref -> (its episodes, when it was submitted)
        fast_rows: list[tuple[dict, tuple]] = []
        record = E.recorder(writer, rows_file, run, echo)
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
                            why = f"its task died ({_death(exc)})"
                    else:
                        ray.cancel(ref, force=True)
                    for k, (p, s, job) in enumerate(chunk):
                        if rows is None:
                            record(p, s, job, None, f"failed: {why}", note="fast")
                        else:
                            fast_rows.append((record(p, s, job, E.fast_result(job, rows[k]), "ok", note="fast"),
                                              (p, s, job)))
        finally:
            for ref in in_flight:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
        return E.crosscheck(fast_rows, args, n_workers, workdir, out, replay=run_batch)


# --------------------------------------------------------------------------------------------- training


class EnvShard:
    """A Ray actor holding environments ``seeds`` of a RayVectorEnv: one SeparationEnv (its own BlueSky) or a
    FastVectorEnv of len(seeds). It answers VectorEnv's protocol (`marl_sa.vector._Server`) for each of them."""

    def __init__(self, backend: str, config: EnvConfig, seeds: list[int], workdir):
        self.backend = backend
        if backend == "bluesky":
            from marl_sa.env import SeparationEnv

            if len(seeds) != 1:
                raise ValueError("a BlueSky actor holds one environment (one BlueSky per process)")
            self.server = _Server(SeparationEnv(config, seed=seeds[0], workdir=workdir), seeds[0])
        else:
            from marl_sa.fastsim import FastVectorEnv

            self.env = FastVectorEnv(len(seeds), 0, config)
            self.env.seeds = list(seeds)  # reset() seeds environment j from seeds[j]: these, not seed 0's
            self.episode = np.zeros(len(seeds), dtype=np.int64)
            self.rows = np.zeros(len(seeds), dtype=np.int64)  # batch rows per environment

    def pid(self) -> tuple[int, str]:
        return os.getpid(), _ray().util.get_node_ip_address()

    def handle(self, cmd: str, args: list) -> list:
        """``_Server.handle(cmd, arg)`` for each environment of the shard, ``args`` one per environment."""
        if self.backend == "bluesky":
            return [self.server.handle(cmd, args[0])]
        if cmd == "reset":
            batch = self.env.reset()  # episode numbers go on counting, as _Server's and FastVectorEnv's do
            return [(int(e), pack) for e, pack in zip(self.episode, self._packs(batch), strict=True)]
        if cmd != "step":
            raise ValueError(f"unknown command {cmd!r}")
        out = self.env.step(np.frombuffer(b"".join(args), np.int64))
        bounds = np.concatenate([[0], np.cumsum(self.rows)])
        finished = {ep["env"]: {k: v for k, v in ep.items() if k != "env"} for ep in out.episodes}
        finals = self._packs(out.final, only_rows=True)
        answers = []
        for j, pack in enumerate(self._packs(out.batch)):
            a, b = bounds[j], bounds[j + 1]
            flags = np.stack([out.terminated[a:b], out.truncated[a:b]]).tobytes()
            if j in finished:
                self.episode[j] += 1
            answers.append((out.rewards[a:b].tobytes(), flags, finished.get(j), finals[j], int(self.episode[j]), pack))
        return answers

    def _packs(self, batch, only_rows: bool = False) -> list:
        """``vector._pack`` of each environment's rows of ``batch`` (None for one without rows, if ``only_rows``)."""
        counts = np.bincount(batch.env_index, minlength=len(self.episode))
        if not only_rows:
            self.rows = counts
        packs, start = [], 0
        for n in counts.tolist():
            rows = _Rows(batch.callsigns[start:start + n], batch.ownship[start:start + n],
                         batch.intruders[start:start + n], batch.mask[start:start + n])
            packs.append(None if only_rows and not n else _pack(rows))
            start += n
        return packs


@dataclass
class _Rows:
    """What ``vector._pack`` reads of a tick."""

    callsigns: Sequence[str]
    ownship: np.ndarray
    intruders: np.ndarray
    mask: np.ndarray


class RayVectorEnv(VectorEnv):
    """`marl_sa.vector.VectorEnv` with its environments in Ray actors: ``reset()`` then ``step(actions)``, the
    same `Batch` and `VecStep`, and the same batches for the same seed (the fast backend's: those of
    ``FastVectorEnv(n_envs, seed, config)``).

    ``backend``: "bluesky" (one SeparationEnv per actor) or "fast" (``envs_per_actor`` FastVectorEnv
    environments per actor; default an even share of the cluster's CPUs). A dead actor raises WorkerError,
    and so does one that does not answer within ``step_timeout_s`` (``init_timeout_s`` for reset)."""

    def __init__(self, n_envs: int, seed: int, config: EnvConfig | None = None, workdir=None,
                 step_timeout_s: float = 300.0, *, backend: str = "bluesky", envs_per_actor: int | None = None,
                 address: str | None = None):
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}: one of {', '.join(BACKENDS)}")
        if backend == "bluesky" and envs_per_actor not in (None, 1):
            raise ValueError("the bluesky backend holds one environment per actor (one BlueSky per process)")
        self._init_lockstep(n_envs, seed, config, step_timeout_s)
        self._actors: list = []
        self._started_ray = connect(address)
        try:
            cpus = cluster_cpus()
            per_actor = 1 if backend == "bluesky" else (envs_per_actor or math.ceil(n_envs / cpus))
            if per_actor < 1:
                raise ValueError(f"envs_per_actor must be at least 1, got {per_actor}")
            self._shards = [(a, min(a + per_actor, n_envs)) for a in range(0, n_envs, per_actor)]
            self._shard_of = [j for j, (a, b) in enumerate(self._shards) for _ in range(a, b)]
            cls = _remote(EnvShard, num_cpus=min(1.0, cpus / len(self._shards)), max_restarts=0,
                          max_task_retries=0)
            self._actors = [cls.remote(backend, self.config, self.seeds[a:b], workdir) for a, b in self._shards]
            self._where = [None] * len(self._actors)
            self._sent: list[list] = [[] for _ in self._shards]
            self._refs: list = [None] * len(self._shards)
            self._answers: list = [None] * len(self._shards)
        except BaseException:
            self.close()
            raise

    def _describe(self, j: int) -> str:
        a, b = self._shards[j]
        envs = f"environment {a}" if b - a == 1 else f"environments {a}-{b - 1}"
        where = self._where[j]
        return f"environment actor {j} ({envs}" + (f", pid {where[0]} on {where[1]})" if where else ")")

    def _send(self, k: int, msg) -> None:
        j = self._shard_of[k]
        self._sent[j].append(msg)
        if k == self._shards[j][1] - 1:  # the shard's last environment: its commands go as one call
            cmd = msg[0]
            self._refs[j] = self._actors[j].handle.remote(cmd, [arg for _, arg in self._sent[j]])
            self._sent[j] = []

    def _recv(self, k: int, timeout_s: float):
        ray = _ray()
        j = self._shard_of[k]
        a, b = self._shards[j]
        if self._answers[j] is None:
            try:
                self._answers[j] = ray.get(self._refs[j], timeout=timeout_s)
            except ray.exceptions.GetTimeoutError as exc:
                raise WorkerError(f"{self._describe(j)} did not answer in {timeout_s:.0f} s") from exc
            except ray.exceptions.RayActorError as exc:
                raise WorkerError(f"{self._describe(j)} died ({_death(exc)}); its episode is lost") from exc
            except ray.exceptions.RayTaskError as exc:
                raise WorkerError(f"{self._describe(j)} failed:\n{exc}") from exc
            if self._where[j] is None:
                with contextlib.suppress(Exception):
                    self._where[j] = ray.get(self._actors[j].pid.remote(), timeout=timeout_s)
        answer = self._answers[j][k - a]
        if k == b - 1:
            self._answers[j], self._refs[j] = None, None
        return answer

    def close(self, timeout_s: float = 10.0) -> None:
        """Kill every actor (and the local Ray, if this env started it)."""
        if self._closed:
            return
        self._closed = True
        for actor in self._actors:
            _killed(actor)
        self._actors = []
        if self._started_ray:
            _ray().shutdown()

    @property
    def pids(self) -> list[int]:
        """The actors' process ids, in shard order (on their own nodes)."""
        ray = _ray()
        for j, actor in enumerate(self._actors):
            if self._where[j] is None:
                self._where[j] = ray.get(actor.pid.remote())
        return [w[0] for w in self._where if w is not None]

