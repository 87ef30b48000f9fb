"""The trainer's --device (cpu, cuda, auto) and its TensorBoard layout (CleanRL's charts/ and losses/ over
env-seconds, the hyperparameters as text); the fast evaluation's device keyword."""

import csv
import json

import numpy as np
import pytest
import torch

from marl_sa.core import airspace
from marl_sa.rl import train
from marl_sa.rl.checkpoint import load_policy
from marl_sa.rl.policy import PolicyConfig, make_policy, policy_actions, resolve_device

CUDA = torch.cuda.is_available()
# What a run's numbers are, without its wall times.
TIMED = {"env_steps_per_s", "rollout_s", "update_s"}


def _tiny(out, *extra: str):
    """A one-update fast-backend run in this process (no interpreter start: a few seconds)."""
    args = train.parse_args(["--backend", "fast", "--envs", "1", "--horizon", "16", "--updates", "1",
                             "--threads", "1", "--seed", "2", "--out", str(out), *extra])
    train.train(args)
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in r.items() if k not in TIMED} for r in rows]


def _weights(out):
    return load_policy(out / "policy")[0].state_dict()


@pytest.mark.parametrize("device", ["cpu", pytest.param("auto", marks=pytest.mark.skipif(
    CUDA, reason="auto is cuda here, whose numbers differ from the CPU's"))])
def test_device_cpu_and_auto_train_the_default_run(tmp_path, device):
    default = _tiny(tmp_path / "default")
    chosen = _tiny(tmp_path / device, "--device", device)
    assert chosen == default
    a, b = _weights(tmp_path / "default"), _weights(tmp_path / device)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((tmp_path / device / "config.json").read_text())["device"] == device


@pytest.mark.skipif(CUDA, reason="this machine has CUDA")
def test_cuda_without_cuda_is_one_line_and_exit_2(tmp_path, capsys):
    for argv in (["--device", "cuda"], ["--config", str(tmp_path / "c.json")]):
        (tmp_path / "c.json").write_text(json.dumps({"device": "cuda"}))
        with pytest.raises(SystemExit) as exc:
            train.parse_args(["--backend", "fast", *argv])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and "Traceback" not in err
        assert err.splitlines()[-1].startswith("python -m marl_sa.train: error: --device: cuda asked for, but torch")
    (tmp_path / "c.json").write_text(json.dumps({"device": "tpu"}))
    with pytest.raises(SystemExit) as exc:
        train.parse_args(["--backend", "fast", "--config", str(tmp_path / "c.json")])
    assert exc.value.code == 2 and "device must be one of cpu, cuda, auto" in capsys.readouterr().err


def test_the_device_is_a_runtime_choice_a_run_resumes_on_another(tmp_path, capsys):
    out = tmp_path / "run"
    _tiny(out)
    rows = _tiny(out, "--resume", "--updates", "2", "--device", "auto")
    assert [r["update"] for r in rows] == ["1", "2"]
    with pytest.raises(SystemExit):
        train.parse_args(["--help"])
    assert "resumed on another device" in " ".join(capsys.readouterr().out.split())


def test_tensorboard_is_cleanrls_layout_over_env_seconds_with_the_hyperparameters(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    _tiny(out, "--updates", "2")
    with open(out / "metrics.csv") as f:
        assert f.readline().rstrip("\r\n").split(",") == list(train.METRIC_COLUMNS)  # metrics.csv as it was
        f.seek(0)
        rows = list(csv.DictReader(f))
    events = EventAccumulator(str(out / "tb"))
    events.Reload()
    scalars = set(events.Tags()["scalars"])
    assert scalars == {*train.TB_TAGS.values(), train.TB_SPS}
    assert {tag.split("/")[0] for tag in scalars} == {"charts", "losses"}
    assert set(train.TB_TAGS) == set(train.METRIC_COLUMNS) - {"update", "env_steps"}  # every column has a tag
    for tag in ("charts/learning_rate", "losses/policy_loss", "charts/nmacs"):
        assert [e.step for e in events.Scalars(tag)] == [16, 32] == [int(r["env_steps"]) for r in rows]
    column = {tag: key for key, tag in train.TB_TAGS.items()}
    for tag in ("charts/learning_rate", "losses/entropy", "losses/clipfrac", "charts/lambda_return"):
        logged = [e.value for e in events.Scalars(tag)]
        assert logged == pytest.approx([float(r[column[tag]]) for r in rows], rel=1e-5), tag
    (text,) = events.Tensors("hyperparameters/text_summary")
    table = text.tensor_proto.string_val[0].decode()
    assert text.step == 0 and table.startswith("|param|value|\n|-|-|\n")
    for cell in ("|seed|2|", "|envs|1|", "|device|cpu|", "|device (resolved)|cpu|", "|ppo.lr|0.0003|",
                 "|policy_config.d_model|128|", "|lookahead_s|120.0|"):
        assert cell in table.splitlines(), cell


def test_a_resumed_run_logs_its_hyperparameters_at_the_env_seconds_it_resumes_from(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    _tiny(out)
    _tiny(out, "--resume", "--updates", "2")
    events = EventAccumulator(str(out / "tb"))
    events.Reload()
    # Each part of the run writes its own event file; the reader's order among files of the same second is not
    # the order they were written in.
    assert sorted(e.step for e in events.Tensors("hyperparameters/text_summary")) == [0, 16]
    assert sorted(e.step for e in events.Scalars("losses/value_loss")) == [16, 32]


def test_a_resume_hides_what_an_earlier_part_logged_beyond_the_checkpoint(tmp_path):
    # A part killed after logging past its last committed update: the resumed part logs that update again,
    # and TensorBoard shows it once.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter

    out = tmp_path / "run"
    _tiny(out)
    stray = SummaryWriter(str(out / "tb"))
    stray.add_scalar("losses/value_loss", 1e9, 32)
    stray.close()
    _tiny(out, "--resume", "--updates", "2")
    events = EventAccumulator(str(out / "tb"))
    events.Reload()
    logged = [(e.step, e.value) for e in events.Scalars("losses/value_loss")]
    assert sorted(step for step, _ in logged) == [16, 32] and 1e9 not in [v for _, v in logged]


def test_the_hyperparameter_table_keeps_a_bar_in_a_value_in_its_cell():
    table = train.hyperparameters_markdown({"out": "runs/a|b", "ppo": {"lr": 0.1}}, torch.device("cpu"))
    assert table.splitlines()[2:] == [r"|out|runs/a\|b|", "|ppo.lr|0.1|", "|device (resolved)|cpu|"]


@pytest.mark.skipif(CUDA, reason="this machine has CUDA")
def test_resolve_device():
    assert resolve_device("cpu") == resolve_device("auto") == torch.device("cpu")
    with pytest.raises(ValueError, match="cuda asked for"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="device must be one of"):
        resolve_device("gpu")


def test_sampled_actions_are_the_networks_own_draws():
    torch.manual_seed(0)
    model = make_policy(PolicyConfig(d_model=16, ffn=32, heads=2)).eval()
    rng = np.random.default_rng(0)
    own = rng.normal(size=(5, 2)).astype(np.float32) * 10
    intr = rng.normal(size=(5, 3, 7)).astype(np.float32) * 1000
    mask = rng.random((5, 3)) < 0.7
    drawn = policy_actions(model, own, intr, mask, deterministic=False, generator=torch.Generator().manual_seed(4))
    with torch.inference_mode():
        act = model.act(torch.from_numpy(own), torch.from_numpy(intr), torch.from_numpy(mask),
                        generator=torch.Generator().manual_seed(4))[0]
    assert drawn.tolist() == act.tolist()


def test_the_fast_evaluation_takes_a_device():
    from marl_sa.evaluation.fast import fly

    torch.manual_seed(0)
    model = make_policy(PolicyConfig()).eval()
    plans = [airspace.plan_episode("a", 0, 0)]
    kwargs = dict(case="a", stop_in_los=False, limit_s=lambda plan: 60.0)
    rows = fly(model, plans, **kwargs)
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in fly(model, plans, device="cpu", **kwargs)] == \
        [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]
    if not CUDA:
        with pytest.raises(ValueError, match="cuda asked for"):
            fly(model, plans, device="cuda", **kwargs)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_a_run_trained_on_cuda_resumes_and_loads_on_the_cpu(tmp_path):
    out = tmp_path / "run"
    _tiny(out, "--device", "cuda")
    rows = _tiny(out, "--resume", "--updates", "2", "--device", "cpu")
    assert [r["update"] for r in rows] == ["1", "2"]
    model = load_policy(out / "policy")[0]
    assert {p.device.type for p in model.parameters()} == {"cpu"}
