"""VectorEnv: its batch against single environments row for row, auto-reset and truncation rows, and what
happens when a worker dies, hangs or fails: a clear WorkerError in time, and no process left behind.

The workers are processes of their own, so VectorEnv runs in the pytest process; the single environments
it is compared with run in a subprocess (BlueSky is a process-wide singleton). Workdirs live in tmp_path.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from marl_sa.core.obs_spec import INTRUDER_DIM
from marl_sa.envs.types import EnvConfig, WorkerError
from marl_sa.envs.vector import VectorEnv
from tests.test_env import REPO, collect, start_script

N_STEPS = 240
MAX_EPISODE_S = 150.0  # short episodes: every environment truncates and resets within N_STEPS


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """One BlueSky workdir for this module's workers: its navdata cache is built once, and workers that
    find it built start side by side."""
    return tmp_path_factory.mktemp("bluesky_vec")


def rule_actions(callsigns, t: int) -> np.ndarray:
    """Actions that both sides can compute from (callsign, step) alone: the two runs need no exchange."""
    return np.array([(int(cs[2:]) + t) % 3 for cs in callsigns], dtype=np.int64)


def run_vector(vec: VectorEnv):
    """Step ``vec`` N_STEPS with the rule actions; return every batch and step result."""
    batches = [vec.reset()]
    steps = []
    for t in range(N_STEPS):
        out = vec.step(rule_actions(batches[-1].callsigns, t))
        steps.append(out)
        batches.append(out.batch)
    return batches, steps


def rows_of(batch, k):
    return np.flatnonzero(batch.env_index == k)


def compare_rows(v_own, v_intr, v_mask, s_own, s_intr, s_mask):
    k_v = v_intr.shape[1]
    assert np.array_equal(v_own, s_own)
    assert k_v <= s_intr.shape[1]
    assert np.array_equal(v_intr, s_intr[:, :k_v])
    assert np.array_equal(v_mask, s_mask[:, :k_v].astype(bool))
    assert not s_mask[:, k_v:].any() and not s_intr[:, k_v:].any(), "the batch dropped a real intruder"


def process_table() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, state letter) of every process, from /proc."""
    table = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue  # it exited while we looked
        fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
        table[int(entry)] = (int(fields[1]), fields[0])
    return table


def descendants(pids) -> set[int]:
    table = process_table()
    found, frontier = set(), set(pids)
    while frontier:
        frontier = {p for p, (ppid, _) in table.items() if ppid in frontier} - found
        found |= frontier
    return found


def assert_gone(pids, zombies_ok: bool = False):
    """Each pid has exited and been reaped (no zombie), within a few seconds. ``zombies_ok`` for processes
    that are not ours to reap (their parent died, and reaping them is the init process's job)."""
    deadline = time.monotonic() + 5.0
    left = set(pids)
    while left and time.monotonic() < deadline:
        table = process_table()
        left = {p for p in left if p in table and not (zombies_ok and table[p][1] == "Z")}
        time.sleep(0.05)
    table = process_table()
    assert not left, f"left behind: {[(p, table.get(p)) for p in left]}"


def new_children(before: set[int]) -> set[int]:
    """Children of this process that were not there before, less multiprocessing's resource tracker
    (one per parent process, shared by every spawn-context process it starts, exits with the parent)."""
    me = os.getpid()
    kids = {p for p, (ppid, _) in process_table().items() if ppid == me} - before
    return {p for p in kids if b"resource_tracker" not in Path(f"/proc/{p}/cmdline").read_bytes()}


def my_children() -> set[int]:
    me = os.getpid()
    return {p for p, (ppid, _) in process_table().items() if ppid == me}


@pytest.mark.bluesky
def test_batch_matches_single_envs_row_for_row(tmp_path, workdir):
    config = EnvConfig(max_episode_s=MAX_EPISODE_S)
    before = my_children()
    vec = VectorEnv(2, seed=2024, config=config, workdir=workdir)
    # The single environments replay the same seeds in a subprocess, at the same time.
    single = start_script("vector_single", dict(seeds=vec.seeds, n_steps=N_STEPS, max_episode_s=MAX_EPISODE_S,
                                              workdir=str(tmp_path / "single"), out=str(tmp_path / "single.npz")))
    try:
        assert vec.seeds == [int(s) for s in np.random.SeedSequence(2024).generate_state(2)]
        workers = vec.pids
        batches, steps = run_vector(vec)
        inside = descendants(workers)
    finally:
        vec.close()
    collect(single)
    ref = np.load(tmp_path / "single.npz")

    n_finals = 0
    for t, batch in enumerate(batches):
        assert batch.intruders.shape[1:] == (batch.mask.shape[1], INTRUDER_DIM) and batch.intruders.dtype == np.float32
        assert not batch.intruders[~batch.mask].any(), "padding is zeros"
        for k in range(2):
            rows = rows_of(batch, k)
            assert [batch.callsigns[i] for i in rows] == ref[f"{k}/{t}/callsigns"].tolist(), (t, k)
            assert (batch.episode[rows] == int(ref[f"{k}/{t}/episode"])).all()
            compare_rows(batch.ownship[rows], batch.intruders[rows], batch.mask[rows],
                         ref[f"{k}/{t}/ownship"], ref[f"{k}/{t}/intruders"], ref[f"{k}/{t}/mask"])
        if t == 0:
            continue
        out, prev = steps[t - 1], batches[t - 1]
        for k in range(2):
            rows = rows_of(prev, k)  # rewards and flags are for the rows that acted
            assert np.array_equal(out.rewards[rows], ref[f"{k}/{t}/rewards"])
            assert np.array_equal(out.terminated[rows], ref[f"{k}/{t}/terminated"])
            assert np.array_equal(out.truncated[rows], ref[f"{k}/{t}/truncated"])
            if f"{k}/{t}/final_callsigns" in ref:
                fin = np.flatnonzero(out.final.env_index == k)
                assert [out.final.callsigns[i] for i in fin] == ref[f"{k}/{t}/final_callsigns"].tolist()
                assert (out.final.episode[fin] == int(ref[f"{k}/{t - 1}/episode"])).all()
                compare_rows(out.final.ownship[fin], out.final.intruders[fin], out.final.mask[fin],
                             ref[f"{k}/{t}/final_ownship"], ref[f"{k}/{t}/final_intruders"],
                             ref[f"{k}/{t}/final_mask"])
                n_finals += len(fin)
        # final rows are the truncated rows, in their order
        trunc_rows = np.flatnonzero(out.truncated)
        assert [prev.callsigns[i] for i in trunc_rows] == out.final.callsigns
        assert np.array_equal(prev.env_index[trunc_rows], out.final.env_index)
        for ep in out.episodes:  # an ended episode's metrics, and its environment already in the next one
            assert ep["sim_time_s"] == pytest.approx(MAX_EPISODE_S, abs=61.0)  # less the silent start
            assert ep["env_seed"] == vec.seeds[ep["env"]]
            assert (batch.episode[rows_of(batch, ep["env"])] == ep["episode"] + 1).all()

    n_episodes = sum(len(s.episodes) for s in steps)
    assert n_episodes >= 2 and n_finals >= 2, "both environments truncated and reset within the run"
    assert max(b.mask.shape[1] for b in batches) >= 1, "some step had intruders"
    # and some row had none: a lone aircraft's row is all padding (K may be 0 for the whole batch)
    assert any(not row.any() for b in batches for row in b.mask) or min(b.mask.shape[1] for b in batches) == 0
    # close() took every worker, and whatever they started, with it
    assert_gone(set(workers) | inside)
    assert not new_children(before)


@pytest.mark.bluesky
def test_killed_worker_raises_within_10_s_and_close_reaps(workdir):
    before = my_children()
    vec = VectorEnv(2, seed=7, workdir=workdir)
    try:
        with pytest.raises(RuntimeError, match="reset"):
            vec.step(np.zeros(0, np.int64))
        batch = vec.reset()
        with pytest.raises(ValueError, match="one per batch row"):
            vec.step(np.ones(len(batch.callsigns) + 1, np.int64))
        with pytest.raises(ValueError, match="0 \\(decrease\\)"):
            vec.step(np.full(len(batch.callsigns), 3))
        out = vec.step(np.ones(len(batch.callsigns), np.int64))  # still in step after refusing those
        workers = vec.pids
        inside = descendants(workers)
        os.kill(workers[1], signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(WorkerError, match=f"worker 1 \\(pid {workers[1]}\\) was killed by SIGKILL"):
            vec.step(np.ones(len(out.batch.callsigns), np.int64))
        assert time.monotonic() - t0 < 10.0
        with pytest.raises(WorkerError, match="failed before"):  # the survivor is out of step: no going on
            vec.step(np.ones(len(out.batch.callsigns), np.int64))
    finally:
        vec.close()
    assert_gone(set(workers) | inside)
    assert not new_children(before)
    with pytest.raises(WorkerError, match="closed"):
        vec.step(np.ones(len(out.batch.callsigns), np.int64))


def test_hung_worker_times_out_and_close_kills_it(workdir):
    # Stopped before it could answer (during its start, which saves one BlueSky start): the parent's wait
    # for an answer, the same for reset and step, ends in a WorkerError, and close() kills the worker.
    before = my_children()
    vec = VectorEnv(1, seed=3, workdir=workdir, step_timeout_s=2.0)
    (pid,) = vec.pids
    try:
        os.kill(pid, signal.SIGSTOP)
        t0 = time.monotonic()
        with pytest.raises(WorkerError, match="did not answer in 2 s"):
            vec.reset(init_timeout_s=2.0)
        assert time.monotonic() - t0 < 10.0
    finally:
        t0 = time.monotonic()
        vec.close(timeout_s=1.0)
    assert time.monotonic() - t0 < 10.0
    assert_gone([pid])
    assert not new_children(before)


def test_worker_failure_is_reported_with_its_traceback(tmp_path):
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("a file where the BlueSky workdir should be")
    vec = VectorEnv(1, seed=0, workdir=not_a_dir)
    try:
        with pytest.raises(WorkerError, match="(?s)worker 0 failed.*Traceback.*(FileExistsError|NotADirectory)"):
            vec.reset()
    finally:
        vec.close()
    assert_gone(vec.pids)


@pytest.mark.slow
def test_workers_exit_when_the_parent_is_killed(tmp_path, workdir):
    parent = subprocess.Popen([sys.executable, "-m", "tests.bluesky_scripts.vector_parent",
                               json.dumps(dict(workdir=str(workdir)))], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        line = parent.stdout.readline()
        assert line.startswith("PIDS"), line
        workers = [int(p) for p in line.split()[1:]]
        inside = descendants(workers)
        parent.kill()  # no close(), no atexit: the workers must notice on their own
        parent.wait(10)
        assert_gone(set(workers) | inside, zombies_ok=True)
    finally:
        parent.kill()


def test_a_worker_that_reads_no_pipe_dies_with_its_parent(tmp_path):
    """A worker starting BlueSky reads no pipe for seconds; the parent-death signal ends it all the same
    (here a stopped process, which nothing but SIGKILL ends)."""
    parent = subprocess.Popen([sys.executable, "-m", "tests.bluesky_scripts.stopped_child"], stdout=subprocess.PIPE,
                              text=True, cwd=REPO)
    try:
        line = parent.stdout.readline()
        assert line.startswith("CHILD"), line
        child = int(line.split()[1])
        parent.kill()
        parent.wait(10)
        assert_gone([child], zombies_ok=True)
    finally:
        parent.kill()


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.bluesky
def test_idle_workers_block_after_their_spin(workdir):
    """Workers poll for the next command for SPIN_S only: through a pause of the parent (a PPO update) they
    sleep, so a second of waiting costs them next to no CPU."""
    vec = VectorEnv(2, seed=3, workdir=workdir)
    try:
        batch = vec.reset()
        vec.step(np.ones(len(batch.callsigns), np.int64))
        before = [_cpu_s(pid) for pid in vec.pids]
        time.sleep(1.5)
        spent = [_cpu_s(pid) - b for pid, b in zip(vec.pids, before, strict=True)]
    finally:
        vec.close()
    assert max(spent) < 0.2, spent


@pytest.mark.slow
def test_in_process_environment_gives_the_same_batches(tmp_path, workdir):
    """Environment 0 in the parent (``in_process``) steps the same streams as a worker would: batches,
    rewards, flags and final rows equal to a workers-only VectorEnv's. The parent's BlueSky is held while it
    runs (a SeparationEnv is refused), given back by close(), and refused where BlueSky was shared before."""
    args = dict(workdir=str(workdir), n_steps=N_STEPS, max_episode_s=MAX_EPISODE_S, out=str(tmp_path / "in.npz"))
    proc = start_script("vector_in_process", args)
    vec = VectorEnv(2, seed=2024, config=EnvConfig(max_episode_s=MAX_EPISODE_S), workdir=workdir)
    try:
        batches, steps = run_vector(vec)
    finally:
        vec.close()
    res = collect(proc)
    ref = np.load(tmp_path / "in.npz")
    ended, n_finals = set(), 0
    for t, batch in enumerate(batches):
        assert batch.callsigns == ref[f"{t}/callsigns"].tolist(), t
        for key in ("ownship", "intruders", "mask", "env_index", "episode"):
            assert np.array_equal(getattr(batch, key), ref[f"{t}/{key}"]), (t, key)
        if t:
            out = steps[t - 1]
            for key in ("rewards", "terminated", "truncated"):
                assert np.array_equal(getattr(out, key), ref[f"{t}/{key}"]), (t, key)
            assert out.final.callsigns == ref[f"{t}/final_callsigns"].tolist()
            for key in ("ownship", "intruders", "mask", "env_index", "episode"):
                assert np.array_equal(getattr(out.final, key), ref[f"{t}/final_{key}"]), (t, key)
            assert [[e["env"], e["episode"]] for e in out.episodes] == ref[f"{t}/episodes"].tolist()
            ended |= {e["env"] for e in out.episodes}
            n_finals += len(out.final.callsigns)
    assert ended == {0, 1} and n_finals >= 2, "both environments truncated and reset within the run"
    assert res["n_pids"] == 1, "one worker: environment 0 ran in the parent"
    assert "held by the in-process environment of a VectorEnv" in res["while_held"]
    assert res["failure"] and "environment 0 (in this process) failed" in res["failure"]
    assert "boom in the in-process env" in res["failure"] and "Traceback" in res["failure"]
    assert res["refused_after"] and "failed before" in res["refused_after"]
    assert res["after_shared"] and "another simulation was made in this process" in res["after_shared"]
    assert res["children"] == 0, "the refused VectorEnv took the workers it had started with it"
