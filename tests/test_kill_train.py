"""The trainer killed anywhere: at chosen opens and renames of its run folder, at every one of them (slow),
and at random moments (slow), each kill followed by a resume; a dying environment worker.

Every trial is a child forked from one zygote process that imported the trainer once: an import costs
seconds, a tiny fast-backend run a fraction of one. A child may be killed with SIGKILL just before or just
after its n-th open, rename or unlink of a path in its run folder (the hook counts them), or after a delay.
What must hold after any kill: the folder resumes (or, where nothing was committed, starts afresh), and the
finished run has every update's metrics row exactly once, a loadable checkpoint and policy, no temporary
file and no process left behind.
"""

from __future__ import annotations

import csv
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from marl_sa.rl.checkpoint import load_policy, read_training_state

REPO = Path(__file__).resolve().parent.parent
TINY = ("--backend", "fast", "--envs", "1", "--horizon", "8", "--threads", "1", "--seed", "7")


class Zygote:
    """The zygote process (tests/bluesky_scripts/train_zygote.py) and its protocol: one JSON request a line in,
    one JSON answer a line out."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.trials = 0
        self.proc = subprocess.Popen([sys.executable, "-m", "tests.bluesky_scripts.train_zygote"], cwd=REPO,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env=dict(os.environ, PYTHONPATH=str(REPO), TQDM_DISABLE="1",
                                              MARL_SA_BLUESKY_DIR=str(folder / "bluesky")))
        assert self.proc.stdout.readline().strip() == "READY"

    def run(self, out: Path, *flags: str, kill: dict | None = None, kill_after_s: float | None = None,
            worker_dies_at_step: int | None = None) -> dict:
        """Train into `out` with TINY and `flags`; (rc, stderr, ops, orphans) of the child."""
        self.trials += 1
        stdio, ops = self.folder / f"trial{self.trials}.txt", self.folder / f"ops{self.trials}.jsonl"
        req = dict(argv=[*TINY, "--out", str(out), *flags], stdio=str(stdio), root=str(out), ops=str(ops),
                   hook=kill is not None, kill=kill or {}, kill_after_s=kill_after_s,
                   worker_dies_at_step=worker_dies_at_step)
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        answer = json.loads(self.proc.stdout.readline())
        answer["stderr"] = stdio.read_text() if stdio.exists() else ""
        answer["ops"] = [json.loads(x) for x in ops.read_text().splitlines()] if ops.exists() else []
        return answer

    def close(self):
        self.proc.kill()  # between trials it holds nothing worth a clean exit (which takes torch seconds)
        self.proc.wait(30)


@pytest.fixture(scope="module")
def zygote(tmp_path_factory):
    z = Zygote(tmp_path_factory.mktemp("zygote"))
    yield z
    z.close()


def rows(out: Path) -> list[int]:
    if not (out / "metrics.csv").exists():
        return []
    with open(out / "metrics.csv", newline="") as f:
        return [int(r["update"]) for r in csv.DictReader(f)]


def assert_consistent(out: Path) -> None:
    """What a kill may leave: no checkpoint and no rows, or a checkpoint of update u with the rows 1..u (the
    last one possibly still to come from the checkpoint)."""
    if not (out / "checkpoint_last.safetensors").exists():
        assert rows(out) == [], rows(out)
        return
    u = read_training_state(out / "checkpoint_last")[1]["update"]
    assert rows(out) in (list(range(1, u + 1)), list(range(1, u))), (u, rows(out))


def finish(zygote: Zygote, out: Path, updates: int) -> None:
    """Resume the run to `updates`, or start it where nothing was committed; both must not be refused."""
    res = zygote.run(out, "--updates", str(updates), "--resume")
    if res["rc"] != 0 and "no checkpoint" in res["stderr"]:
        res = zygote.run(out, "--updates", str(updates))
    assert res["rc"] == 0 and "Traceback" not in res["stderr"], res["stderr"][-3000:]
    assert not res["orphans"]


def assert_complete(out: Path, updates: int) -> None:
    assert rows(out) == list(range(1, updates + 1))
    assert read_training_state(out / "checkpoint_last")[1]["update"] == updates
    _, _, extra = load_policy(out / "policy")
    assert extra["update"] == updates
    state, policy = load_file(out / "checkpoint_last.safetensors"), load_file(out / "policy.safetensors")
    for k, v in policy.items():
        assert torch.equal(v, state["model." + k]), k
    leftovers = [p.name for p in out.iterdir() if p.suffix == ".tmp"]
    assert not leftovers
    assert not (out / "checkpoint_last.json").exists()


def test_a_kill_between_the_checkpoint_and_its_metrics_row_loses_no_row(zygote, tmp_path):
    """The issue's rows 1, 2, 4, 5, 6: killed where update 2's row is written, the resumed run has it."""
    out = tmp_path / "run"
    res = zygote.run(out, "--updates", "3", kill=dict(op="open", path="metrics.csv", mode="a", n=2, when="before"))
    assert res["rc"] == -9, res["stderr"][-3000:]
    assert_consistent(out)
    finish(zygote, out, 3)
    assert_complete(out, 3)


@pytest.mark.parametrize("when", ["before", "after"])
def test_a_kill_at_the_move_of_a_checkpoint_leaves_a_run_that_resumes(zygote, tmp_path, when):
    """Killed just before or after update 2's checkpoint moves into place (the older two-file save: after its
    tensors moved, before its header did), the folder is update 1's run or update 2's, and resumes."""
    out = tmp_path / "run"
    res = zygote.run(out, "--updates", "3",
                     kill=dict(op="replace", path="checkpoint_last.safetensors", n=2, when=when))
    assert res["rc"] == -9, res["stderr"][-3000:]
    assert_consistent(out)
    assert read_training_state(out / "checkpoint_last")[1]["update"] == (1 if when == "before" else 2)
    fresh = zygote.run(out, "--updates", "3")  # a forgotten --resume is refused in one line, nothing written
    assert fresh["rc"] != 0 and "already holds a run" in fresh["stderr"] and "Traceback" not in fresh["stderr"]
    finish(zygote, out, 3)
    assert_complete(out, 3)


def test_a_dead_worker_stops_the_run_in_one_line_with_the_last_updates_policy(zygote, tmp_path):
    """VectorEnv's WorkerError in update 3 (steps 17 to 24 at --horizon 8): one line, policy.* of update 2."""
    out = tmp_path / "run"
    res = zygote.run(out, "--updates", "5", worker_dies_at_step=20)
    assert res["rc"] == 1, res["stderr"][-3000:]
    lines = [ln for ln in res["stderr"].splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in res["stderr"], res["stderr"][-3000:]
    assert "update 3 stopped: environment worker 0 (pid 4242) was killed by SIGKILL" in lines[0]
    assert "policy.* holds update 2" in lines[0] and "--resume" in lines[0]
    _, _, extra = load_policy(out / "policy")
    assert extra["update"] == 2 and rows(out) == [1, 2]
    finish(zygote, out, 3)
    assert_complete(out, 3)


def test_random_kills_in_a_chain_of_resumes_lose_nothing(zygote, tmp_path, kills=3, updates=4, seed=0):
    """`kills` SIGKILLs at random moments, each followed by a resume that the next kill may hit."""
    rng = random.Random(seed)
    out = tmp_path / "run"
    t0 = time.monotonic()
    zygote.run(tmp_path / "timing", "--updates", str(updates))
    whole_s = time.monotonic() - t0
    flags = ("--updates", str(updates))
    for k in range(kills):
        resume = ("--resume",) if (out / "checkpoint_last.safetensors").exists() else ()
        res = zygote.run(out, *flags, *resume, kill_after_s=rng.uniform(0.0, whole_s))
        assert res["rc"] in (0, -9) and "Traceback" not in res["stderr"], (k, res["stderr"][-3000:])
        assert not res["orphans"]
        assert_consistent(out)
    finish(zygote, out, updates)
    assert_complete(out, updates)


@pytest.mark.slow  # about 2 trials a second: a minute or two
def test_many_random_kills_lose_nothing(zygote, tmp_path):
    test_random_kills_in_a_chain_of_resumes_lose_nothing(zygote, tmp_path, kills=25, updates=6, seed=1)


@pytest.mark.slow
def test_a_kill_at_every_open_rename_and_unlink_leaves_a_run_that_resumes(zygote, tmp_path):
    """A fresh run of 2 updates and a resumed one to 3, each killed before and after each of its file ops."""
    base = tmp_path / "counted"
    counted = zygote.run(base, "--updates", "2", kill={})
    assert counted["rc"] == 0, counted["stderr"][-3000:]
    resumed = zygote.run(base, "--updates", "3", "--resume", kill={})
    assert resumed["rc"] == 0, resumed["stderr"][-3000:]
    ops = {"fresh": counted["ops"], "resume": resumed["ops"]}
    assert any(op[1] == "replace" for op in ops["fresh"]) and any(op[1] == "open" for op in ops["resume"])
    for phase, phase_ops in ops.items():
        for n, name, paths, mode in phase_ops:
            for when in ("before", "after"):
                out = tmp_path / f"{phase}-{n}-{when}"
                if phase == "resume":  # from the folder of a run committed at update 2
                    finish(zygote, out, 2)
                res = zygote.run(out, "--updates", "3" if phase == "resume" else "2",
                                 *(("--resume",) if phase == "resume" else ()), kill=dict(n=n, when=when))
                what = f"{phase} run killed {when} op {n} ({name} {paths} {mode!r})"
                assert res["rc"] == -9, (what, res["stderr"][-2000:])
                assert_consistent(out)
                finish(zygote, out, 3)
                assert_complete(out, 3)


@pytest.mark.slow  # a BlueSky start in each of four runs: minutes
def test_killed_bluesky_runs_leave_no_worker_behind_and_resume(zygote, tmp_path):
    """Two workers per run, killed while they start BlueSky and again later: none outlives its trainer."""
    out = tmp_path / "run"
    flags = ("--backend", "bluesky", "--env-in-process", "no", "--envs", "2", "--updates", "3")
    for kill_after_s in (3.0, 40.0):
        resume = ("--resume",) if (out / "checkpoint_last.safetensors").exists() else ()
        res = zygote.run(out, *flags, *resume, kill_after_s=kill_after_s)
        assert res["rc"] in (0, -9) and "Traceback" not in res["stderr"], res["stderr"][-3000:]
        assert not res["orphans"], res["orphans"]
        assert_consistent(out)
    res = zygote.run(out, *flags, *(("--resume",) if (out / "checkpoint_last.safetensors").exists() else ()))
    assert res["rc"] == 0 and not res["orphans"], res["stderr"][-3000:]
    assert_complete(out, 3)
