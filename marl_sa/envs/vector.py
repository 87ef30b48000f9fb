"""E environments, one worker process each (BlueSky is a process-wide singleton), stepped in lockstep;
optionally the first of them in this process (``in_process``), which has BlueSky to itself meanwhile.

The parent sees one batch for the policy per step: every agent of every environment as one row of padded
tensors (ownship ``[B, OWNSHIP_DIM]``, intruders ``[B, K, INTRUDER_DIM]``, mask ``[B, K]``; marl_sa.core.obs_spec),
with the environment, episode and callsign of each row. A finished environment is reset at once inside its
process, so every step is one simulated second of every environment. Seeds per environment derive from one
seed in the parent.

Rows that acted get ``rewards``, ``terminated``, ``truncated`` and ``nmac`` in the order of the batch they acted
on.
A terminated row needs no next value; a truncated one (the episode's time limit) does, and since its
environment has already moved on to a new episode, its last observation comes back in ``VecStep.final``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import select
import signal
import time
import traceback

import numpy as np

from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM
from marl_sa.envs.types import Batch, EnvConfig, VecStep, WorkerError
from marl_sa.procs import die_with_parent

POLL_S = 0.25  # how often the parent checks that a silent worker is still alive
# Before blocking on its pipe, a worker polls it without blocking, yielding its core between polls, for up
# to this long. A worker that blocks is put to sleep and the parent's write must wake it: on a virtual
# machine that costs tens of microseconds of both sides' CPU per step. A polling worker sees the actions at
# once and costs nothing when others need the core (it yields); past the spin it blocks as before, so a
# worker idle through a PPO update does not burn its core. The parent polls the same way only while a core
# is left over for it (fewer workers than cores): where the workers fill the cores, as in training, its
# polling took their time and was measured slower (experiments/bench_polling.py measures the workers').
SPIN_S = 0.005


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


# What VecStep.final holds in the steps without a truncation (most): one shared, read-only empty Batch.
_NO_ROWS = Batch(_readonly(np.zeros((0, OWNSHIP_DIM), np.float32)),
                 _readonly(np.zeros((0, 0, INTRUDER_DIM), np.float32)), _readonly(np.zeros((0, 0), bool)),
                 _readonly(np.zeros(0, np.int64)), _readonly(np.zeros(0, np.int64)), [])


# Over the pipe, arrays travel as raw bytes: pickling a handful of small numpy arrays costs more than the
# arrays themselves, twice per worker and step.
def _pack(tick, order=None) -> tuple:
    """A tick's callsigns and features (rows ``order``, default all) as (callsigns, K, bytes, bytes, bytes)."""
    callsigns, own, intr, mask = tick.callsigns, tick.ownship, tick.intruders, tick.mask
    if order is not None:
        callsigns, own, intr, mask = tuple(callsigns[i] for i in order), own[order], intr[order], mask[order]
    return (callsigns, intr.shape[1], np.ascontiguousarray(own, np.float32).tobytes(),
            np.ascontiguousarray(intr, np.float32).tobytes(), np.ascontiguousarray(mask, bool).tobytes())


def _unpack(pack) -> tuple:
    """(callsigns, ownship [n, OWNSHIP_DIM], intruders [n, K, INTRUDER_DIM], mask [n, K]) from ``_pack``;
    read-only views."""
    callsigns, k, own, intr, mask = pack
    n = len(callsigns)
    return (callsigns, np.frombuffer(own, np.float32).reshape(n, OWNSHIP_DIM),
            np.frombuffer(intr, np.float32).reshape(n, k, INTRUDER_DIM), np.frombuffer(mask, bool).reshape(n, k))


def _spin_until_readable(poller, spin_s: float) -> None:
    """Poll without blocking, yielding the core in between, until readable or spin_s is over."""
    deadline = time.perf_counter() + spin_s
    while not poller.poll(0) and time.perf_counter() < deadline:
        os.sched_yield()


class _Server:
    """One environment's side of the protocol: what a worker answers, and the in-process environment too."""

    def __init__(self, env, seed: int):
        self.env, self.seed, self.episode = env, seed, 0

    def handle(self, cmd: str, arg):
        env = self.env
        if cmd == "reset":
            env.reset(seed=arg)
            return self.episode, _pack(env.tick)
        if cmd != "step":
            raise ValueError(f"unknown command {cmd!r}")
        acting = env.tick.callsigns
        out = env.step_arrays(np.frombuffer(arg, np.int64))
        finished = final = None
        if out.truncate and out.truncated.any():
            row = {cs: k for k, cs in enumerate(out.tick.callsigns)}
            final = _pack(out.tick, [row[cs] for cs, t in zip(acting, out.truncated, strict=True) if t])
        if out.done:
            finished = dict(out.episode, env_seed=self.seed, episode=self.episode)
            self.episode += 1
            env.reset()
        flags = np.stack([out.terminated, out.truncated, out.nmac]).tobytes()
        return out.rewards.tobytes(), flags, finished, final, self.episode, _pack(env.tick)


def _worker(conn, config: EnvConfig, seed: int, workdir, spin_s: float = SPIN_S, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        die_with_parent(parent_pid)
    # Imported here: the parent needs no BlueSky, each child has its own.
    from marl_sa.envs.env import SeparationEnv

    try:
        server = _Server(SeparationEnv(config, seed=seed, workdir=workdir), seed)
        poller = select.poll()
        poller.register(conn.fileno(), select.POLLIN)
        while True:
            _spin_until_readable(poller, spin_s)  # then recv blocks; a parent that dies closes the pipe: EOFError
            cmd, arg = conn.recv()
            if cmd == "close":
                conn.send(("ok", None))
                return
            conn.send(("ok", server.handle(cmd, arg)))
    except (EOFError, KeyboardInterrupt):
        return
    except Exception:
        try:
            conn.send(("error", traceback.format_exc()))
        except Exception:
            pass


class VectorEnv:
    """``n_envs`` SeparationEnvs, one per worker process; ``reset()`` then ``step(actions)`` with one action per
    row.

    ``spin_s``: how long an idle worker (and, with fewer processes than cores, the waiting parent) polls before
    it blocks (0: block at once, for a machine where a polling process is unwelcome even when it yields).

    ``in_process``: environment 0 runs in this process instead of a worker, stepped while the workers step
    theirs: one process fewer, which pays where the workers would fill the cores (2 environments on 2 cores:
    more steps/s than 2 workers, with and without the policy in the loop: ``python -m marl_sa.bench env``,
    experiments/bench_polling.py, docs/performance.md). Its price: this process's BlueSky then belongs to the vector env
    until close() (no SeparationEnv may be made in it meanwhile, and none may have been made in it before),
    and environment 0 has no step timeout (a hang in it is a hang of this process). The batches are the
    same either way.

    A worker dies with this process, even one busy starting BlueSky (a parent-death signal), and with the
    thread that made the VectorEnv (Linux's rule for that signal): make it in the thread that keeps it."""

    def __init__(self, n_envs: int, seed: int, config: EnvConfig | None = None, workdir=None,
                 step_timeout_s: float = 300.0, spin_s: float = SPIN_S, in_process: bool = False):
        self._init_lockstep(n_envs, seed, config, step_timeout_s)
        self._local: _Server | None = None  # environment 0 when in_process
        self._pending = None  # the command sent to the in-process environment, run when its answer is taken
        remote = range(1 if in_process else 0, n_envs)
        processes = len(remote) + 1  # the workers and this one
        self._parent_spin_s = spin_s if processes <= len(os.sched_getaffinity(0)) else 0.0  # a core of its own
        ctx = mp.get_context("spawn")  # no fork of a parent with torch threads
        # Indexed by environment; None for the in-process one.
        self._conns, self._procs, self._pollers = [None] * n_envs, [None] * n_envs, [None] * n_envs
        for k in remote:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, self.config, self.seeds[k], workdir, spin_s, os.getpid()),
                               name=f"marl-sa-env-{k}", daemon=True)
            proc.start()
            child.close()
            self._conns[k], self._procs[k] = parent, proc
            # One poll object per pipe, made once: multiprocessing's own wait() builds a selector every call.
            self._pollers[k] = select.poll()
            self._pollers[k].register(parent.fileno(), select.POLLIN)  # POLLHUP and POLLERR come unasked
        if in_process:  # after the workers' start, so that the BlueSky starts overlap
            from marl_sa.envs.env import SeparationEnv

            try:
                env = SeparationEnv(self.config, seed=self.seeds[0], workdir=workdir,
                                    hold="the in-process environment of a VectorEnv")
            except BaseException:
                self.close()
                raise
            self._local = _Server(env, self.seeds[0])

    def _init_lockstep(self, n_envs: int, seed: int, config: EnvConfig | None, step_timeout_s: float) -> None:
        """The state that reset() and step() keep, whatever carries the commands to the environments: a
        subclass that replaces the transport (`_send`, `_recv`, `close`, `pids`) calls this instead of
        ``__init__`` (marl_sa.envs.ray.RayVectorEnv)."""
        if n_envs < 1:
            raise ValueError("n_envs must be at least 1")
        self.n_envs = n_envs
        self.config = config or EnvConfig()
        self.step_timeout_s = step_timeout_s
        seeds = np.random.SeedSequence(seed).generate_state(n_envs)  # one stream per environment
        self.seeds = [int(s) for s in seeds]
        self._closed = False
        self._failed: str | None = None  # after a WorkerError the workers are out of step: refuse to go on
        self._episode = np.zeros(n_envs, dtype=np.int64)
        self._rows: list[int] | None = None  # batch rows per environment; None until reset()

    # --- protocol: the transport, `_send` then `_recv` for each environment --------------------------
    def _recv(self, k: int, timeout_s: float):
        if self._procs[k] is None:
            return self._run_local()
        conn, proc, poller = self._conns[k], self._procs[k], self._pollers[k]
        deadline = time.monotonic() + timeout_s
        if self._parent_spin_s:
            _spin_until_readable(poller, self._parent_spin_s)
        while not poller.poll(POLL_S * 1000.0):
            if not proc.is_alive():
                raise WorkerError(f"environment worker {k} (pid {proc.pid}) {_how_it_ended(proc)}; its episode is lost")
            if time.monotonic() > deadline:
                raise WorkerError(f"environment worker {k} (pid {proc.pid}) did not answer in {timeout_s:.0f} s")
        try:
            status, payload = conn.recv()
        except (EOFError, OSError) as exc:  # OSError: a worker that died mid-message resets the pipe
            proc.join(1.0)  # its exit code, when it has one
            raise WorkerError(f"environment worker {k} (pid {proc.pid}) {_how_it_ended(proc)}; its episode is "
                              "lost") from exc
        if status != "ok":
            raise WorkerError(f"environment worker {k} failed:\n{payload}")
        return payload

    def _run_local(self):
        cmd, arg = self._pending
        self._pending = None
        try:
            return self._local.handle(cmd, arg)
        except Exception as exc:
            raise WorkerError(f"environment 0 (in this process) failed:\n{traceback.format_exc()}") from exc

    def _send(self, k: int, msg) -> None:
        if self._procs[k] is None:
            self._pending = msg  # run when its answer is taken: while the workers run theirs
            return
        try:
            self._conns[k].send(msg)
        except (BrokenPipeError, OSError) as exc:
            self._procs[k].join(1.0)
            raise WorkerError(f"environment worker {k} (pid {self._procs[k].pid}) "
                              f"{_how_it_ended(self._procs[k])}") from exc

    def _check_usable(self) -> None:
        if self._closed:
            raise WorkerError("the vector environment is closed")
        if self._failed is not None:
            raise WorkerError(f"the vector environment failed before; close() it and start a new one:\n"
                              f"{self._failed}")

    def reset(self, init_timeout_s: float = 120.0) -> Batch:
        """Start every environment's episode stream again from its seed (the first call waits for BlueSky's
        start in each worker); returns the first batch."""
        self._check_usable()
        try:
            return self._reset(init_timeout_s)
        except BaseException as exc:  # an interrupt too: some answers may be left unread
            self._failed = f"{type(exc).__name__}: {exc}"
            raise

    def _reset(self, init_timeout_s: float) -> Batch:
        for k in range(self.n_envs):
            self._send(k, ("reset", self.seeds[k]))
        packs = []
        for k in range(self.n_envs):
            episode, pack = self._recv(k, init_timeout_s)
            self._episode[k] = episode
            packs.append(_unpack(pack))
        return self._batch(packs)

    def step(self, actions: np.ndarray) -> VecStep:
        """One simulated second of every environment; ``actions`` [B] (0, 1, 2) for the last batch's rows."""
        self._check_usable()
        if self._rows is None:
            raise RuntimeError("step() before reset(): call reset() first")
        actions = np.asarray(actions)
        if actions.shape != (sum(self._rows),):
            raise ValueError(f"expected {sum(self._rows)} actions (one per batch row), got {actions.shape}")
        if actions.size and (actions.min() < 0 or actions.max() > 2):
            raise ValueError("actions must be 0 (decrease), 1 (hold) or 2 (increase)")
        try:
            return self._step(actions.astype(np.int64, copy=False))
        except BaseException as exc:  # an interrupt too (in env 0, where this process spends its step): the
            self._failed = f"{type(exc).__name__}: {exc}"  # workers' answers are left unread, out of step
            raise

    def _step(self, actions: np.ndarray) -> VecStep:
        start = 0
        for k, rows in enumerate(self._rows):
            self._send(k, ("step", actions[start:start + rows].tobytes()))
            start += rows
        rewards, flags, packs, episodes = [], [], [], []
        finals, final_envs, final_episodes = [], [], []
        for k in range(self.n_envs):
            r, f, finished, final, episode, pack = self._recv(k, self.step_timeout_s)
            rewards.append(r)
            flags.append(np.frombuffer(f, bool).reshape(3, -1))  # terminated, truncated, nmac
            packs.append(_unpack(pack))
            if final is not None:
                finals.append(_unpack(final))
                final_envs.append(k)
                final_episodes.append(self._episode[k])  # the episode those rows belonged to
            if finished is not None:
                episodes.append(dict(finished, env=k))
            self._episode[k] = episode
        self._rows = [len(p[0]) for p in packs]
        final_batch = (_assemble(finals, final_envs, np.array(final_episodes, np.int64)) if finals
                       else _NO_ROWS)
        flags = np.concatenate(flags, axis=1)
        return VecStep(np.frombuffer(b"".join(rewards), np.float64).copy(), flags[0], flags[1],
                       _assemble(packs, range(self.n_envs), self._episode), episodes, final_batch, flags[2])

    def _batch(self, packs) -> Batch:
        self._rows = [len(p[0]) for p in packs]
        return _assemble(packs, range(self.n_envs), self._episode)

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop every worker; none is left behind, even one that hangs."""
        if self._closed:
            return
        self._closed = True
        if self._local is not None:
            self._local.env.close()  # gives this process's BlueSky back
        procs = [(k, conn, proc) for k, (conn, proc) in enumerate(zip(self._conns, self._procs, strict=True))
                 if proc is not None]
        for k, conn, proc in procs:
            if proc.is_alive():
                try:
                    # An answer left unread (after a failure elsewhere) could fill the pipe and keep its worker
                    # in send(), deaf to "close": read it first.
                    while self._pollers[k].poll(0):
                        conn.recv()
                    conn.send(("close", None))
                except (BrokenPipeError, EOFError, OSError):
                    pass
        deadline = time.monotonic() + timeout_s
        for _, _, proc in procs:
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)
        for _, conn, _ in procs:
            conn.close()

    @property
    def pids(self) -> list[int]:
        """The workers' process ids, in environment order (with ``in_process``: of environments 1, 2, ...)."""
        return [p.pid for p in self._procs if p is not None]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close(timeout_s=2.0)
        except Exception:
            pass


def _how_it_ended(proc) -> str:
    """A worker's end in words, from its exit code (negative: the signal that killed it)."""
    code = proc.exitcode
    if code is None:
        return "closed its pipe"
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def _assemble(packs, envs, episodes: np.ndarray) -> Batch:
    """Stack per-environment packs into one Batch, intruders padded to the largest count among them.

    ``envs`` and ``episodes`` give each pack's environment and episode number."""
    rows = [len(p[0]) for p in packs]
    k_max = max((p[2].shape[1] for p in packs), default=0)
    callsigns = [cs for p in packs for cs in p[0]]
    ownship = np.concatenate([p[1] for p in packs]) if packs else np.zeros((0, OWNSHIP_DIM), np.float32)
    if all(p[2].shape[1] == k_max for p in packs):  # no padding to add (one env, or equal counts)
        intruders = (np.concatenate([p[2] for p in packs]) if packs
                     else np.zeros((0, 0, INTRUDER_DIM), np.float32))
        mask = np.concatenate([p[3] for p in packs]) if packs else np.zeros((0, 0), bool)
    else:
        intruders = np.zeros((len(callsigns), k_max, INTRUDER_DIM), np.float32)
        mask = np.zeros((len(callsigns), k_max), bool)
        row = 0
        for _, _, intr, m in packs:
            n, k = m.shape
            intruders[row:row + n, :k] = intr
            mask[row:row + n, :k] = m
            row += n
    env_index = np.repeat(np.asarray(list(envs), np.int64), rows)
    episode = np.repeat(np.asarray(episodes, np.int64), rows)
    return Batch(ownship, intruders, mask, env_index, episode, callsigns)
