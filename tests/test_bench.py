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


def test_targets_reads_each_seed_and_the_mean_of_the_seeds(tmp_path):
    header = "policy,weights_seed,case,aircraft,nmacs,los_time_s,speed_adherence,hover_share,removed_eta,actions,status"
    rows = ["tf,0,a,10,0,100,0.8,0.0,0,greedy,ok", "tf,0,a,10,0,300,0.6,0.1,1,greedy,ok",
            "tf,1,a,20,1,900,0.9,0.0,0,greedy,ok", "tf,1,a,20,0,0,0.1,0.0,9,sampled,ok",
            "tf,1,a,20,5,0,0.0,0.0,0,greedy,failed: x", "none,,a,10,1,5000,1.0,0.0,0,,ok"]
    (tmp_path / "episodes.csv").write_text("\n".join([header, *rows]) + "\n")
    res = subprocess.run([sys.executable, "experiments/targets.py", str(tmp_path), "--policy", "tf"], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    lines = {tuple(c.strip() for c in line.split("|")[1:3]): line for line in res.stdout.splitlines()
             if line.startswith("| a")}
    assert "| 2 | 0.000 | 0.700 | 200 | 0.050 | 0.050 |" in lines["a", "0"]
    assert "| 1 | 1.000 | 0.900 | 900 | 0.000 | 0.000 |" in lines["a", "1"]
    # The mean of the two seeds' means, each seed counting once.
    assert "| 3 | 0.500 (not met) | 0.800 (met) | 550 (met) | 0.025 (met) | 0.025 |" in lines["a", "mean"]
    res = subprocess.run([sys.executable, "experiments/targets.py", str(tmp_path), "--policy", "none"], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "| a | - | 1 | 1.000" in res.stdout, res.stdout + res.stderr
    # ETA removals: each episode's share of its aircraft, averaged over episodes; the target is < 0.05, so 0.05
    # itself is not met.
    rows = ["tf,0,a,10,0,0,0.8,0.0,1,greedy,ok", "tf,0,a,30,0,0,0.8,0.0,0,greedy,ok"]
    (tmp_path / "episodes.csv").write_text("\n".join([header, *rows]) + "\n")
    res = subprocess.run([sys.executable, "experiments/targets.py", str(tmp_path), "--policy", "tf"], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "| a | mean | 2 | 0.000 (met) | 0.800 (met) | 0 (met) | 0.050 (not met) | 0.000 |" in res.stdout, res.stdout


def test_targets_reads_each_runs_lambda_return_at_its_last_update(tmp_path):
    (tmp_path / "episodes.csv").write_text(
        "policy,weights_seed,case,aircraft,nmacs,los_time_s,speed_adherence,hover_share,removed_eta,actions,status\n"
        "tf,0,a,10,0,100,0.8,0.0,0,greedy,ok\n")
    runs = []
    for name, value in (("tf-s0", 80.0), ("tf-s1", 76.0)):
        run = tmp_path / name
        run.mkdir()
        # A constant curve: its EMA is the constant, whatever the smoothing.
        (run / "metrics.csv").write_text("update,lambda_return,entropy\n"
                                         + "".join(f"{u},{value},0.7\n" for u in range(1, 201)))
        runs.append(str(run))
    res = subprocess.run([sys.executable, "experiments/targets.py", str(tmp_path), "--policy", "tf", "--runs", *runs],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "| tf-s0 | 200 | 80.0 | 80.0 |" in res.stdout and "| tf-s1 | 200 | 76.0 | 76.0 |" in res.stdout
    assert "| mean of 2 | | 78.0 | 78.0 (met) |" in res.stdout
    # Short of update 200, or outside the paper's range: not met.
    (tmp_path / "tf-s1" / "metrics.csv").write_text("update,lambda_return,entropy\n1,60,0.7\n")
    res = subprocess.run([sys.executable, "experiments/targets.py", str(tmp_path), "--policy", "tf", "--runs", *runs],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "| mean of 2 | | 70.0 | 70.0 (not met) |" in res.stdout, res.stdout + res.stderr
    bad = subprocess.run([sys.executable, "experiments/targets.py", str(tmp_path), "--policy", "tf", "--runs",
                          str(tmp_path / "nothing")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no metrics.csv" in bad.stderr
