"""The fast evaluation's own parts: per-episode action draws and the worker processes of `fly_parallel`."""

import multiprocessing
import os
import signal
from pathlib import Path

import numpy as np

from marl_sa.core import airspace
from marl_sa.evaluation.fast import Flight, draw_actions, fly, fly_parallel
from marl_sa.rl.checkpoint import load_policy

REPO = Path(__file__).resolve().parents[1]
POLICY = str(REPO / "checkpoints" / "transformer-1" / "policy")


def test_an_episodes_draws_do_not_depend_on_the_episodes_beside_it():
    rng = np.random.default_rng(0)
    probs = rng.dirichlet(np.ones(3), size=12)
    seeds = [11, 22, 33]
    alone = {q: draw_actions(probs[q * 4:(q + 1) * 4], np.full(4, q), seeds, {}) for q in range(3)}
    # The same rows in one batch, episodes interleaved: each episode takes its own uniforms in its row order.
    order = np.array([0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11])
    together = draw_actions(probs[order], order // 4, seeds, {})
    for q in range(3):
        assert together[order // 4 == q].tolist() == alone[q].tolist()
    # A generator lives on between calls: the second second's draws follow the first's.
    generators: dict = {}
    first, second = (draw_actions(probs[:4], np.zeros(4, int), seeds, generators) for _ in range(2))
    u = np.random.default_rng(11).random(8)
    cdf = np.cumsum(probs[:4], axis=1)[:, :-1]
    assert first.tolist() == (u[:4, None] >= cdf).sum(1).tolist()
    assert second.tolist() == (u[4:, None] >= cdf).sum(1).tolist()


def test_drawn_actions_follow_the_probabilities():
    probs = np.tile([[0.2, 0.5, 0.3]], (60_000, 1))
    actions = draw_actions(probs, np.arange(60_000) % 7, list(range(7)), {})
    assert np.allclose(np.bincount(actions, minlength=3) / 60_000, [0.2, 0.5, 0.3], atol=0.01)
    assert draw_actions(np.zeros((0, 3)), np.zeros(0, int), [], {}).shape == (0,)


def _flight(plans, limits_s, policy=POLICY, sample_seeds=None):
    return Flight(policy, tuple(plans), plans[0].case, False, tuple(limits_s), sample_seeds)


def _parallel(flights, n_workers, on_row=None):
    rows, lost = {}, {}

    def row(f, k, metrics):
        rows[f, k] = metrics
        if on_row:
            on_row(f, k)

    fly_parallel(flights, n_workers, row, lambda f, k, why: lost.setdefault((f, k), why))
    return rows, lost


def _metrics(row: dict) -> dict:
    # env_seed is the slot's episode seed, which the plugin's replay does not use; episodes.csv leaves it out.
    return {k: v for k, v in row.items() if k not in ("wall_s", "queue_index", "env", "episode", "env_seed")}


def test_workers_fly_the_rows_that_one_process_flies_greedy_and_sampled():
    plans = [airspace.plan_episode("b", 5, i) for i in range(2)]
    model = load_policy(POLICY)[0].eval()
    seeds = (7, 8)
    flights = [_flight(plans, [400.0] * 2), _flight(plans, [400.0] * 2, sample_seeds=seeds),
               _flight(plans[:1], [400.0], policy=None)]
    rows, lost = _parallel(flights, 2)
    assert not lost and len(rows) == 5
    greedy = fly(model, plans, case="b", stop_in_los=False, limit_s=lambda p: 400.0)
    sampled = fly(model, plans, case="b", stop_in_los=False, limit_s=lambda p: 400.0, sample_seeds=seeds)
    assert [_metrics(rows[0, k]) for k in range(2)] == [_metrics(r) for r in greedy]
    assert [_metrics(rows[1, k]) for k in range(2)] == [_metrics(r) for r in sampled]
    assert [_metrics(rows[0, k]) for k in range(2)] != [_metrics(rows[1, k]) for k in range(2)]
    assert rows[2, 0]["aircraft"] > 0


def test_a_killed_worker_loses_only_its_own_episodes_and_a_bad_policy_says_why():
    plans = [airspace.plan_episode("b", 5, i) for i in range(2)]
    # Worker 0 flies plan 0 for 60 s, worker 1 plan 1 for 3 h: worker 1 is killed when worker 0's row comes.
    flights = [_flight(plans, [60.0, 3 * 3600.0], policy=None)]

    def kill_worker_1(f, k):
        for child in multiprocessing.active_children():
            if child.name == "marl-sa-fast-1":
                os.kill(child.pid, signal.SIGKILL)

    rows, lost = _parallel(flights, 2, on_row=kill_worker_1)
    assert list(rows) == [(0, 0)] and list(lost) == [(0, 1)]
    assert "fast worker 1" in lost[0, 1] and "killed by SIGKILL" in lost[0, 1]
    assert not [c for c in multiprocessing.active_children() if c.name.startswith("marl-sa-fast")]

    rows, lost = _parallel([_flight(plans, [60.0] * 2, policy=str(REPO / "no-such-checkpoint"))], 2)
    assert not rows and sorted(lost) == [(0, 0), (0, 1)]
    assert all("failed:" in why and "no-such-checkpoint" in why for why in lost.values()), lost


def test_flying_in_this_process_acts_on_one_torch_thread_and_gives_the_count_back(monkeypatch):
    # On a loaded machine two torch threads wait for each other at every op, and an in-process flight (one
    # worker, verify) ran many times slower than on one thread; the caller's thread count comes back after.
    import torch

    from marl_sa.rl import policy as P

    seen = []
    real = P.policy_actions

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(P, "policy_actions", spy)
    monkeypatch.delenv("MARL_SA_TORCH_THREADS", raising=False)
    model = load_policy(POLICY)[0].eval()
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        fly(model, [airspace.plan_episode("b", 5, 0)], case="b", stop_in_los=False, limit_s=lambda p: 60.0)
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
