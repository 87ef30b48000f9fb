"""The benchmarks end to end, in subprocesses with tiny budgets: every row measured."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from marl_sa.bench import max_steps

REPO = Path(__file__).resolve().parent.parent


def test_bench_plan_steps_are_bounded():
    # The first aircraft reaches the end of its chord after this many seconds: the default 300 steps fit,
    # and the CLI refuses more than that.
    assert max_steps(4) >= 300
    res = subprocess.run([sys.executable, "-m", "marl_sa.bench", "env", "--steps", str(max_steps(4) + 1)],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "--steps: at most" in res.stderr


@pytest.mark.slow
def test_env_bench_measures_every_row(bluesky_workdir, tmp_path):
    out = tmp_path / "bench.json"
    res = subprocess.run([sys.executable, "-m", "marl_sa.bench", "env", "--steps", "20", "--repeats", "1",
                          "--workdir", str(bluesky_workdir), "--json", str(out)],
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    data = json.loads(out.read_text())
    kinds = ("raw", "raw_asas", "step_arrays", "step", "free_controller", "side_by_side", "env_side_by_side",
             "free_side_by_side", "1", "2", "4", "2_in_process")
    assert set(data["rates"]) == set(kinds)
    assert all(rate > 0 for rate in data["rates"].values())
    table = [line for line in res.stdout.splitlines() if line.startswith("| ")]
    assert len(table) == 2 + len(kinds)  # header, rule, one row per measurement
    assert "SeparationEnv.step_arrays, 2 processes side by side" in res.stdout


def test_fastsim_bench_measures_every_environment_count(tmp_path):
    """experiments/bench_fastsim.py with the fast backend only (no BlueSky): one row and rate per count."""
    out = tmp_path / "bench.json"
    res = subprocess.run([sys.executable, "experiments/bench_fastsim.py", "--skip-bluesky", "--fast-envs", "2", "5",
                          "--horizon", "30", "--repeats", "1", "--out", str(out)],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    data = json.loads(out.read_text())
    for n_envs in (2, 5):
        row = data[f"fast, {n_envs} envs"]
        assert row["n_envs"] == n_envs and row["env_steps"] == 30 * n_envs and row["env_steps_per_s"] > 0
    assert "| fast, 5 envs | 5 | 1 | 30 | 150 |" in res.stdout
    bad = subprocess.run([sys.executable, "experiments/bench_fastsim.py", "--skip-bluesky", "--fast-envs", "0"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "must be positive" in bad.stderr


@pytest.mark.slow
def test_eval_bench_times_both_backends_on_the_same_episodes(tmp_path):
    out = tmp_path / "bench.json"
    res = subprocess.run([sys.executable, "experiments/bench_eval.py", "--case", "b", "--episodes", "1",
                          "--fast-episodes", "3", "--time-limit", "120", "--workers", "1", "--out",
                          str(tmp_path / "runs"), "--json", str(out)],
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    data = json.loads(out.read_text())
    assert data["rows_agree"] and data["bluesky"]["episodes"] == 1 and data["fast"]["episodes"] == 3
    assert data["fast_vs_bluesky"] > 0 and "the 1 episodes both flew agree" in res.stdout


@pytest.mark.slow
def test_act_bench_compares_the_two_ways_to_the_logits():
    res = subprocess.run([sys.executable, "experiments/bench_act.py", "--case", "b", "--episodes", "2", "--every",
                          "50", "--repeats", "1"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "action_logits" in res.stdout and "most likely action differs in 0 of" in res.stdout, res.stdout
