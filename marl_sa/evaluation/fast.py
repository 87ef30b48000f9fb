"""``python -m marl_sa.evaluate --backend fast``: the files of `marl_sa.scenarios` flown by `marl_sa.envs.fastsim`.

The fast backend flies every plan of `marl_sa.core.airspace` as BlueSky does (tests/test_fastsim.py holds it to
BlueSky side by side), here in its ``plugin_replay`` mode: as the MARLSA plugin sees a .scn file replayed
(its local view for the features, every flight created at its time stamp), so an episode here is the episode
the BlueSky path replays, at a fraction of the cost: many episodes at once in one process, the policy's forward pass
batched across all of their aircraft. Only the simulator differs, so every run checks itself: a random
sample of its episodes (`crosscheck_sample`) is replayed through the BlueSky path and must agree on every
episode's NMACs, LoS seconds, adherence and removals by cause (`crosscheck_mismatches`).

What it cannot fly it refuses, never approximates: files not written by ``marl_sa.scenarios`` (their plan is
unknown), the ``mvp`` baseline (BlueSky's own resolution), and any plan fastsim refuses.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from marl_sa.core import airspace

# The per-episode numbers both backends must agree on, exactly as episodes.csv writes them.
CROSSCHECK_COLUMNS = ("aircraft", "nmacs", "los_time_s", "speed_adherence", "sim_time_s", "removed_destination",
                      "removed_eta", "removed_nmac", "removed_stopped_in_los")
CROSSCHECK_SHARE = 0.02
CROSSCHECK_MIN = 3
ENVS_AT_ONCE = 64  # episodes flown side by side: enough rows for a batched forward pass, little memory


class FastBackendError(ValueError):
    """Something the fast backend will not fly; the message says what and what to do instead."""


def plan_of(scenario) -> airspace.EpisodePlan:
    """The plan a scenario file was written from; refused for a file whose plan is not known exactly."""
    if scenario.nominal_density is None or scenario.case not in airspace.CASES:
        raise FastBackendError(f"{scenario.name}: the fast backend flies the files of python -m marl_sa.scenarios "
                               "(their plan is known); run this one with --backend bluesky")
    return airspace.plan_episode(scenario.case, scenario.seed, scenario.index)


def fly(model, plans: Sequence[airspace.EpisodePlan], *, case: str, stop_in_los: bool,
        limit_s: Callable[[airspace.EpisodePlan], float], sample_seeds: Sequence[int] | None = None,
        envs_at_once: int = ENVS_AT_ONCE, progress: Callable[[int, dict], None] | None = None,
        device: str = "cpu") -> list[dict]:
    """The metrics row of each plan's episode, in plan order. ``model`` None: no advisories (policy none).

    ``limit_s(plan)``: the episode's time limit, as the BlueSky path sets it. Actions are the policy's most
    likely ones, or, with ``sample_seeds`` (one per plan), drawn from it by one generator per episode seeded
    by its entry (`draw_actions`): an episode's draws do not depend on which episodes fly beside it, so the
    rows are the same for any ``envs_at_once`` and any number of workers. ``progress(queue_index, row)`` is
    called as each episode ends. ``device`` (one of ``policy.DEVICES``) is where the batched forward pass
    runs; ``model`` is moved there. Raises ValueError for "cuda" where torch sees no GPU."""
    from marl_sa.core.episode import EpisodeRules
    from marl_sa.envs.fastsim import NO_ADVISORY, FastVectorEnv
    from marl_sa.envs.types import EnvConfig
    from marl_sa.rl.policy import advising_threads, policy_actions, policy_probabilities, resolve_device, torch_threads

    if sample_seeds is not None and len(sample_seeds) != len(plans):
        raise ValueError(f"sample_seeds: one per plan ({len(plans)}), got {len(sample_seeds)}")
    target = resolve_device(device)
    if model is not None:
        model.to(target)
    config = EnvConfig(case=case, rules=EpisodeRules(remove_stopped_in_los=stop_in_los))
    env = FastVectorEnv(max(1, min(envs_at_once, len(plans))), 0, config, plans=list(plans), limit_s=limit_s,
                        plugin_replay=True)
    generators: dict[int, np.random.Generator] = {}
    rows: dict[int, dict] = {}
    t0 = time.perf_counter()
    threads = torch_threads(advising_threads()) if target.type == "cpu" else contextlib.nullcontext()
    with threads:
        batch = env.reset()
        while not env.queue_done:
            if model is None:
                actions = np.full(len(batch.callsigns), NO_ADVISORY, dtype=np.int64)
            elif sample_seeds is None:
                actions = policy_actions(model, batch.ownship, batch.intruders, batch.mask)
            else:
                probs = policy_probabilities(model, batch.ownship, batch.intruders, batch.mask)
                actions = draw_actions(probs, env.queue_indices[batch.env_index], sample_seeds, generators)
            out = env.step(actions)
            for ep in out.episodes:
                rows[ep["queue_index"]] = ep
                generators.pop(ep["queue_index"], None)
                if progress is not None:
                    progress(ep["queue_index"], ep)
            batch = out.batch
    env.close()
    wall_s = (time.perf_counter() - t0) / max(1, len(plans))
    for r in rows.values():
        r["wall_s"] = wall_s  # the run's wall time per episode: they are flown together
    return [rows[k] for k in range(len(plans))]


def draw_actions(probs: np.ndarray, episode_of_row: np.ndarray, seeds: Sequence[int],
                 generators: dict[int, np.random.Generator]) -> np.ndarray:
    """One action per row (int64 [B]) drawn from ``probs`` [B, A] by inverse CDF: each row's uniform comes
    from the generator of its episode (``episode_of_row``, indices into ``seeds``), created from its seed on
    first use and kept in ``generators``; an episode's rows take their uniforms in batch order."""
    actions = np.zeros(len(probs), dtype=np.int64)
    if not len(probs):
        return actions
    order = np.argsort(episode_of_row, kind="stable")
    episodes, starts = np.unique(episode_of_row[order], return_index=True)
    uniforms = np.empty(len(probs))
    for q, lo, hi in zip(episodes.tolist(), starts.tolist(), [*starts[1:].tolist(), len(order)], strict=True):
        g = generators.get(q)
        if g is None:
            g = generators[q] = np.random.default_rng(int(seeds[q]))
        uniforms[order[lo:hi]] = g.random(hi - lo)
    actions[:] = (uniforms[:, None] >= np.cumsum(probs, axis=1)[:, :-1]).sum(axis=1)
    return actions


@dataclass(frozen=True)
class Flight:
    """One batch of the fast backend's work: ``plans`` flown with one policy (``policy``, a checkpoint as
    `checkpoint.load_policy` takes it; None: no advisories), as `fly` flies them."""
    policy: str | None
    plans: tuple[airspace.EpisodePlan, ...]
    case: str
    stop_in_los: bool
    limits_s: tuple[float, ...]  # each plan's time limit
    sample_seeds: tuple[int, ...] | None = None


def fly_parallel(flights: Sequence[Flight], n_workers: int, on_row: Callable[[int, int, dict], None],
                 on_lost: Callable[[int, int, str], None], envs_at_once: int = ENVS_AT_ONCE,
                 poll_s: float = 1.0) -> None:
    """The flights' episodes on ``n_workers`` worker processes, each flying every n-th plan of each flight
    (at `policy.advising_threads`, one torch thread by default: the processes are the parallelism).
    ``on_row(flight, k, metrics)`` is called in this process as each episode ends, plan k of flight
    ``flight``; ``on_lost(flight, k, why)`` for each episode of a worker that died or failed before finishing
    it, while the other workers go on. A worker dies with this process (`procs.die_with_parent`). Rows equal
    `fly`'s for the same plans, greedy or sampled."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")  # never fork a process that holds torch's threads
    workers: dict = {}  # connection -> (process, its pending (flight, k), worker number)
    try:
        for w in range(max(1, n_workers)):
            share = [(f, list(range(w, len(flight.plans), n_workers))) for f, flight in enumerate(flights)]
            share = [(f, ks) for f, ks in share if ks]
            if not share:
                continue
            receive, send = ctx.Pipe(duplex=False)
            process = ctx.Process(target=_fly_worker, args=(send, os.getpid(), flights, share, envs_at_once),
                                  name=f"marl-sa-fast-{w}", daemon=True)
            process.start()
            send.close()
            workers[receive] = (process, {(f, k) for f, ks in share for k in ks}, w)
        while workers:
            for conn in wait(list(workers), timeout=poll_s):
                process, pending, w = workers[conn]
                try:
                    message = conn.recv()
                except (EOFError, OSError):
                    message = ("died", None)
                if message[0] == "row":
                    _, f, k, metrics = message
                    pending.discard((f, k))
                    on_row(f, k, metrics)
                    continue
                del workers[conn]
                process.join(5.0)
                if message[0] == "error":
                    why = f"fast worker {w} (pid {process.pid}) failed: {message[1]}"
                else:
                    why = f"fast worker {w} (pid {process.pid}) {_death(process.exitcode)}"
                for f, k in sorted(pending):
                    on_lost(f, k, why)
    finally:
        for process, _, _ in workers.values():
            if process.is_alive():
                process.kill()
            process.join(5.0)


def limits_of(plans: Sequence[airspace.EpisodePlan], limits_s: Sequence[float]
              ) -> Callable[[airspace.EpisodePlan], float]:
    """`fly`'s ``limit_s``: each plan's time limit, ``limits_s[k]`` for ``plans[k]``, looked up by the plan's
    (case, seed, index)."""
    by_key = {(p.case, p.seed, p.index): limit for p, limit in zip(plans, limits_s, strict=True)}
    return lambda plan: by_key[(plan.case, plan.seed, plan.index)]


def _death(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            return f"was killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"was killed by signal {-exitcode}"
    return f"exited with code {exitcode} before its episodes were done"


def _fly_worker(conn, parent_pid: int, flights: Sequence[Flight], share: list[tuple[int, list[int]]],
                envs_at_once: int) -> None:
    """A `fly_parallel` worker: its share of each flight flown with `fly`, a ("row", flight, k, metrics)
    message per episode, then ("done",); ("error", text) if something raised."""
    from marl_sa.procs import die_with_parent

    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us
    try:
        from marl_sa.rl.checkpoint import load_policy

        for f, ks in share:
            flight = flights[f]
            model = None if flight.policy is None else load_policy(flight.policy)[0].eval()
            plans = [flight.plans[k] for k in ks]
            fly(model, plans, case=flight.case, stop_in_los=flight.stop_in_los,
                limit_s=limits_of(plans, [flight.limits_s[k] for k in ks]), envs_at_once=envs_at_once,
                sample_seeds=None if flight.sample_seeds is None else [flight.sample_seeds[k] for k in ks],
                progress=lambda q, row, f=f, ks=ks: conn.send(("row", f, ks[q], row)))
        conn.send(("done",))
    except Exception as exc:  # noqa: BLE001 - reported to the parent, whose rows say it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def crosscheck_sample(n_episodes: int, k: int | None, rng: np.random.Generator) -> list[int]:
    """Indices of the episodes to replay in BlueSky: ``k`` of them, else CROSSCHECK_SHARE (at least
    CROSSCHECK_MIN), drawn without replacement."""
    want = k if k is not None else max(CROSSCHECK_MIN, math.ceil(CROSSCHECK_SHARE * n_episodes))
    want = min(max(want, 0), n_episodes)
    return sorted(rng.choice(n_episodes, size=want, replace=False).tolist()) if want else []


def _same(a: str, b: str) -> bool:
    """Equal as episodes.csv numbers: exactly, or both empty (no aircraft-seconds)."""
    if a == b:
        return True
    try:
        x, y = float(a), float(b)
    except ValueError:
        return False
    return x == y or (math.isnan(x) and math.isnan(y))


def crosscheck_mismatches(fast_rows: Sequence[dict], bluesky_rows: Sequence[dict]) -> list[str]:
    """One line per disagreement between a fast row and the BlueSky row of the same (policy, scenario)."""
    by_key = {(r["policy"], r["weights_seed"], r["scenario"]): r for r in bluesky_rows}
    out = []
    for f in fast_rows:
        key = (f["policy"], f["weights_seed"], f["scenario"])
        b = by_key.get(key)
        if b is None or b["status"] != "ok":
            out.append(f"{f['policy']} {f['scenario']}: the BlueSky replay did not finish ok "
                       f"({b['status'] if b else 'no row'})")
            continue
        diffs = [f"{c} fast {f[c]} vs BlueSky {b[c]}" for c in CROSSCHECK_COLUMNS if not _same(f[c], b[c])]
        if diffs:
            out.append(f"{f['policy']} {f['scenario']}: " + "; ".join(diffs))
    return out
