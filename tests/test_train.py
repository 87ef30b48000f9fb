"""The training entry point, end to end in subprocesses: files written, resume after SIGKILL, NaN guard."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM
from marl_sa.rl.checkpoint import load_policy, read_training_state
from marl_sa.rl.ppo import PPOConfig
from marl_sa.rl.train import Rollout

REPO = Path(__file__).resolve().parent.parent


def _train(out: Path, *extra: str, timeout: float = 240.0, env=None):
    cmd = [sys.executable, "-m", "marl_sa.train", "--envs", "1", "--horizon", "24", "--out", str(out),
           "--threads", "1", *extra]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, MARL_SA_BLUESKY_DIR=str(out.parent / "bluesky"), **(env or {})))


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def _wait_for_two_updates(proc: subprocess.Popen, out: Path, timeout_s: float) -> None:
    """Wait until `proc`, a run training into `out`, has written its second metrics row; fail if it ends first
    (with its stderr) or takes longer than timeout_s."""
    deadline = time.monotonic() + timeout_s
    while not ((out / "metrics.csv").exists() and len(_rows(out / "metrics.csv")) >= 2):
        assert time.monotonic() < deadline, f"the run wrote no second update in {timeout_s:g} s"
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        time.sleep(0.05)


@pytest.mark.bluesky
def test_two_update_smoke_run_writes_every_file(tmp_path):
    out = tmp_path / "run"
    # Its environment in a worker; the other runs here put it in the trainer's process (auto, with 1 env).
    res = _train(out, "--updates", "2", "--seed", "3", "--env-in-process", "no")
    assert res.returncode == 0, res.stderr[-3000:]
    for name in ("config.json", "metrics.csv", "checkpoint_last.safetensors", "policy.safetensors", "policy.json"):
        assert (out / name).is_file(), name
    assert not (out / "checkpoint_last.json").exists()  # the training state is one file: one move commits it
    assert list((out / "tb").glob("events.out.tfevents.*")), "no TensorBoard event file"
    rows = _rows(out / "metrics.csv")
    assert [int(r["update"]) for r in rows] == [1, 2]
    for col in ("env_steps", "lambda_return", "entropy", "policy_loss", "value_loss", "approx_kl",
                "clip_fraction", "episodes", "nmacs", "los_s", "env_steps_per_s"):
        assert col in rows[0] and rows[0][col] != "", col
    assert int(rows[1]["env_steps"]) == 2 * 24
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["policy"] == "transformer" and cfg["ppo"]["minibatch_size"] == 128


@pytest.mark.slow  # about a minute of BlueSky training; run with make test-slow
def test_resume_after_sigkill_loses_at_most_the_update_in_progress(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "marl_sa.train", "--envs", "1", "--horizon", "24", "--updates", "40",
           "--out", str(out), "--threads", "1", "--seed", "1"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=dict(os.environ, MARL_SA_BLUESKY_DIR=str(tmp_path / "bluesky")),
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            if (out / "metrics.csv").exists() and len(_rows(out / "metrics.csv")) >= 2:
                break
            time.sleep(0.2)
        else:
            pytest.fail("the run wrote no second update in 180 s")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the trainer (and its BlueSky, in-process with 1 env), mid-update
        proc.wait(10)
    done = read_training_state(out / "checkpoint_last")[1]["update"]
    assert done >= 2
    res = _train(out, "--updates", str(done + 1), "--seed", "1", "--resume")
    assert res.returncode == 0, res.stderr[-3000:]
    updates = [int(r["update"]) for r in _rows(out / "metrics.csv")]
    assert updates == list(range(1, done + 2)), updates
    assert (out / "policy.safetensors").is_file()


@pytest.mark.slow  # a BlueSky worker's start and two updates: about a minute
def test_a_killed_worker_stops_the_run_in_one_line_and_writes_the_last_updates_policy(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "marl_sa.train", "--envs", "1", "--horizon", "24", "--updates", "100000",
           "--env-in-process", "no", "--out", str(out), "--threads", "1", "--seed", "3"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, MARL_SA_BLUESKY_DIR=str(tmp_path / "bluesky")),
                            start_new_session=True)
    try:
        _wait_for_two_updates(proc, out, 240.0)
        (worker,) = [int(pid) for pid in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
                     if "spawn_main" in Path(f"/proc/{pid}/cmdline").read_text()]
        os.kill(worker, signal.SIGKILL)
        t0 = time.monotonic()
        _, stderr = proc.communicate(timeout=60)
        stopped_s = time.monotonic() - t0
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == 1 and stopped_s < 30.0, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    (line,) = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
    assert f"environment worker 0 (pid {worker}) was killed by SIGKILL" in line and "--resume" in line
    _, _, extra = load_policy(out / "policy")
    state = read_training_state(out / "checkpoint_last")[1]
    assert extra["update"] == state["update"] == len(_rows(out / "metrics.csv"))
    assert f"policy.* holds update {extra['update']}" in line


def test_sigterm_stops_after_the_last_completed_update_and_writes_its_policy(tmp_path):
    from marl_sa.rl.checkpoint import load_policy

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "marl_sa.train", "--backend", "fast", "--envs", "1", "--horizon", "24",
           "--updates", "100000", "--out", str(out), "--threads", "1", "--seed", "2"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_two_updates(proc, out, 120.0)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr[-3000:]
    assert "stopped during update" in stderr
    done = len(_rows(out / "metrics.csv"))
    _, _, extra = load_policy(out / "policy")
    state = read_training_state(out / "checkpoint_last")[1]
    assert extra["update"] == state["update"] == done
    from safetensors.torch import load_file

    weights = load_file(out / "checkpoint_last.safetensors")
    policy = load_file(out / "policy.safetensors")
    assert policy.keys() == {k[len("model."):] for k in weights if k.startswith("model.")}
    for k, v in policy.items():
        assert torch.equal(v, weights["model." + k]), k


def test_init_from_copies_a_policy_into_a_signed_deviation_run(tmp_path):
    from marl_sa.rl.checkpoint import load_policy, save_policy
    from marl_sa.rl.policy import PolicyConfig, make_policy

    torch.manual_seed(4)
    source = make_policy(PolicyConfig())
    save_policy(tmp_path / "source", source, source.cfg)
    out = tmp_path / "run"
    # --lr 0: the PPO step moves nothing, so the run's policy must be the source's weights exactly.
    res = _train(out, "--updates", "1", "--backend", "fast", "--signed-speed-deviation",
                 "--init-from", str(tmp_path / "source"), "--lr", "0", "--alpha-conflict", "0.5")
    assert res.returncode == 0, res.stderr[-3000:]
    model, cfg, _ = load_policy(out / "policy")
    run_cfg = json.loads((out / "config.json").read_text())
    assert cfg.signed_speed_deviation and run_cfg["init_from"] and run_cfg["alpha_conflict"] == 0.5
    for k, v in source.state_dict().items():
        assert torch.equal(model.state_dict()[k], v), k
    res = _train(tmp_path / "bad", "--updates", "1", "--backend", "fast", "--layers", "2",
                 "--init-from", str(tmp_path / "source"), timeout=60)
    assert res.returncode != 0 and "--init-from" in res.stderr and "--layers" in res.stderr
    res = _train(tmp_path / "bad2", "--updates", "1", "--init-from", str(tmp_path / "nowhere"), timeout=60)
    assert res.returncode != 0 and "--init-from" in res.stderr


@pytest.mark.slow
def test_a_value_normalised_policy_carries_its_statistics_into_a_continuation(tmp_path):
    # The value head predicts (V - mean) / std: a continuation that restarted the statistics would read it
    # in the wrong units for its first updates.
    first = tmp_path / "first"
    res = _train(first, "--updates", "1", "--backend", "fast", "--value-norm", "true")
    assert res.returncode == 0, res.stderr[-3000:]
    stats = load_policy(first / "policy")[2]["value_norm"]
    assert stats["weight"] > 0.0
    second = tmp_path / "second"
    res = _train(second, "--updates", "1", "--backend", "fast", "--value-norm", "true",
                 "--init-from", str(first / "policy"))
    assert res.returncode == 0, res.stderr[-3000:]
    assert "value-normalisation" not in res.stderr
    after = load_policy(second / "policy")[2]["value_norm"]
    # One more update of the debiased average: 1 - beta^2 of weight, not the 1 - beta of a fresh start.
    assert after["weight"] == pytest.approx(stats["beta"] * stats["weight"] + 1.0 - stats["beta"])
    # A policy without statistics still continues, and says that they start afresh.
    res = _train(tmp_path / "third", "--updates", "1", "--backend", "fast", "--value-norm", "true",
                 "--init-from", "checkpoints/transformer-1-paper-scale/policy")
    assert res.returncode == 0 and "start afresh" in res.stderr, res.stderr[-3000:]


def test_reward_weights_reach_the_training_environments():
    from marl_sa.rl.train import Args, make_vector_env

    vec = make_vector_env(Args(backend="fast", envs=1, alpha_v=2.0, alpha_conflict=0.5, alpha_los=0.25), seed=0)
    try:
        got = vec.config.rules.reward
        assert (got.alpha_v, got.alpha_conflict, got.alpha_los, got.nmac_penalty) == (2.0, 0.5, 0.25, 100.0)
    finally:
        vec.close()


def test_resume_without_checkpoint_says_what_to_do(tmp_path):
    res = _train(tmp_path / "empty", "--updates", "1", "--resume", timeout=60)
    assert res.returncode != 0
    assert "no checkpoint" in res.stderr and "without --resume" in res.stderr


def test_bad_arguments_exit_2(tmp_path):
    res = _train(tmp_path / "x", "--updates", "0", timeout=60)
    assert res.returncode == 2 and "--updates must be at least 1" in res.stderr
    res = _train(tmp_path / "x", "--alpha-conflict", "-1", timeout=60)
    assert res.returncode == 2 and "--alpha-conflict must be a finite number >= 0" in res.stderr


@pytest.mark.parametrize("argv, said", [
    (["--seed", "-1"], "--seed must be at least 0"),  # was a traceback from numpy's SeedSequence
    (["--seed", str(2**32)], "--seed must be at most 4294967295"),
    (["--threads", "100000"], "--threads must be at most 256"),  # was a segfault
    (["--envs", "1000000"], "--envs must be at most 1024"),  # was 7 GB in 40 s and no output
    (["--layers", "99"], "--layers must be at most 3"),  # was a 78 MB model
    (["--horizon", "100000"], "--horizon must be at most 86400"),
    (["--updates", "10000000"], "--updates must be at most 1000000"),
])
def test_flags_out_of_their_range_are_refused_in_one_line(argv, said, capsys):
    from marl_sa.rl.train import parse_args

    with pytest.raises(SystemExit) as exc:
        parse_args(["--backend", "fast", *argv])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and said in err and "Traceback" not in err


def test_help_states_the_ranges(capsys):
    from marl_sa.rl.train import parse_args

    with pytest.raises(SystemExit):
        parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for said in ("encoder layers, 1 to 3", "PPO updates, 1 to 1000000", "parallel environments, 1 to 1024",
                 "1 to 86400", "0 to 4294967295", "torch threads, 1 to 256", "memory available"):
        assert said in text, said


def test_a_run_that_cannot_fit_in_memory_is_refused_before_it_starts(monkeypatch, capsys):
    from marl_sa.rl import train

    assert train.available_memory_bytes() > 0
    with pytest.raises(SystemExit) as exc:  # within every flag's range, but terabytes of rollout
        train.parse_args(["--backend", "fast", "--envs", "1024", "--horizon", "86400"])
    assert exc.value.code == 2 and "lower --envs or --horizon" in capsys.readouterr().err
    monkeypatch.setattr(train, "available_memory_bytes", lambda: 2_000_000_000)
    with pytest.raises(SystemExit) as exc:
        train.parse_args(["--backend", "fast", "--envs", "64", "--horizon", "4096"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--envs 64 x --horizon 4096 needs up to" in err and "2.0 GB is available" in err
    assert train.parse_args(["--backend", "fast", "--envs", "1", "--horizon", "4096"]).envs == 1  # what fits


def _step(keys, terminated, truncated, values, rewards, final=None):
    n = len(keys)

    class B:  # the parts of types.Batch that Rollout.add reads
        ownship = np.zeros((n, OWNSHIP_DIM), np.float32)
        intruders = np.zeros((n, 0, INTRUDER_DIM), np.float32)
        mask = np.zeros((n, 0), bool)
        env_index = np.array([k[0] for k in keys])
        episode = np.array([k[1] for k in keys])
        callsigns = [k[2] for k in keys]

    return B, np.ones(n, np.int64), np.zeros(n, np.float32), np.asarray(values, np.float32), \
        np.asarray(rewards, float), np.asarray(terminated, bool), np.asarray(truncated, bool), final


def test_rollout_links_agents_and_bootstraps_only_survivors():
    """A terminates after step 0; B flies on past the rollout end (bootstrapped with its final value);
    C appears at step 1. gamma = lam = 1 makes the expected returns plain sums."""
    ro = Rollout()
    a, b, c = (0, 0, "A"), (0, 0, "B"), (0, 0, "C")
    ro.add(*_step([a, b], [True, False], [False, False], [5.0, 1.0], [-100.0, 1.0]))
    ro.add(*_step([b, c], [False, False], [False, False], [2.0, 3.0], [1.0, 2.0]))
    batch, stats = ro.build([b, c], np.array([10.0, 20.0]), PPOConfig(gamma=1.0, gae_lambda=1.0))
    returns = batch.returns.numpy()
    # rows: step 0 (A, B), step 1 (B, C)
    np.testing.assert_allclose(returns, [-100.0, 1.0 + 1.0 + 10.0, 1.0 + 10.0, 2.0 + 20.0])
    assert stats["nmacs"] == 0  # one aircraft at -100 is half a pair
    assert stats["transitions"] == 4


def test_rollout_counts_nmacs_from_the_engines_events():
    """nmacs: the rows an environment reports in an NMAC (VecStep.nmac), two aircraft a pair; a reward at the NMAC
    penalty without the event is no NMAC."""
    ro = Rollout()
    a, b, c = (0, 0, "A"), (0, 0, "B"), (0, 0, "C")
    ro.add(*_step([a, b, c], [True, True, False], [False] * 3, [0.0] * 3, [-100.0] * 3), nmac=[True, True, False])
    _, stats = ro.build([c], np.zeros(1), PPOConfig())
    assert stats["nmacs"] == 1


def test_rollout_bootstraps_a_time_limit_truncation_from_its_last_observation():
    ro = Rollout()
    a, b = (0, 0, "A"), (0, 0, "B")
    ro.add(*_step([a, b], [False, False], [True, False], [5.0, 1.0], [1.0, 1.0], final=[7.0]))
    batch, _ = ro.build([b], np.array([3.0]), PPOConfig(gamma=1.0, gae_lambda=1.0))
    np.testing.assert_allclose(batch.returns.numpy(), [1.0 + 7.0, 1.0 + 3.0])


def test_rollout_refuses_an_agent_that_vanishes():
    ro = Rollout()
    ro.add(*_step([(0, 0, "A")], [False], [False], [0.0], [1.0]))
    ro.add(*_step([(0, 0, "B")], [False], [False], [0.0], [1.0]))
    with pytest.raises(RuntimeError, match="vanished"):
        ro.build([(0, 0, "B")], np.zeros(1), PPOConfig())


def test_checkpoint_written_by_trainer_gives_the_plugins_actions(tmp_path):
    """The plugin acts greedily through policy_actions on a checkpoint; the trainer's model, argmax."""
    from marl_sa.deploy.advisor import NetworkAdvisor
    from marl_sa.rl.checkpoint import save_policy
    from marl_sa.rl.policy import PolicyConfig, make_policy

    torch.manual_seed(0)
    cfg = PolicyConfig()
    model = make_policy(cfg)
    save_policy(tmp_path / "p", model, cfg, {})
    advisor = NetworkAdvisor.load(tmp_path / "p")
    rng = np.random.default_rng(0)
    own = rng.normal(30, 10, (16, OWNSHIP_DIM)).astype(np.float32)
    intr = rng.normal(0, 5000, (16, 5, INTRUDER_DIM)).astype(np.float32)
    mask = rng.random((16, 5)) < 0.6

    class Tick:
        callsigns = tuple(f"X{k}" for k in range(16))
        ownship, intruders = own, intr

    Tick.mask = mask
    with torch.inference_mode():
        logits, _ = model(torch.from_numpy(own), torch.from_numpy(intr), torch.from_numpy(mask))
    np.testing.assert_array_equal(advisor.actions(Tick), logits.argmax(-1).numpy())


@pytest.mark.parametrize("argv, said", [
    (["--case", "zzz"], "--case"),
    (["--policy", "attention", "--layers", "3"], "attention baseline"),
    (["--clip", "-1"], "clip"),
    (["--lr", "nan"], "lr"),
    (["--max-grad-norm", "-5"], "max_grad_norm"),
    (["--ent-coef", "inf"], "ent_coef"),
    (["--adam-eps", "0"], "adam_eps"),
    (["--minibatch-size", "0"], "minibatch_size"),
    (["--gamma", "2"], "gamma"),
    (["--norm-adv", "flase"], "not a boolean"),
])
def test_bad_arguments_are_refused_before_anything_starts(argv, said, capsys):
    from marl_sa.rl.train import parse_args

    with pytest.raises(SystemExit) as exc:
        parse_args(argv)
    assert exc.value.code == 2 and said in capsys.readouterr().err


def test_booleans_and_zero_coefficients_parse():
    from marl_sa.rl.train import parse_args

    args = parse_args(["--norm-adv", "false", "--clip-vloss", "On", "--lr", "0", "--ent-coef", "0"])
    assert args.ppo.norm_adv is False and args.ppo.clip_vloss is True and args.ppo.lr == 0.0


@pytest.mark.slow
def test_a_run_is_not_overwritten_by_a_fresh_start_or_resumed_with_other_arguments(tmp_path):
    out = tmp_path / "run"
    base = ("--backend", "fast", "--updates", "1", "--seed", "5")
    res = _train(out, *base)
    assert res.returncode == 0, res.stderr[-3000:]
    files = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    refusals = [
        ((), "already holds a run"),  # a forgotten --resume
        (("--resume", "--envs", "2"), "was started with --envs 1 (this call: --envs 2)"),
        (("--resume", "--policy", "attention"), "--policy transformer"),
        (("--resume", "--gamma", "0.9"), "--gamma 0.99"),
    ]
    for extra, said in refusals:
        res = _train(out, *base, *extra, timeout=60)
        assert res.returncode != 0 and said in res.stderr, (extra, res.stderr[-2000:])
        assert "Traceback" not in res.stderr, res.stderr[-2000:]
        assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == files, extra
    # What may change between the parts of a run: the update count, the threads; what is not given comes from
    # the run (here the backend and the seed).
    res = _train(out, "--updates", "2", "--resume", "--threads", "2")
    assert res.returncode == 0, res.stderr[-3000:]
    assert [int(r["update"]) for r in _rows(out / "metrics.csv")] == [1, 2]
    cfg = json.loads((out / "config.json").read_text())
    assert (cfg["backend"], cfg["seed"], cfg["threads"]) == ("fast", 5, 2)
    from marl_sa.rl.train import parse_args

    assert parse_args(["--out", str(out), "--resume"]).updates == 2  # the run's length, not the default 200
    (tmp_path / "afile").write_text("")
    res = _train(tmp_path / "afile", *base, timeout=60)
    assert res.returncode != 0 and "is a file" in res.stderr and "Traceback" not in res.stderr


# ------------------------------------------------------------------------------------------ --config


def test_a_runs_own_config_json_trains_the_same_run(tmp_path):
    first, second = tmp_path / "first", tmp_path / "second"
    res = _train(first, "--backend", "fast", "--updates", "1", "--seed", "4", "--value-norm", "true",
                 "--critic-grad", "separate_clip", "--lookahead-s", "90")
    assert res.returncode == 0, res.stderr[-3000:]
    res = subprocess.run([sys.executable, "-m", "marl_sa.train", "--config", str(first / "config.json"),
                          "--out", str(second)], cwd=REPO, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    a, b = (json.loads((d / "config.json").read_text()) for d in (first, second))
    assert {**a, "out": None} == {**b, "out": None}
    assert b["ppo"]["value_norm"] is True and b["lookahead_s"] == 90.0 and b["seed"] == 4
    # The same seed and settings: the same first update.
    ra, rb = _rows(first / "metrics.csv")[0], _rows(second / "metrics.csv")[0]
    assert ra["lambda_return"] == rb["lambda_return"] and ra["transitions"] == rb["transitions"]


def test_config_values_lie_under_flags_and_network_widths_are_settable(tmp_path):
    from marl_sa.rl.train import parse_args

    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"ppo": {"lr": 0.01, "num_minibatches": 128}, "alpha_los": 2,
                               "policy_config": {"d_model": 64, "heads": 8}, "envs": 4}))
    args = parse_args(["--config", str(cfg), "--lr", "0.001"])
    assert args.ppo.lr == 0.001 and args.ppo.num_minibatches == 128 and args.alpha_los == 2.0 and args.envs == 4
    pcfg = args.policy_cfg()
    assert (pcfg.d_model, pcfg.heads, pcfg.ffn) == (64, 8, 512)


@pytest.mark.parametrize("content, said", [
    ({"d_model": 64}, "unknown key(s) d_model"),
    ({"ppo": {"lr": 0.01, "bogus": 1}}, "unknown key(s) ppo.bogus"),
    ({"ppo": {"lr": "fast"}}, "ppo.lr must be float"),
    ({"updates": 2.5}, "updates must be int"),
    ({"policy_config": {"kind": "attention"}}, "policy_config.kind is 'attention' but policy is 'transformer'"),
    ({"policy_config": {"heads": 7}}, "divisible by heads"),
    ({"backend": "gpu"}, "backend must be one of"),
    ({"resume": "yes"}, "resume must be true or false"),
    ({"ppo": {"critic_grad": "both"}}, "critic_grad must be one of"),
    ([1, 2], "a config is an object"),
])
def test_a_bad_config_is_refused_with_what_is_wrong(tmp_path, content, said, capsys):
    from marl_sa.rl.train import parse_args

    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps(content))
    with pytest.raises(SystemExit) as exc:
        parse_args(["--config", str(cfg)])
    assert exc.value.code == 2 and said in capsys.readouterr().err


def test_a_resumed_runs_config_json_starts_a_fresh_run_with_its_settings(tmp_path):
    """A resumed run's config.json says resume: true; given as --config it starts a new run, as the
    shipped checkpoints' READMEs tell users to."""
    first = tmp_path / "first"
    assert _train(first, "--backend", "fast", "--updates", "1", "--alpha-los", "2").returncode == 0
    res = _train(first, "--backend", "fast", "--updates", "2", "--resume", "--alpha-los", "2")
    assert res.returncode == 0, res.stderr[-3000:]
    cfg = json.loads((first / "config.json").read_text())
    assert cfg["resume"] is True and cfg["updates"] == 2
    second = tmp_path / "second"
    res = _train(second, "--config", str(first / "config.json"), "--updates", "1")
    assert res.returncode == 0 and "resuming" not in res.stderr, res.stderr[-3000:]
    again = json.loads((second / "config.json").read_text())
    assert again["resume"] is False and again["alpha_los"] == 2.0 and again["backend"] == "fast"


def test_resume_refuses_a_config_that_differs_from_the_run(tmp_path):
    out = tmp_path / "run"
    res = _train(out, "--backend", "fast", "--updates", "1")
    assert res.returncode == 0, res.stderr[-3000:]
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"ppo": {"value_norm": True}}))
    res = _train(out, "--resume", "--config", str(cfg), "--updates", "2", timeout=60)
    assert res.returncode != 0 and "--value-norm False" in res.stderr, res.stderr[-2000:]


def test_value_norm_and_lr_schedule_reach_the_run_and_survive_a_resume(tmp_path):
    out = tmp_path / "run"
    res = _train(out, "--backend", "fast", "--updates", "1", "--value-norm", "true", "--lr-schedule", "linear",
                 "--lr", "0.001")
    assert res.returncode == 0, res.stderr[-3000:]
    from marl_sa.rl import checkpoint

    state = checkpoint.read_training_state(out / "checkpoint_last")[1]
    assert state["value_norm"]["weight"] > 0.0  # the statistics of update 1 are kept for the resume
    res = _train(out, "--resume", "--updates", "3")
    assert res.returncode == 0, res.stderr[-3000:]
    rows = _rows(out / "metrics.csv")
    # Linear anneal over the run's updates: 1e-3 * (1 - u / 3) for u = 0, 1, 2.
    assert [round(float(r["lr"]), 7) for r in rows] == [0.001, round(0.001 * 2 / 3, 7), round(0.001 / 3, 7)]
    for r in rows:
        assert 0.0 <= float(r["hover_share"]) <= 1.0 and r["explained_variance"] != ""


def test_every_shipped_config_is_a_valid_config_file():
    from marl_sa.rl.train import parse_args

    configs = sorted((REPO / "experiments" / "configs").rglob("*.json"))
    assert any(p.name == "recipe.json" for p in configs)
    for path in configs:
        args = parse_args(["--config", str(path)])
        assert args.updates >= 1, path
    recipe = parse_args(["--config", str(REPO / "experiments" / "configs" / "recipe.json"), "--seed", "2"])
    assert recipe.ppo.value_norm and recipe.ppo.clip_vloss and recipe.seed == 2 and recipe.horizon == 4096
    assert recipe.ppo.num_minibatches == 128


def test_every_run_config_of_reproduce_trains_the_recipe():
    """The per-run configs (architecture x seed, and the signed variants) differ from the recipe only in
    policy, layers, seed and the one documented departure (with, in weights/, the A/B's reward weights):
    `experiments/reproduce.py` trains the recipe."""
    from marl_sa.rl.train import parse_args

    configs = REPO / "experiments" / "configs"
    recipe = parse_args(["--config", str(configs / "recipe.json")])
    runs = sorted(configs.rglob("*-s[0-9].json"))
    assert len(runs) == 17
    for path in runs:
        args = parse_args(["--config", str(path)])
        assert args.ppo == recipe.ppo, path
        assert (args.updates, args.envs, args.horizon, args.backend) == (200, 8, 4096, "fast"), path
        assert args.seed == int(path.stem[-1]), path
        assert args.signed_speed_deviation == (path.parent.name in ("variants", "weights")), path
        # weights/: issue 17's next A/B on top of the departure, the staged lineage's alpha_v 2 / alpha_conflict 0.25
        weights = (2.0, 0.25) if path.parent.name == "weights" else (recipe.alpha_v, recipe.alpha_conflict)
        assert (args.alpha_v, args.alpha_conflict, args.alpha_los, args.lookahead_s) == (
            *weights, recipe.alpha_los, recipe.lookahead_s), path


def test_reproduce_pools_the_seeds_of_a_configuration_into_one_column():
    import importlib.util

    spec = importlib.util.spec_from_file_location("reproduce", REPO / "experiments" / "reproduce.py")
    reproduce = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(reproduce)
    out = Path("runs/r")
    runs = [out / Path(p).stem for p in sorted((REPO / "experiments" / "configs").glob("*-s[0-9].json"))]
    columns, seeds = reproduce.columns_of(runs)
    assert seeds == ["0", "1", "2"]
    assert columns == [f"{n}=runs/r/{n}-s{{seed}}/policy.safetensors"
                       for n in ("attention", "transformer-1", "transformer-2", "transformer-3")]
    # Seeds that differ between configurations, or a run without one: a column per run.
    mixed = [out / "transformer-1-s0", out / "transformer-1-s1", out / "attention-s0"]
    assert reproduce.columns_of(mixed) == ([f"{r.name}={r}/policy.safetensors" for r in mixed], [])
    assert reproduce.columns_of([out / "mine"]) == (["mine=runs/r/mine/policy.safetensors"], [])


@pytest.mark.parametrize("config", sorted((REPO / "checkpoints").glob("*/config.json")), ids=lambda p: p.parent.name)
def test_every_shipped_checkpoints_config_json_is_a_config(config, tmp_path):
    from marl_sa.rl.train import parse_args

    args = parse_args(["--config", str(config), "--out", str(tmp_path / "run")])
    assert not args.resume and args.policy == json.loads(config.read_text())["policy"]


def test_a_run_moved_as_its_checkpoint_alone_resumes_with_every_row(tmp_path):
    """A run moves between machines as checkpoint_last.safetensors alone (`experiments/in-progress/`): in an
    empty folder it resumes, and writes config.json and metrics.csv anew from what the checkpoint carries."""
    first = tmp_path / "first"
    res = _train(first, "--updates", "1", "--backend", "fast", "--seed", "4", "--value-norm", "true")
    assert res.returncode == 0, res.stderr[-3000:]
    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "checkpoint_last.safetensors").write_bytes((first / "checkpoint_last.safetensors").read_bytes())
    res = subprocess.run([sys.executable, "-m", "marl_sa.train", "--out", str(moved), "--resume", "--updates", "2",
                          "--threads", "1"], cwd=REPO, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = _rows(moved / "metrics.csv")
    assert [int(r["update"]) for r in rows] == [1, 2]
    assert rows[0] == _rows(first / "metrics.csv")[0]
    started, resumed = (json.loads((d / "config.json").read_text()) for d in (first, moved))
    assert {k: v for k, v in resumed.items() if k not in ("resume", "updates", "out")} == {
        k: v for k, v in started.items() if k not in ("resume", "updates", "out")}


PARKED = sorted((REPO / "experiments" / "in-progress").glob("*/checkpoint_last.safetensors"))


@pytest.mark.parametrize("ckpt", PARKED, ids=lambda p: p.parent.name)
def test_every_parked_run_is_its_configs_run_and_loads_into_this_marl_sa(ckpt):
    """An unfinished run committed under experiments/in-progress/NAME is the run of experiments/configs/**/NAME.json,
    and this marl-sa can resume it: its arguments parse and its weights, Adam state and RNG load."""
    from marl_sa.rl.checkpoint import load_training_state, read_training_log
    from marl_sa.rl.policy import make_policy
    from marl_sa.rl.ppo import make_optimizer
    from marl_sa.rl.train import RUN_DEFINING, parse_args

    (config,) = (REPO / "experiments" / "configs").rglob(f"{ckpt.parent.name}.json")
    args = parse_args(["--out", str(ckpt.parent), "--resume"])
    wanted = parse_args(["--config", str(config)])
    for name in (*RUN_DEFINING, "updates"):
        assert getattr(args, name) == getattr(wanted, name), name
    model = make_policy(args.policy_cfg())
    _, extra = load_training_state(ckpt.with_suffix(""), model, make_optimizer(model, args.ppo),
                                   {"minibatch": torch.Generator()})
    assert 1 <= int(extra["update"]) < args.updates
    assert args.ppo.value_norm == ("value_norm" in extra)
    log = read_training_log(ckpt.with_suffix(""))
    assert log is not None and len(log) == 1 + int(extra["update"])  # the header and a row per update
