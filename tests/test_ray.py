"""marl_sa.evaluation.ray and marl_sa.envs.ray on a local Ray that this module starts (2 CPUs): evaluation rows
equal to the subprocess pool's on the same files, and resumed the same way; rollout batches equal to the vector
envs' for the same seed; a killed actor or a crashing or hanging episode; and ``ray.shutdown()`` leaving no
process behind.

The evaluation tests route ``evaluate.evaluate`` through the Ray functions by replacing ``run_batch`` and
``_run_fast`` with them (the wiring of ``--ray``), so that what is compared is the whole command's output.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from marl_sa.envs.types import EnvConfig, WorkerError
from marl_sa.evaluation import cli as E
from marl_sa.evaluation import results as RESULTS

from .conftest import REPO, run_script
from .test_evaluate import SCENARIOS, cli_args, crash_and_hang_batch, flight
from .test_procs import alive

ray = pytest.importorskip("ray")
R = pytest.importorskip("marl_sa.evaluation.ray")
V = pytest.importorskip("marl_sa.envs.ray")

# Ray is the optional extra `marl-sa[ray]`: the whole module is in `make test-slow`, which installs it.
pytestmark = pytest.mark.slow

MAX_EPISODE_S = 150.0  # short episodes: every environment truncates and resets within the steps compared
NO_COMPARE = ("wall_s",)  # wall time is the one column two runs of the same episode differ in


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray of 2 CPUs for the module; the functions under test find it running and leave it so."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def descendants(pid: int) -> set[int]:
    """Every process below ``pid``, from /proc."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError, ValueError, IndexError):
                stat = Path(f"/proc/{entry}/stat").read_text()
                children.setdefault(int(stat[stat.rindex(")") + 2:].split()[1]), []).append(int(entry))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def command_line(pid: int) -> str:
    with contextlib.suppress(OSError):
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:120]
    return ""


def ray_processes() -> dict[int, str]:
    """This process's descendants that are Ray's (its GCS, raylet, agents, workers), with their command lines;
    not multiprocessing's resource tracker, which the evaluation pool leaves to this process."""
    found = {p: command_line(p) for p in descendants(os.getpid()) if alive(p)}
    return {p: cmd for p, cmd in found.items() if "/ray/" in cmd or cmd.startswith("ray::")}


def left_after(started: dict[int, str], grace_s: float = 30.0) -> dict[int, str]:
    """The processes of ``started`` still alive ``grace_s`` after a shutdown began (Ray's workers notice
    their raylet gone and exit by themselves, slowly on a loaded machine), with their command lines."""
    deadline = time.monotonic() + grace_s
    while any(alive(p) for p in started) and time.monotonic() < deadline:
        time.sleep(0.2)
    return {p: cmd for p, cmd in started.items() if alive(p)}


def rule_actions(callsigns, t: int) -> np.ndarray:
    return np.array([(int(cs[2:]) + t) % 3 for cs in callsigns], dtype=np.int64)


def assert_same_steps(a, b, steps: int) -> int:
    """Step vector envs ``a`` and ``b`` side by side with the same actions; every batch and step result equal.
    Returns the episodes that ended."""
    batches = (a.reset(), b.reset())
    ended = 0
    for t in range(steps):
        for name in ("ownship", "intruders", "mask", "env_index", "episode"):
            assert np.array_equal(getattr(batches[0], name), getattr(batches[1], name)), (t, name)
        assert batches[0].callsigns == batches[1].callsigns, t
        actions = rule_actions(batches[0].callsigns, t)
        outs = (a.step(actions), b.step(actions))
        for name in ("rewards", "terminated", "truncated"):
            assert np.array_equal(getattr(outs[0], name), getattr(outs[1], name)), (t, name)
        for name in ("ownship", "intruders", "mask", "env_index", "episode"):
            assert np.array_equal(getattr(outs[0].final, name), getattr(outs[1].final, name)), (t, "final", name)
        assert outs[0].final.callsigns == outs[1].final.callsigns
        assert outs[0].episodes == outs[1].episodes, t
        ended += len(outs[0].episodes)
        batches = (outs[0].batch, outs[1].batch)
    return ended


def rows_by_key(path: Path) -> dict[tuple, dict]:
    return {(r["policy"], r["weights_seed"], r["scenario"]): {k: v for k, v in r.items() if k not in NO_COMPARE}
            for r in RESULTS.read_rows(path)}


def quiet_evaluate(args) -> tuple[int, str]:
    console = io.StringIO()
    with contextlib.redirect_stdout(console):
        code = E.evaluate(args)
    return code, console.getvalue()


# ------------------------------------------------------------------------------------------- evaluation


def test_bluesky_rows_on_ray_equal_the_pools_and_resume_the_same_way(local_ray, tmp_path, bluesky_workdir,
                                                                     monkeypatch):
    scen = tmp_path / "scn"
    scen.mkdir()
    for name in ("headon", "bad_command"):
        (scen / f"{name}.scn").write_text("\n".join(SCENARIOS[name]) + "\n")
    # A file that sets up BlueSky's own resolution gets a BlueSky of its own, on Ray too.
    (scen / "own.scn").write_text("00:00:00.00>ASAS ON\n" + "\n".join(flight("O1", 0, [(0, 0), (3, 0)])) + "\n")
    files = [str(scen / f"{name}.scn") for name in ("headon", "own", "bad_command")]
    pool = tmp_path / "pool"
    code_pool, _ = quiet_evaluate(cli_args(policy=["none"], scenarios=files, out=pool, workers=2,
                                           bluesky_dir=bluesky_workdir))
    # An interrupted run to resume: its episodes.csv holds bad_command's row (as the pool wrote it) only.
    on_ray = tmp_path / "ray"
    on_ray.mkdir()
    RESULTS.write_rows(on_ray / "episodes.csv", [r for r in RESULTS.read_rows(pool / "episodes.csv")
                                            if r["scenario"] == "bad_command"])
    monkeypatch.setattr(E, "run_batch", R.run_batch)
    code_ray, said = quiet_evaluate(cli_args(policy=["none"], scenarios=files, out=on_ray,
                                             bluesky_dir=bluesky_workdir))
    assert "2 episodes to run" in said and "1 already in" in said, said
    assert code_ray == code_pool == E.EXIT_FAILED  # bad_command's row failed, in both
    rows = rows_by_key(on_ray / "episodes.csv")
    assert rows == rows_by_key(pool / "episodes.csv")
    assert [rows[("none", "", name)]["status"] == "ok" for name in ("headon", "own", "bad_command")] == [
        True, True, False]


def test_fast_rows_on_ray_equal_the_in_process_ones(local_ray, tmp_path, monkeypatch):
    def run(out: Path) -> dict:
        code, _ = quiet_evaluate(cli_args(policy=["none", "tf=checkpoints/transformer-1"], cases="b", episodes=2,
                                          time_limit=300, backend="fast", crosscheck=0, out=out))
        assert code == E.EXIT_OK
        # --cases writes the files into the output folder: their paths differ, nothing else may.
        return {k: {c: v for c, v in r.items() if c != "path"} for k, r in rows_by_key(out / "episodes.csv").items()}

    here = run(tmp_path / "here")
    monkeypatch.setattr(E, "_run_fast", functools.partial(R.run_fast, episodes_per_task=1))
    on_ray = run(tmp_path / "ray")
    assert len(on_ray) == 4 and on_ray == here
    monkeypatch.undo()
    # The --ray flag itself: evaluate joins the Ray running here, flies the chunks there and leaves Ray up.
    code, said = quiet_evaluate(cli_args(policy=["none", "tf=checkpoints/transformer-1"], cases="b", episodes=2,
                                         time_limit=300, backend="fast", crosscheck=0, ray="", out=tmp_path / "flag"))
    assert code == E.EXIT_OK, said
    flag = {k: {c: v for c, v in r.items() if c != "path"} for k, r in rows_by_key(tmp_path / "flag" /
                                                                                   "episodes.csv").items()}
    assert flag == here and ray.is_initialized()


def test_a_fast_task_past_its_time_is_failed_rows_not_a_hang(local_ray, tmp_path, monkeypatch):
    monkeypatch.setattr(E, "_run_fast", functools.partial(R.run_fast, episodes_per_task=2, task_timeout_s=0.01))
    t0 = time.monotonic()
    code, _ = quiet_evaluate(cli_args(policy=["none"], cases="b", episodes=2, time_limit=600, backend="fast",
                                      crosscheck=0, out=tmp_path / "out"))
    assert time.monotonic() - t0 < 120.0
    assert code == E.EXIT_FAILED
    assert [r["status"] for r in RESULTS.read_rows(tmp_path / "out" / "episodes.csv")] == [
        "failed: its task ran past 0.01 s of wall time"] * 2


def test_a_crashing_or_hanging_episode_is_a_failed_row_and_the_rest_go_on(local_ray, tmp_path, monkeypatch):
    args = crash_and_hang_batch(tmp_path, monkeypatch)
    monkeypatch.setattr(E, "run_batch", R.run_batch)
    code, _ = quiet_evaluate(args)
    assert code == E.EXIT_FAILED
    rows = {r["scenario"]: r for r in RESULTS.read_rows(tmp_path / "out" / "episodes.csv")}
    assert rows["a_crash"]["status"].startswith("failed: the worker process died (actor 0 (pid ")
    # Progress goes to the driver without waiting for it: the reports of the last seconds may die with the actor.
    reached = re.search(r"\(simulated (\d+) of 60 s when last heard of\)$|\(before its first progress report\)$",
                        rows["a_crash"]["status"])
    assert reached and int(reached[1] or 0) <= 5, rows["a_crash"]["status"]
    assert rows["b_hang"]["status"].startswith("failed: hung: its simulated time did not advance for 2")
    assert rows["b_hang"]["status"].endswith("(simulated 5 of 60 s when last heard of)")
    assert rows["headon"]["status"] == "ok"


# --------------------------------------------------------------------------------------------- training


def test_fast_rollouts_on_ray_equal_the_fast_backends(local_ray):
    from marl_sa.envs.fastsim import FastVectorEnv

    config = EnvConfig(max_episode_s=MAX_EPISODE_S)
    # Three shards of 2, 2 and 1 environments against one FastVectorEnv of 5.
    with FastVectorEnv(5, 7, config) as here, V.RayVectorEnv(5, 7, config, backend="fast", envs_per_actor=2) as vec:
        assert len(vec.pids) == 3
        assert assert_same_steps(here, vec, 2 * int(MAX_EPISODE_S)) >= 5


def test_train_with_the_ray_flag_gives_the_metrics_and_weights_of_a_run_without(local_ray, tmp_path, capsys):
    from marl_sa.rl import train

    timing = ("env_steps_per_s", "rollout_s", "update_s")
    runs = {}
    for name, extra in (("here", []), ("ray", ["--ray", ""])):
        out = tmp_path / name
        assert train.main(["--backend", "fast", "--envs", "3", "--horizon", "24", "--updates", "2", "--threads", "1",
                           "--seed", "3", "--out", str(out), *extra]) == 0
        rows = RESULTS.read_rows(out / "metrics.csv")
        runs[name] = ([{k: v for k, v in r.items() if k not in timing} for r in rows],
                      (out / "policy.safetensors").read_bytes())
    assert len(runs["here"][0]) == 2 and runs["ray"] == runs["here"]
    capsys.readouterr()


def test_bluesky_rollouts_on_ray_equal_the_vector_envs(local_ray, bluesky_workdir):
    from marl_sa.envs.vector import VectorEnv

    config = EnvConfig(max_episode_s=60.0)
    with VectorEnv(2, 11, config, workdir=bluesky_workdir) as here, \
            V.RayVectorEnv(2, 11, config, workdir=bluesky_workdir) as vec:
        assert assert_same_steps(here, vec, 130) >= 2


def test_a_killed_actor_is_a_worker_error_within_10_s(local_ray):
    vec = V.RayVectorEnv(2, 3, EnvConfig(max_episode_s=MAX_EPISODE_S), backend="fast", envs_per_actor=1)
    try:
        batch = vec.reset()
        batch = vec.step(np.ones(len(batch.callsigns), np.int64)).batch
        pid = vec.pids[1]
        os.kill(pid, signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(WorkerError, match=f"environment actor 1 \\(environment 1, pid {pid} on .*\\) died"):
            vec.step(np.ones(len(batch.callsigns), np.int64))
        assert time.monotonic() - t0 < 10.0
        with pytest.raises(WorkerError, match="failed before"):
            vec.step(np.ones(len(batch.callsigns), np.int64))
    finally:
        vec.close()
    deadline = time.monotonic() + 10.0
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive(pid)


# ------------------------------------------------------------------------------------------------ Ray


def test_rllib_ppo_runs_a_few_iterations_on_the_separation_env(local_ray, bluesky_workdir):
    address = ray.get_runtime_context().gcs_address
    out = subprocess.run([sys.executable, "experiments/rllib_ppo.py", "--address", address, "--iterations", "2",
                          "--max-episode-s", "400", "--batch", "512", "--bluesky-dir", str(bluesky_workdir),
                          "--json"], capture_output=True, text=True, cwd=REPO, timeout=900)
    assert out.returncode == 0, out.stderr[-4000:]
    iterations = json.loads(out.stdout.strip().splitlines()[-1])["iterations"]
    assert [it["env_steps"] > 0 for it in iterations] == [True, True]
    # Two aircraft fly at the first reset of this seed; the third spawned later and was given a space.
    assert iterations[-1]["agents_seen"] >= 3


def test_the_rllib_adapter_ends_an_episode_whose_last_second_removes_and_truncates(tmp_path, bluesky_workdir):
    # Seed 0 of the training sector, every aircraft holding: at 1,879 s two aircraft are removed, three fly on.
    got = run_script("rllib_time_limit", cwd=tmp_path, timeout_s=600,
                     args=dict(limit_s=1879.0, workdir=str(bluesky_workdir), experiments=str(REPO / "experiments")))
    got = got["main"]
    assert "error" not in got, got["error"]
    removed = sorted(a for a, (term, trunc) in got["flags"].items() if term)
    truncated = sorted(a for a, (term, trunc) in got["flags"].items() if trunc)
    assert removed and len(truncated) == 3, got["flags"]
    assert got["all"] == [False, True] and not got["plain"]  # RLlib's own wrapper would step a finished episode
    assert got["spaces"] and got["agents"] == []


def test_shutdown_leaves_no_process(local_ray):
    """Last in this module: it shuts the module's Ray down."""
    started = ray_processes()
    assert len(started) >= 3, started  # at least its GCS, its raylet and a worker
    ray.shutdown()
    assert not left_after(started)
    assert not ray_processes()


def test_connected_without_an_address_starts_a_local_ray_of_every_core_and_stops_it(local_ray):
    ray.shutdown()

    def mine(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, mine)
    try:
        with V.connected(None):
            assert V.cluster_cpus() == len(os.sched_getaffinity(0))
            assert signal.getsignal(signal.SIGTERM) is mine  # not Ray's
            started = ray_processes()
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert not ray.is_initialized()
    assert not left_after(started)
