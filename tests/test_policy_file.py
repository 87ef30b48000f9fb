"""marl_sa.rl.policy_file: a checkpoint checked without torch says what the loader would say, and its table of
shapes is the network's."""

import itertools
import json

import pytest
import torch

from marl_sa.rl import policy_file
from marl_sa.rl.checkpoint import CheckpointError, checkpoint_paths, load_policy, save_policy, save_training_state
from marl_sa.rl.policy import KINDS, PolicyConfig, make_policy
from marl_sa.rl.ppo import PPOConfig, make_optimizer

from .conftest import REPO, run_script

SMALL = {"d_model": 32, "ffn": 64, "heads": 4, "attn_hidden": 48}


@pytest.mark.parametrize("kind,layers,d_model,ffn,n_actions,attn_hidden",
                         [(k, *v) for k, v in itertools.product(KINDS, [(1, 128, 512, 3, 256), (2, 32, 64, 5, 48),
                                                                        (3, 16, 8, 1, 7)])])
def test_the_table_of_shapes_is_the_networks(kind, layers, d_model, ffn, n_actions, attn_hidden):
    cfg = PolicyConfig(kind=kind, layers=layers, d_model=d_model, ffn=ffn, heads=4, n_actions=n_actions,
                       attn_hidden=attn_hidden)
    with torch.device("meta"):
        built = {k: tuple(v.shape) for k, v in make_policy(cfg).state_dict().items()}
    assert policy_file.expected_shapes(cfg.to_dict()) == built


def test_configs_it_cannot_read_are_left_to_the_loader():
    good = PolicyConfig(**SMALL).to_dict()
    for bad in ({}, {"kind": "lstm"}, dict(good, kind="lstm"), dict(good, d_model="32"), dict(good, layers=0),
                dict(good, layers=True), dict(good, layers=10**9), dict(good, ffn=None)):
        assert policy_file.expected_shapes(bad) is None, bad


def saved_policy(tmp_path, **kw):
    cfg = PolicyConfig(**{**SMALL, **kw})
    save_policy(tmp_path / "p", make_policy(cfg), cfg)
    return checkpoint_paths(tmp_path / "p")


def refusals(tmp_path):
    """(name, path) of a broken policy per fault, each in its own folder."""
    out = []

    def case(name, damage):
        folder = tmp_path / name
        folder.mkdir()
        weights, header = saved_policy(folder)
        damage(weights, header)
        out.append((name, str(weights)))

    def truncate(weights, _):
        weights.write_bytes(weights.read_bytes()[:-100])

    def flip(weights, _):
        data = bytearray(weights.read_bytes())
        data[-1] ^= 0xFF  # still parses: only the hash can tell
        weights.write_bytes(bytes(data))

    def bad_json(_, header):
        header.write_text(header.read_text()[:-10])

    def other_layers(_, header):
        meta = json.loads(header.read_text())
        meta["config"]["layers"] = 2  # the hash still matches: only the shapes can tell
        header.write_text(json.dumps(meta))

    def garbage(weights, header):
        weights.write_text("not a checkpoint")
        header.unlink()

    for name, damage in (("truncated", truncate), ("hash", flip), ("json", bad_json), ("shapes", other_layers),
                         ("garbage", garbage)):
        case(name, damage)
    return out


SAYS = {"truncated": "is not a readable safetensors file (its header describes",
        "hash": "SHA-256 differs", "json": "is not valid JSON", "shapes": "missing keys: encoder.1.",
        "garbage": "p.json is missing"}


def test_each_fault_is_refused_with_what_the_loader_says(tmp_path):
    for name, path in refusals(tmp_path):
        with pytest.raises(CheckpointError) as checked:
            policy_file.check_policy(path)
        with pytest.raises(CheckpointError) as loaded:
            load_policy(path)
        assert SAYS[name] in str(checked.value), (name, str(checked.value))
        assert str(checked.value) == str(loaded.value), name


def test_good_policies_pass_and_a_training_state_is_no_policy(tmp_path):
    for kind in KINDS:
        (tmp_path / kind).mkdir()
        weights, _ = saved_policy(tmp_path / kind, kind=kind)
        assert policy_file.check_policy(weights)["config"]["kind"] == kind
    assert policy_file.check_policy(REPO / "checkpoints" / "transformer-1" / "policy.safetensors")
    cfg = PolicyConfig(**SMALL)
    model = make_policy(cfg)
    save_training_state(tmp_path / "state", model, make_optimizer(model, PPOConfig()), cfg)
    with pytest.raises(CheckpointError, match="is a training state"):
        policy_file.check_policy(tmp_path / "state")


def test_the_layout_of_the_tensors_is_checked_as_safetensors_does(tmp_path):
    weights, _ = saved_policy(tmp_path)
    data = weights.read_bytes()
    assert policy_file.tensor_shapes(data, weights)["base_token"] == (32,)
    n = int.from_bytes(data[:8], "little")
    head = json.loads(data[8:8 + n])
    for damage, says in ((lambda h: h["base_token"].update(dtype="F33"), "'base_token' is described as"),
                         (lambda h: h["base_token"].update(shape=[33]), "'base_token' is described as"),
                         (lambda h: h.pop("base_token"), "starts at byte")):
        bad = json.loads(json.dumps(head))
        damage(bad)
        text = json.dumps(bad).encode()
        with pytest.raises(CheckpointError, match=says):
            policy_file.tensor_shapes(len(text).to_bytes(8, "little") + text + data[8 + n:], weights)
    with pytest.raises(CheckpointError, match="file holds"):
        policy_file.tensor_shapes(data + b"\0" * 4, weights)
    with pytest.raises(CheckpointError, match="no safetensors header"):
        policy_file.tensor_shapes(b"\xff" * 16, weights)


def test_the_module_needs_no_torch():
    args = {"modules": ["marl_sa.rl.policy_file", "marl_sa.evaluation.cli"], "watch": ["torch"]}
    assert run_script("loaded_modules", cwd=REPO, args=args, timeout_s=60)["main"]["loaded"] == []


@pytest.mark.parametrize(
    ("path", "name"),
    [
        ("runs/transformer-1-s0/policy.safetensors", "transformer-1-s0"),
        ("runs/transformer-1-s0/policy", "transformer-1-s0"),
        ("runs/transformer-1-s0/checkpoint_last.json", "transformer-1-s0"),
        ("runs/transformer-1-s0/policy-u150.safetensors", "policy-u150"),
        ("mine", "mine"),
    ],
)
def test_a_runs_own_files_go_by_the_runs_name_and_any_other_file_by_its_own(path, name):
    assert policy_file.run_name(path) == name
