"""E environments, one worker process each (BlueSky is a process-wide singleton), stepped in lockstep.

The parent sees one batch for the policy per step: every agent of every environment as one row of padded
tensors (ownship ``[B, 2]``, intruders ``[B, K, 7]``, mask ``[B, K]``), with the environment, episode and
callsign of each row. A finished environment is reset at once inside its worker, so every step is one
simulated second of every environment. Worker seeds derive from one seed in the parent.

Rows that acted get ``rewards``, ``terminated`` and ``truncated`` in the order of the batch they acted on.
A terminated row needs no next value; a truncated one (the episode's time limit) does, and since its
environment has already moved on to a new episode, its last observation comes back in ``VecStep.final``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import select
import time
import traceback
from typing import NamedTuple

import numpy as np

from marl_sa.env import INTRUDER_DIM, OWNSHIP_DIM, EnvConfig

POLL_S = 0.25  # how often the parent checks that a silent worker is still alive
# Before blocking on its pipe, a worker polls it without blocking, yielding its core between polls, for up
# to this long. A worker that blocks is put to sleep and the parent's write must wake it: on a virtual
# machine that costs tens of microseconds of both sides' CPU per step. A polling worker sees the actions at
# once and costs nothing when others need the core (it yields); past the spin it blocks as before, so a
# worker idle through a PPO update does not burn its core. The parent polls the same way only while a core
# is left over for it (fewer workers than cores): where the workers fill the cores, as in training, its
# polling took their time and was measured slower (experiments/bench_polling.py measures the workers').
SPIN_S = 0.005


class WorkerError(RuntimeError):
    """A worker died or failed; the message names it and says why."""


class Batch(NamedTuple):
    ownship: np.ndarray  # [B, 2] float32
    intruders: np.ndarray  # [B, K, 7] float32
    mask: np.ndarray  # [B, K] bool, True = real intruder
    env_index: np.ndarray  # [B] int64
    episode: np.ndarray  # [B] int64, episode counter of that environment
    callsigns: list[str]  # [B]

    @property
    def n_intruders(self) -> np.ndarray:
        return self.mask.sum(axis=1)


class VecStep(NamedTuple):
    rewards: np.ndarray  # [B_prev], for the rows of the batch that acted
    terminated: np.ndarray  # [B_prev] bool
    truncated: np.ndarray  # [B_prev] bool
    batch: Batch  # the rows that act next
    episodes: list[dict]  # metrics of the episodes that ended in this step (with "env" and "episode")
    # The last observation of every truncated row, to bootstrap from: one row per True in ``truncated``,
    # in the same order, with the env, episode and callsign it had in the previous batch (VectorEnv always
    # gives a Batch, with no rows in most steps).
    final: Batch | None = None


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
    """(callsigns, ownship [n, 2], intruders [n, K, 7], mask [n, K]) from ``_pack``; read-only views."""
    callsigns, k, own, intr, mask = pack
    n = len(callsigns)
    return (callsigns, np.frombuffer(own, np.float32).reshape(n, OWNSHIP_DIM),
            np.frombuffer(intr, np.float32).reshape(n, k, INTRUDER_DIM), np.frombuffer(mask, bool).reshape(n, k))


def _spin_until_readable(poller, spin_s: float) -> None:
    """Poll without blocking, yielding the core in between, until readable or spin_s is over."""
    deadline = time.perf_counter() + spin_s
    while not poller.poll(0) and time.perf_counter() < deadline:
        os.sched_yield()


def _worker(conn, config: EnvConfig, seed: int, workdir, spin_s: float = SPIN_S) -> None:
    # Imported here: the parent needs no BlueSky, each child has its own.
    from marl_sa.env import SeparationEnv

    try:
        env = SeparationEnv(config, seed=seed, workdir=workdir)
        poller = select.poll()
        poller.register(conn.fileno(), select.POLLIN)
        episode = 0
        while True:
            _spin_until_readable(poller, spin_s)  # then recv blocks; a parent that dies closes the pipe: EOFError
            cmd, arg = conn.recv()
            if cmd == "reset":
                env.reset(seed=arg)
                conn.send(("ok", (episode, _pack(env.tick))))
            elif cmd == "step":
                acting = env.tick.callsigns
                out = env.step_arrays(np.frombuffer(arg, np.int64))
                finished = final = None
                if out.truncate and out.truncated.any():
                    row = {cs: k for k, cs in enumerate(out.tick.callsigns)}
                    final = _pack(out.tick, [row[cs] for cs, t in zip(acting, out.truncated, strict=True) if t])
                if out.done:
                    finished = dict(out.episode, env_seed=seed, episode=episode)
                    episode += 1
                    env.reset()
                flags = np.stack([out.terminated, out.truncated]).tobytes()
                conn.send(("ok", (out.rewards.tobytes(), flags, finished, final, episode, _pack(env.tick))))
            elif cmd == "close":
                conn.send(("ok", None))
                return
            else:
                conn.send(("error", f"unknown command {cmd!r}"))
    except (EOFError, KeyboardInterrupt):
        return
    except Exception:
        try:
            conn.send(("error", traceback.format_exc()))
        except Exception:
            pass


class VectorEnv:
    """``n_envs`` SeparationEnv workers; ``reset()`` then ``step(actions)`` with one action per row.

    ``spin_s``: how long an idle worker (and, with fewer workers than cores, the waiting parent) polls before it
    blocks (0: block at once, for a machine where a polling process is unwelcome even when it yields)."""

    def __init__(self, n_envs: int, seed: int, config: EnvConfig | None = None, workdir=None,
                 step_timeout_s: float = 300.0, spin_s: float = SPIN_S):
        if n_envs < 1:
            raise ValueError("n_envs must be at least 1")
        self.n_envs = n_envs
        self.config = config or EnvConfig()
        self.step_timeout_s = step_timeout_s
        self._parent_spin_s = spin_s if n_envs < len(os.sched_getaffinity(0)) else 0.0  # a core to spare
        seeds = np.random.SeedSequence(seed).generate_state(n_envs)  # one stream per worker
        self.seeds = [int(s) for s in seeds]
        ctx = mp.get_context("spawn")  # no fork of a parent with torch threads
        self._conns, self._procs = [], []
        for k in range(n_envs):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, self.config, self.seeds[k], workdir, spin_s),
                               name=f"marl-sa-env-{k}", daemon=True)
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)
        # One poll object per pipe, made once: multiprocessing's own wait() builds a selector every call.
        self._pollers = []
        for conn in self._conns:
            poller = select.poll()
            poller.register(conn.fileno(), select.POLLIN)  # POLLHUP and POLLERR come unasked
            self._pollers.append(poller)
        self._episode = np.zeros(n_envs, dtype=np.int64)
        self._rows: list[int] | None = None  # batch rows per environment; None until reset()
        self._closed = False
        self._failed: str | None = None  # after a WorkerError the workers are out of step: refuse to go on

    # --- protocol -----------------------------------------------------------------------------------
    def _recv(self, k: int, timeout_s: float):
        conn, proc, poller = self._conns[k], self._procs[k], self._pollers[k]
        deadline = time.monotonic() + timeout_s
        if self._parent_spin_s:
            _spin_until_readable(poller, self._parent_spin_s)
        while not poller.poll(POLL_S * 1000.0):
            if not proc.is_alive():
                raise WorkerError(f"environment worker {k} (pid {proc.pid}) died with exit code "
                                  f"{proc.exitcode}; its episode is lost, close() and start again")
            if time.monotonic() > deadline:
                raise WorkerError(f"environment worker {k} (pid {proc.pid}) did not answer in {timeout_s:.0f} s")
        try:
            status, payload = conn.recv()
        except (EOFError, OSError) as exc:  # OSError: a worker that died mid-message resets the pipe
            proc.join(1.0)  # its exit code, when it has one
            raise WorkerError(f"environment worker {k} (pid {proc.pid}) closed its pipe (exit code "
                              f"{proc.exitcode})") from exc
        if status != "ok":
            raise WorkerError(f"environment worker {k} failed:\n{payload}")
        return payload

    def _send(self, k: int, msg) -> None:
        try:
            self._conns[k].send(msg)
        except (BrokenPipeError, OSError) as exc:
            raise WorkerError(f"environment worker {k} (pid {self._procs[k].pid}) is gone (exit code "
                              f"{self._procs[k].exitcode})") from exc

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
        except WorkerError as exc:
            self._failed = str(exc)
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
        except WorkerError as exc:
            self._failed = str(exc)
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
            flags.append(np.frombuffer(f, bool).reshape(2, -1))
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
                       _assemble(packs, range(self.n_envs), self._episode), episodes, final_batch)

    def _batch(self, packs) -> Batch:
        self._rows = [len(p[0]) for p in packs]
        return _assemble(packs, range(self.n_envs), self._episode)

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop every worker; none is left behind, even one that hangs."""
        if self._closed:
            return
        self._closed = True
        for k, conn in enumerate(self._conns):
            if self._procs[k].is_alive():
                try:
                    conn.send(("close", None))
                except (BrokenPipeError, OSError):
                    pass
        deadline = time.monotonic() + timeout_s
        for proc in self._procs:
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)
        for conn in self._conns:
            conn.close()

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self._procs]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close(timeout_s=2.0)
        except Exception:
            pass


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
