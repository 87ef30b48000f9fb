"""Checkpoints: round trips, atomic writes, and a CheckpointError with a useful message for each fault."""

import json

import numpy as np
import pytest
import torch

from marl_sa.rl.checkpoint import (
    CheckpointError,
    checkpoint_paths,
    export_policy,
    load_policy,
    load_training_state,
    main,
    read_training_log,
    read_training_state,
    save_policy,
    save_training_state,
)
from marl_sa.rl.policy import KINDS, PolicyConfig, make_policy
from marl_sa.rl.ppo import PPOConfig, RolloutBatch, make_optimizer, ppo_update

SMALL = {"d_model": 32, "ffn": 64, "heads": 4, "attn_hidden": 48}


def inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    counts = torch.tensor([0, 1, 3, 5])
    mask = torch.arange(5)[None] < counts[:, None]
    intruders = torch.randn(4, 5, 7, generator=g) * torch.tensor([9e3, 9e3, 1, 1, 1, 40, 40])
    ownship = torch.rand(4, 2, generator=g) * 50.0
    return ownship, intruders, mask


@pytest.mark.parametrize("kind", KINDS)
def test_policy_round_trip_gives_identical_outputs(tmp_path, kind):
    torch.manual_seed(0)
    cfg = PolicyConfig(kind=kind, layers=2, **SMALL)
    model = make_policy(cfg)
    save_policy(tmp_path / "run" / "policy", model, cfg, extra={"update": 7, "note": "x"})
    for name in ("policy", "policy.safetensors", "policy.json", "."):  # ".": the run's folder
        loaded, cfg2, extra = load_policy(tmp_path / "run" / name)
        assert cfg2 == cfg and extra == {"update": 7, "note": "x"}
        a, b = model(*inputs()), loaded(*inputs())
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    leftovers = [p.name for p in (tmp_path / "run").iterdir() if p.suffix == ".tmp"]
    assert not leftovers


def test_loading_does_not_move_the_global_rng(tmp_path):
    cfg = PolicyConfig(**SMALL)
    save_policy(tmp_path / "p", make_policy(cfg), cfg)
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    load_policy(tmp_path / "p")
    assert torch.equal(torch.rand(3), expected)


def test_paths_with_and_without_suffix():
    assert checkpoint_paths("a/b") == checkpoint_paths("a/b.json") == checkpoint_paths("a/b.safetensors")
    w, j = checkpoint_paths("runs/x.v2")
    assert w.name == "x.v2.safetensors" and j.name == "x.v2.json"


def saved(tmp_path, kind="transformer", layers=1):
    cfg = PolicyConfig(kind=kind, layers=layers, **SMALL)
    save_policy(tmp_path / "p", make_policy(cfg), cfg)
    return checkpoint_paths(tmp_path / "p")


def test_missing_checkpoint_says_how_to_get_one(tmp_path):
    with pytest.raises(CheckpointError, match=r"python -m marl_sa\.train.*none.*mvp"):
        load_policy(tmp_path / "nothing")


@pytest.mark.parametrize("which", [0, 1])
def test_half_a_checkpoint(tmp_path, which):
    paths = saved(tmp_path)
    paths[which].unlink()
    with pytest.raises(CheckpointError, match=f"{paths[which].name} is missing"):
        load_policy(tmp_path / "p")


def test_corrupt_tensor_file(tmp_path):
    weights, _ = saved(tmp_path)
    weights.write_bytes(b"\x00not a safetensors file at all" * 3)
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_policy(tmp_path / "p")


def test_tensor_file_from_another_save(tmp_path):
    weights, _ = saved(tmp_path)
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF  # one flipped bit in the last tensor: still parses
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="SHA-256 differs"):
        load_policy(tmp_path / "p")


@pytest.mark.parametrize(
    "text,match",
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "not a marl-sa checkpoint header"),
        (lambda saved: json.dumps(dict(saved, config={"kind": "lstm"})), "no valid config"),  # the hash matches
        (json.dumps({"format": "marl-sa-policy", "version": 99, "config": {}}), "version 99"),
    ],
)
def test_bad_json(tmp_path, text, match):
    _, header = saved(tmp_path)
    header.write_text(text(json.loads(header.read_text())) if callable(text) else text)
    with pytest.raises(CheckpointError, match=match):
        load_policy(tmp_path / "p")


def test_weights_of_another_architecture_name_the_keys(tmp_path):
    weights, header = saved(tmp_path, layers=1)
    other = PolicyConfig(layers=2, **SMALL)
    meta = json.loads(header.read_text())
    meta["config"] = other.to_dict()  # a JSON edited to claim two layers (hash still matches)
    header.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"missing keys: encoder\.1\.") as info:
        load_policy(tmp_path / "p")
    assert "another architecture" in str(info.value)

    saved(tmp_path, kind="attention")
    meta = json.loads(header.read_text())
    meta["config"] = PolicyConfig(kind="transformer", **SMALL).to_dict()
    header.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"unexpected keys: .*attn_key"):
        load_policy(tmp_path / "p")


def test_saving_a_model_under_the_wrong_config_is_refused(tmp_path):
    model = make_policy(PolicyConfig(layers=1, **SMALL))
    with pytest.raises(CheckpointError, match="missing keys"):
        save_policy(tmp_path / "p", model, PolicyConfig(layers=3, **SMALL))
    with pytest.raises(TypeError, match="JSON"):
        save_policy(tmp_path / "p", model, model.cfg, extra={"bad": object()})
    assert not list(tmp_path.iterdir())


def test_policy_and_training_state_are_not_confused(tmp_path):
    cfg = PolicyConfig(**SMALL)
    model = make_policy(cfg)
    optimizer = make_optimizer(model, PPOConfig())
    save_policy(tmp_path / "policy", model, cfg)
    save_training_state(tmp_path / "state", model, optimizer, cfg)
    with pytest.raises(CheckpointError, match="training state"):
        load_policy(tmp_path / "state")
    with pytest.raises(CheckpointError, match="is a policy"):
        load_training_state(tmp_path / "policy", model, optimizer)


def train_a_little(model, optimizer, generator):
    g = torch.Generator().manual_seed(0)
    n, k = 96, 4
    counts = torch.randint(0, k + 1, (n,), generator=g)
    mask = torch.arange(k)[None] < counts[:, None]
    batch = RolloutBatch(
        torch.rand(n, 2, generator=g) * 50,
        torch.randn(n, k, 7, generator=g) * 1000,
        mask,
        counts,
        torch.randint(0, 3, (n,), generator=g),
        torch.full((n,), -1.0986),
        torch.zeros(n),
        torch.randn(n, generator=g),
        torch.randn(n, generator=g),
    )
    ppo_update(model, optimizer, batch, PPOConfig(epochs=1, minibatch_size=32), generator)


def test_training_state_round_trip_is_exact(tmp_path):
    torch.manual_seed(0)
    cfg = PolicyConfig(**SMALL)
    model = make_policy(cfg)
    optimizer = make_optimizer(model, PPOConfig())
    shuffler = torch.Generator().manual_seed(3)
    train_a_little(model, optimizer, shuffler)
    np_rng = np.random.default_rng(11)
    np_rng.random(5)
    extra = {"update": 12, "np_rng": np_rng.bit_generator.state, "run": {"seed": 1}}
    save_training_state(tmp_path / "state", model, optimizer, cfg, extra, generators={"minibatch": shuffler})

    # What the original run does next ...
    expected_torch = torch.rand(4)
    expected_shuffle = torch.randperm(10, generator=shuffler)
    expected_np = np_rng.random(3)
    train_a_little(model, optimizer, shuffler)
    expected_weights = [p.detach().clone() for p in model.parameters()]

    # ... a fresh process resumes and does the same.
    torch.manual_seed(99)
    model2 = make_policy(cfg)
    optimizer2 = make_optimizer(model2, PPOConfig())
    shuffler2 = torch.Generator().manual_seed(0)
    cfg2, extra2 = load_training_state(tmp_path / "state", model2, optimizer2, generators={"minibatch": shuffler2})
    assert cfg2 == cfg and extra2["update"] == 12 and extra2["run"] == {"seed": 1}
    saved_opt = optimizer2.state_dict()
    assert saved_opt["param_groups"][0]["betas"] == (0.9, 0.999) and saved_opt["param_groups"][0]["eps"] == 1e-5
    np_rng2 = np.random.default_rng()
    np_rng2.bit_generator.state = extra2["np_rng"]
    assert torch.equal(torch.rand(4), expected_torch)
    assert torch.equal(torch.randperm(10, generator=shuffler2), expected_shuffle)
    assert np.array_equal(np_rng2.random(3), expected_np)
    train_a_little(model2, optimizer2, shuffler2)
    for a, b in zip(expected_weights, model2.parameters(), strict=True):
        assert torch.equal(a, b)


def test_training_state_optimizer_matches_exactly(tmp_path):
    torch.manual_seed(0)
    cfg = PolicyConfig(kind="attention", **SMALL)
    model = make_policy(cfg)
    optimizer = make_optimizer(model, PPOConfig())
    train_a_little(model, optimizer, torch.Generator().manual_seed(1))
    save_training_state(tmp_path / "s", model, optimizer, cfg)
    model2 = make_policy(cfg)
    optimizer2 = make_optimizer(model2, PPOConfig())
    load_training_state(tmp_path / "s.json", model2, optimizer2)
    a, b = optimizer.state_dict(), optimizer2.state_dict()
    assert a["param_groups"] == b["param_groups"]
    assert a["state"].keys() == b["state"].keys()
    for pid in a["state"]:
        for key, value in a["state"][pid].items():
            assert torch.equal(value, b["state"][pid][key]), (pid, key)
            assert value.dtype == b["state"][pid][key].dtype


def test_training_state_errors(tmp_path):
    cfg = PolicyConfig(**SMALL)
    model = make_policy(cfg)
    optimizer = make_optimizer(model, PPOConfig())
    with pytest.raises(CheckpointError, match="no training state"):
        load_training_state(tmp_path / "none", model, optimizer)
    save_training_state(tmp_path / "s", model, optimizer, cfg)
    other = make_policy(PolicyConfig(layers=2, **SMALL))
    with pytest.raises(CheckpointError, match="build the model with the saved config"):
        load_training_state(tmp_path / "s", other, make_optimizer(other, PPOConfig()))
    with pytest.raises(CheckpointError, match="SGD"):
        load_training_state(tmp_path / "s", model, torch.optim.SGD(model.parameters(), lr=0.1))
    with pytest.raises(CheckpointError, match="generators"):
        load_training_state(tmp_path / "s", model, optimizer, generators={"minibatch": torch.Generator()})


def test_export_gives_the_training_states_policy(tmp_path):
    cfg = PolicyConfig(**SMALL)
    model = make_policy(cfg)
    optimizer = make_optimizer(model, PPOConfig())
    generator = torch.Generator().manual_seed(1)
    train_a_little(model, optimizer, generator)
    save_training_state(tmp_path / "state", model, optimizer, cfg, {"update": 7}, {"minibatch": generator})
    assert main(["export", str(tmp_path / "state"), str(tmp_path / "policy-u7")]) == 0
    loaded, loaded_cfg, extra = load_policy(tmp_path / "policy-u7")
    assert loaded_cfg == cfg
    assert extra["update"] == 7 and extra["exported_from"].endswith("state.safetensors")
    model.eval()
    with torch.no_grad():
        for a, b in zip(model(*inputs()), loaded(*inputs()), strict=True):
            assert torch.equal(a, b)


def test_export_of_a_policy_or_nothing_says_what_is_wrong(tmp_path, capsys):
    cfg = PolicyConfig(**SMALL)
    save_policy(tmp_path / "policy", make_policy(cfg), cfg)
    with pytest.raises(CheckpointError, match="is a policy"):
        export_policy(tmp_path / "policy", tmp_path / "out")
    assert main(["export", str(tmp_path / "missing"), str(tmp_path / "out")]) == 2
    assert "no training state" in capsys.readouterr().err
    assert not (tmp_path / "out.json").exists()


def test_export_never_writes_over_a_training_state(tmp_path, capsys):
    cfg = PolicyConfig(**SMALL)
    model = make_policy(cfg)
    save_training_state(tmp_path / "state", model, make_optimizer(model, PPOConfig()), cfg, {"update": 3})
    before = (tmp_path / "state.safetensors").read_bytes()
    assert main(["export", str(tmp_path / "state"), str(tmp_path / "state")]) == 2
    assert "is a training state" in capsys.readouterr().err
    assert (tmp_path / "state.safetensors").read_bytes() == before
    (tmp_path / "afile").write_text("")
    assert main(["export", str(tmp_path / "state"), str(tmp_path / "afile" / "policy")]) == 2
    assert "cannot write" in capsys.readouterr().err


# ------------------------------------------------------------------------------- one commit point


def test_a_training_state_is_one_file_that_carries_its_header_and_log(tmp_path, capsys):
    cfg = PolicyConfig(**SMALL)
    model = make_policy(cfg)
    log = ["update,lr\r\n", "1,0.0003\r\n"]
    path = save_training_state(tmp_path / "state", model, make_optimizer(model, PPOConfig()), cfg, {"update": 1},
                               log=log)
    assert path == tmp_path / "state.safetensors"
    assert [p.name for p in tmp_path.iterdir()] == ["state.safetensors"]  # one file: one move commits it all
    assert read_training_log(tmp_path / "state") == log
    assert read_training_state(tmp_path / "state")[1] == {"update": 1}
    assert main(["show", str(tmp_path / "state")]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["format"] == "marl-sa-training-state" and shown["extra"] == {"update": 1} and shown["log"] == "2 lines"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF  # one flipped bit in the last tensor: still parses
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="damaged: its tensors do not match the SHA-256"):
        read_training_state(tmp_path / "state")


class Killed(BaseException):
    """Stands for a kill: nothing after it in the save runs (only its cleanup of a temporary file)."""


@pytest.mark.parametrize("when", ["before", "after"])
def test_a_save_stopped_at_any_file_operation_leaves_the_old_state_or_the_new(tmp_path, monkeypatch, when):
    """The issue's unresumable run: a save stopped between moving its tensors and its header left a pair
    whose hashes differ. Stopped at any open, sync, move or unlink, a save now leaves one state or the other."""
    import io
    import os

    cfg = PolicyConfig(**SMALL)
    torch.manual_seed(0)
    models = {u: make_policy(cfg) for u in (1, 2)}  # other weights in each save: a mix would show
    optimizers = {u: make_optimizer(m, PPOConfig()) for u, m in models.items()}
    path = tmp_path / "state"
    n = 0
    while True:
        n += 1
        save_training_state(path, models[1], optimizers[1], cfg, {"update": 1}, log=["a\n"])
        calls = [0]
        for module, name in ((os, "open"), (os, "replace"), (os, "fsync"), (os, "unlink"), (io, "open")):
            monkeypatch.setattr(module, name, _stopped_at(getattr(module, name), calls, n, when))
        try:
            save_training_state(path, models[2], optimizers[2], cfg, {"update": 2}, log=["a\n", "b\n"])
            finished = True
        except Killed:
            finished = False
        finally:
            monkeypatch.undo()
        loaded = make_policy(cfg)
        _, extra = load_training_state(path, loaded, make_optimizer(loaded, PPOConfig()))
        assert extra["update"] == 2 if finished else extra["update"] in (1, 2), n
        for a, b in zip(loaded.parameters(), models[extra["update"]].parameters(), strict=True):
            assert torch.equal(a, b), n
        assert read_training_log(path) == ["a\n", "b\n"][:extra["update"]]
        if finished:
            break
    assert n > 3  # it did stop the save at its opens, syncs and moves


def _stopped_at(real, calls: list, n: int, when: str):
    """`real`, raising Killed before or after the n-th call counted in `calls` (shared by every op)."""

    def stopped(*args, **kwargs):
        calls[0] += 1
        if calls[0] == n and when == "before":
            raise Killed
        result = real(*args, **kwargs)
        if calls[0] == n:
            raise Killed
        return result

    return stopped


def _legacy_pair(state_file):
    """Write the training state in `state_file` as the two files an older marl-sa wrote: (tensors, header)."""
    from hashlib import sha256

    from safetensors import safe_open
    from safetensors.torch import load_file
    from safetensors.torch import save as save_tensors

    with safe_open(state_file, "pt") as f:
        header = json.loads(f.metadata()["header"])
    data = save_tensors(load_file(state_file), metadata={"format": "marl-sa-training-state"})
    header["weights_sha256"] = sha256(data).hexdigest()
    return data, json.dumps(header)


def test_a_pair_saved_by_an_older_marl_sa_loads_even_when_killed_between_its_moves(tmp_path):
    cfg = PolicyConfig(**SMALL)
    model = make_policy(cfg)
    optimizer = make_optimizer(model, PPOConfig())
    for update in (1, 2):
        train_a_little(model, optimizer, torch.Generator().manual_seed(update))
        save_training_state(tmp_path / f"u{update}", model, optimizer, cfg, {"update": update})
    (old_tensors, old_header), (new_tensors, new_header) = (_legacy_pair(tmp_path / f"u{u}.safetensors")
                                                            for u in (1, 2))
    weights, header = checkpoint_paths(tmp_path / "state")
    weights.write_bytes(old_tensors)
    header.write_text(old_header)
    assert read_training_state(tmp_path / "state")[1]["update"] == 1
    # The older save's kill: the new tensors moved into place, the new header still in its temporary file.
    weights.write_bytes(new_tensors)
    with pytest.raises(CheckpointError, match="SHA-256 differs"):
        read_training_state(tmp_path / "state")
    pending = tmp_path / ".state.json.x1y2z3.tmp"
    pending.write_text(new_header)
    assert read_training_state(tmp_path / "state")[1]["update"] == 2
    load_training_state(tmp_path / "state", model, optimizer)
    # The next save is one file: the pair's header and its leftover are gone with it.
    save_training_state(tmp_path / "state", model, optimizer, cfg, {"update": 3})
    assert not header.exists() and not pending.exists()
    assert read_training_state(tmp_path / "state")[1]["update"] == 3
