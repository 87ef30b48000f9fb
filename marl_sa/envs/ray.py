"""Ray for the trainer's rollout environments (``pip install marl-sa[ray]``), on one machine or across a
cluster, and Ray itself (`connect`, `connected`, `cluster_cpus`), which the evaluation's Ray tasks
(:mod:`marl_sa.evaluation.ray`) use too.

Nothing here imports ``ray`` until a function is called: ``import marl_sa.evaluation.cli`` and ``marl_sa.rl.train``
stay free of it. Every entry point takes ``address``: None starts a local Ray with this machine's cores (and
shuts it down after); an address (``ray start --head`` printed it, or ``auto``) joins that cluster. Where Ray
is already running in this process (a caller's ``ray.init``), it is used as it is and left running.

Training (`RayVectorEnv`): ``marl_sa.envs.vector.VectorEnv``'s interface and batches, its environments in Ray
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
import math
import os
import signal
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from marl_sa.envs.types import EnvConfig, WorkerError
from marl_sa.envs.vector import VectorEnv, _pack, _Server
from marl_sa.procs import clip

BACKENDS = ("bluesky", "fast")


# ------------------------------------------------------------------------------------------- Ray itself


def import_ray():
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("Ray is not installed: pip install 'marl-sa[ray]'") from exc
    return ray


def connect(address: str | None = None) -> bool:
    """Connect this process to Ray; True when this call started it (the caller then shuts it down).

    ``address`` None starts a local Ray with this machine's cores; otherwise it joins that cluster. Ray's
    workers' output (BlueSky's chatter) stays in Ray's logs rather than on this terminal."""
    ray = import_ray()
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
            import_ray().shutdown()


def cluster_cpus() -> int:
    """The CPUs of the Ray cluster this process is connected to."""
    return max(1, int(import_ray().cluster_resources().get("CPU", 1)))


def as_actor(cls, **options):
    return import_ray().remote(**options)(cls)


def death(exc: Exception) -> str:
    """Ray's account of a dead actor or task, in one line: its exit detail where it gives one."""
    text = str(exc)
    for marker in ("Worker exit detail: ", "The actor is dead because "):
        if marker in text:
            return clip(text.split(marker, 1)[1].split(". ")[0], 200)
    return clip(f"{type(exc).__name__}: {text}", 200)


def kill(actor) -> None:
    with contextlib.suppress(Exception):
        import_ray().kill(actor, no_restart=True)


# --------------------------------------------------------------------------------------------- training


class EnvShard:
    """A Ray actor holding environments ``seeds`` of a RayVectorEnv: one SeparationEnv (its own BlueSky) or a
    FastVectorEnv of len(seeds). It answers VectorEnv's protocol (`marl_sa.envs.vector._Server`) for each of them."""

    def __init__(self, backend: str, config: EnvConfig, seeds: list[int], workdir):
        self.backend = backend
        if backend == "bluesky":
            from marl_sa.envs.env import SeparationEnv

            if len(seeds) != 1:
                raise ValueError("a BlueSky actor holds one environment (one BlueSky per process)")
            self.server = _Server(SeparationEnv(config, seed=seeds[0], workdir=workdir), seeds[0])
        else:
            from marl_sa.envs.fastsim import FastVectorEnv

            self.env = FastVectorEnv(len(seeds), 0, config)
            self.env.seeds = list(seeds)  # reset() seeds environment j from seeds[j]: these, not seed 0's
            self.episode = np.zeros(len(seeds), dtype=np.int64)
            self.rows = np.zeros(len(seeds), dtype=np.int64)  # batch rows per environment

    def pid(self) -> tuple[int, str]:
        return os.getpid(), import_ray().util.get_node_ip_address()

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
            flags = np.stack([out.terminated[a:b], out.truncated[a:b], out.nmac[a:b]]).tobytes()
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
    """`marl_sa.envs.vector.VectorEnv` with its environments in Ray actors: ``reset()`` then ``step(actions)``, the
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
            cls = as_actor(EnvShard, num_cpus=min(1.0, cpus / len(self._shards)), max_restarts=0,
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
        ray = import_ray()
        j = self._shard_of[k]
        a, b = self._shards[j]
        if self._answers[j] is None:
            try:
                self._answers[j] = ray.get(self._refs[j], timeout=timeout_s)
            except ray.exceptions.GetTimeoutError as exc:
                raise WorkerError(f"{self._describe(j)} did not answer in {timeout_s:.0f} s") from exc
            except ray.exceptions.RayActorError as exc:
                raise WorkerError(f"{self._describe(j)} died ({death(exc)}); its episode is lost") from exc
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
            kill(actor)
        self._actors = []
        if self._started_ray:
            import_ray().shutdown()

    @property
    def pids(self) -> list[int]:
        """The actors' process ids, in shard order (on their own nodes)."""
        ray = import_ray()
        for j, actor in enumerate(self._actors):
            if self._where[j] is None:
                self._where[j] = ray.get(actor.pid.remote())
        return [w[0] for w in self._where if w is not None]

