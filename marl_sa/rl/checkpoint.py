"""Save and load policies and training state: safetensors tensors plus a JSON header; nothing is unpickled.

A policy named `PATH` is two files, `PATH.safetensors` (tensors) and `PATH.json` (config, extra data and the
SHA-256 of the tensor file). Either name, or `PATH` itself, is accepted wherever a path is. Each file is
written to a temporary name in the same folder and moved into place with `os.replace`, tensors first and
JSON last: a reader sees the old pair, the new pair, or (after a crash between the two moves) a pair whose
hash does not match, which it reports instead of loading.

A training state (`save_training_state` / `load_training_state`: weights, optimiser, RNG states and the
trainer's counters, for resuming) is one file, `PATH.safetensors`, with its JSON header inside the
safetensors metadata: its one `os.replace` is the save's commit point, so a kill at any instruction leaves
the previous state or the next one, never a mix. The header can carry the trainer's log rows, committed
with the state they belong to. Training states written as a pair by older marl-sa versions still load.
A training state's policy can be written out on its own while (or after) the run goes on:
``python -m marl_sa.checkpoint export runs/x/checkpoint_last runs/x/policy-u150``; ``show`` prints a
checkpoint's header. What can be read and checked without torch (the files, the headers, the SHA-256, the
tensors' layout) is `marl_sa.rl.policy_file`'s, and loading goes through it.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors
from torch import nn

import marl_sa
from marl_sa.rl.policy import ActorCritic, PolicyConfig, make_policy
from marl_sa.rl.policy_file import (
    FORMAT_VERSION,
    POLICY_FORMAT,
    STATE_FORMAT,
    CheckpointError,
    check_fit,
    checkpoint_name,
    checkpoint_paths,
    config_error,
    data_region,
    format_of,
    read_checked,
    run_policy,
    sha256,
    unreadable,
)

# ------------------------------------------------------------------------------------------ policy


def save_policy(
    path: str | os.PathLike, model: nn.Module, cfg: PolicyConfig, extra: dict | None = None
) -> tuple[Path, Path]:
    """Write `model`'s weights and `cfg` (plus the JSON-able `extra`) as a policy checkpoint."""
    state = _detached(model.state_dict())
    _check_fit(cfg, {k: tuple(v.shape) for k, v in state.items()}, "the model being saved")
    weights = save_tensors(state, metadata={"format": POLICY_FORMAT})
    header = _header(POLICY_FORMAT, cfg, extra, sha256(weights))
    return _write_pair(path, weights, header)


def load_policy(path: str | os.PathLike) -> tuple[ActorCritic, PolicyConfig, dict]:
    """(model in eval mode, its config, the extra dict saved with it) of a policy checkpoint, or of a run's
    folder (its ``policy.*``, as ``evaluate --policy`` takes one). Raises CheckpointError."""
    path = run_policy(path)
    tensors, header, cfg = _read(path, POLICY_FORMAT)
    _check_fit(cfg, {k: tuple(v.shape) for k, v in tensors.items()}, f"the weights in {checkpoint_name(path)}")
    with torch.random.fork_rng(devices=[]):  # building the model must not move the caller's RNG
        model = make_policy(cfg)
    model.load_state_dict(tensors, strict=True)
    return model.eval(), cfg, header.get("extra") or {}


# ---------------------------------------------------------------------------------- training state


def save_training_state(
    path: str | os.PathLike,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    cfg: PolicyConfig,
    extra: dict | None = None,
    generators: Mapping[str, torch.Generator] | None = None,
    log: Sequence[str] | None = None,
) -> Path:
    """Everything a resumed run needs: weights, optimiser state, the global torch RNG state and the
    states of the named `generators` (e.g. the minibatch shuffler) as tensors; the optimiser's scalars,
    `cfg`, `extra` (update counter, `numpy.random.Generator.bit_generator.state`, the run's config ...) and
    the `log` lines (the trainer's metrics.csv, header first: `read_training_log`) as JSON, all in one file
    moved into place at once. Returns the file's path."""
    state = _detached(model.state_dict())
    _check_fit(cfg, {k: tuple(v.shape) for k, v in state.items()}, "the model being saved")
    tensors = {f"model.{k}": v for k, v in state.items()}
    optim_json, optim_tensors = _split_optimizer(optimizer.state_dict())
    tensors.update(optim_tensors)
    tensors["rng.torch"] = torch.get_rng_state()
    for name, gen in (generators or {}).items():
        tensors[f"rng.generator.{name}"] = gen.get_state()
    header = _header(STATE_FORMAT, cfg, extra)
    header["optimizer"] = {"class": type(optimizer).__name__, **optim_json}
    header["generators"] = sorted(generators or {})
    if log is not None:
        header["log"] = list(log)
    weights_path, json_path = checkpoint_paths(path)
    weights_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(weights_path, _self_describing(tensors, STATE_FORMAT, header))
    # The pair an older marl-sa saved here, and its save's leftovers (which `read_checked` may have needed until
    # now), are superseded.
    if format_of(json_path) == STATE_FORMAT:
        json_path.unlink(missing_ok=True)
    discard_interrupted_writes(json_path)
    return weights_path


def load_training_state(
    path: str | os.PathLike,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    generators: Mapping[str, torch.Generator] | None = None,
) -> tuple[PolicyConfig, dict]:
    """Restore `model`, `optimizer`, the global torch RNG and the named `generators` in place from a
    training state; returns (config, extra). Raises CheckpointError (nothing is changed then)."""
    tensors, header, cfg = _read(path, STATE_FORMAT)
    name = checkpoint_name(path)
    model_cfg = getattr(model, "cfg", None)
    if isinstance(model_cfg, PolicyConfig) and model_cfg != cfg:
        raise CheckpointError(
            f"{name} was saved for the policy config {cfg.to_dict()}, but the model given has "
            f"{model_cfg.to_dict()}: build the model with the saved config (it is returned here and stored "
            "in the JSON file)."
        )
    weights = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    _check_fit(cfg, {k: tuple(v.shape) for k, v in weights.items()}, f"the weights in {name}")
    saved_optim = header.get("optimizer")
    if not isinstance(saved_optim, dict) or saved_optim.get("class") != type(optimizer).__name__:
        saved = saved_optim.get("class") if isinstance(saved_optim, dict) else None
        raise CheckpointError(
            f"{name} holds the state of a {saved} optimiser, not of the {type(optimizer).__name__} given: "
            "resume with the optimiser the run was started with."
        )
    optim_state = _join_optimizer(saved_optim, tensors, optimizer.state_dict())
    missing_gens = sorted(set(generators or {}) - set(header.get("generators", [])))
    if missing_gens:
        raise CheckpointError(
            f"{name} holds no state for the generators {missing_gens} (it has {header.get('generators')}): "
            "save them with save_training_state(..., generators=...)."
        )
    if "rng.torch" not in tensors:
        raise CheckpointError(f"{name} holds no torch RNG state ('rng.torch'): it is damaged; start afresh.")
    try:  # the optimiser first: it validates before it changes anything, and the weights already fit
        optimizer.load_state_dict(optim_state)
        model.load_state_dict(weights, strict=True)
    except (RuntimeError, ValueError, KeyError) as err:
        raise CheckpointError(
            f"{name} does not fit the model / optimiser given ({err}); resume with the same "
            "architecture and optimiser settings as the saved run."
        ) from err
    torch.set_rng_state(tensors["rng.torch"])
    for gen_name, gen in (generators or {}).items():
        gen.set_state(tensors[f"rng.generator.{gen_name}"])
    return cfg, header.get("extra") or {}


def read_training_state(path: str | os.PathLike) -> tuple[PolicyConfig, dict]:
    """The config and extra data (update counter, run arguments) of a training state, checked as
    `load_training_state` checks it, without loading it into anything. Raises CheckpointError."""
    _, header, cfg = _read(path, STATE_FORMAT)
    return cfg, header.get("extra") or {}


def read_training_log(path: str | os.PathLike) -> list[str] | None:
    """The log lines saved with a training state (`save_training_state(..., log=...)`), None where it has
    none (a state saved without a log, or by an older marl-sa). Raises CheckpointError."""
    log = _read(path, STATE_FORMAT)[1].get("log")
    if log is not None and not (isinstance(log, list) and all(isinstance(line, str) for line in log)):
        raise CheckpointError(f"{checkpoint_name(path)} holds a log that is not a list of lines: it is damaged; "
                              "start afresh.")
    return log


def export_policy(state_path: str | os.PathLike, out_path: str | os.PathLike) -> tuple[Path, Path]:
    """Write the weights of a training state as a policy checkpoint (what evaluation and the plugin load),
    with the state's extra data (update counter, run arguments) and ``exported_from``. Raises CheckpointError."""
    tensors, header, cfg = _read(state_path, STATE_FORMAT)
    weights = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    _check_fit(cfg, {k: tuple(v.shape) for k, v in weights.items()}, f"the weights in {checkpoint_name(state_path)}")
    if STATE_FORMAT in (format_of(p) for p in checkpoint_paths(out_path)):
        raise CheckpointError(f"{checkpoint_name(out_path)} is a training state: a policy written over it would "
                              "lose the run's optimiser and RNG state (no --resume). Give the policy another name.")
    extra = dict(header.get("extra") or {}, exported_from=str(checkpoint_paths(state_path)[0]))
    data = save_tensors(weights, metadata={"format": POLICY_FORMAT})
    return _write_pair(out_path, data, _header(POLICY_FORMAT, cfg, extra, sha256(data)))


def read_header(path: str | os.PathLike) -> dict:
    """The JSON header of a policy or a training state, checked as loading checks it. Raises CheckpointError."""
    weights_path, json_path = checkpoint_paths(path)
    fmt = format_of(weights_path) or format_of(json_path) or POLICY_FORMAT
    return _read(path, fmt if fmt in (POLICY_FORMAT, STATE_FORMAT) else POLICY_FORMAT)[1]


def discard_interrupted_writes(*files: str | os.PathLike) -> None:
    """Remove the temporary files that `atomic_write`s of `files` left where they were killed before their move
    into place. Only the one writer of those files may call it: another's save in flight would lose its file."""
    for file in map(Path, files):
        for tmp in file.parent.glob(f".{glob.escape(file.name)}.*.tmp"):
            tmp.unlink(missing_ok=True)


def _split_optimizer(state_dict: dict) -> tuple[dict, dict[str, torch.Tensor]]:
    """An optimiser state dict as (JSON part, named tensors): tensors go to safetensors, scalars to JSON."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, entries in state_dict["state"].items():
        for key, value in entries.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim.state.{pid}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[key] = value
    groups = []
    for i, group in enumerate(state_dict["param_groups"]):
        plain = {}
        for key, value in group.items():
            if isinstance(value, torch.Tensor):  # e.g. a tensor learning rate
                tensors[f"optim.group.{i}.{key}"] = value.detach().cpu().contiguous()
            else:
                plain[key] = list(value) if isinstance(value, tuple) else value
        groups.append(plain)
    return {"param_groups": groups, "state_scalars": scalars}, tensors


def _join_optimizer(saved: dict, tensors: dict[str, torch.Tensor], current: dict) -> dict:
    """Inverse of `_split_optimizer`; tuples (Adam's betas) come back as tuples, as the optimiser had them."""
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        if name.startswith("optim.state."):
            pid, key = name[len("optim.state.") :].split(".", 1)
            state.setdefault(int(pid), {})[key] = value
    for pid, entries in saved.get("state_scalars", {}).items():
        state.setdefault(int(pid), {}).update(entries)
    groups = []
    for i, group in enumerate(saved.get("param_groups", [])):
        like = current["param_groups"][i] if i < len(current["param_groups"]) else {}
        restored = {k: tuple(v) if isinstance(like.get(k), tuple) else v for k, v in group.items()}
        prefix = f"optim.group.{i}."
        restored.update({k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)})
        groups.append(restored)
    return {"state": state, "param_groups": groups}


# --------------------------------------------------------------------------------------- internals


def _detached(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    # clone: safetensors refuses tensors that share storage
    return {k: v.detach().cpu().contiguous().clone() for k, v in state.items()}


def _header(fmt: str, cfg: PolicyConfig, extra: dict | None, weights_sha256: str | None = None) -> dict[str, Any]:
    header = {
        "format": fmt,
        "version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "extra": extra or {},
        "weights_sha256": weights_sha256,
        "marl_sa_version": marl_sa.__version__,
        "torch_version": torch.__version__,
    }
    try:
        json.dumps(header)
    except (TypeError, ValueError) as err:
        raise TypeError(f"checkpoint extra must be JSON-serialisable (plain dicts, lists, numbers): {err}") from err
    return header


def _self_describing(tensors: dict[str, torch.Tensor], fmt: str, header: dict) -> bytes:
    """Safetensors bytes that carry `header` (with the SHA-256 of their tensor data) in their metadata."""
    plain = save_tensors(tensors, metadata={"format": fmt})
    header = dict(header, weights_sha256=sha256(data_region(plain)))
    return save_tensors(tensors, metadata={"format": fmt, "header": json.dumps(header)})


def _write_pair(path: str | os.PathLike, weights: bytes, header: dict) -> tuple[Path, Path]:
    weights_path, json_path = checkpoint_paths(path)
    weights_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(weights_path, weights)
    atomic_write(json_path, (json.dumps(header, indent=2) + "\n").encode())
    return weights_path, json_path


def atomic_write(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` so that a reader, or a kill at any instruction, sees the old file or the new one
    (a temporary file in the same folder, synced, then moved into place)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read(path: str | os.PathLike, fmt: str) -> tuple[dict[str, torch.Tensor], dict, PolicyConfig]:
    """(tensors, header, config) of a checkpoint of format `fmt`: a self-describing file, or a pair."""
    checked = read_checked(path, fmt)
    try:
        cfg = PolicyConfig.from_dict(checked.header["config"])
    except (TypeError, ValueError) as err:
        raise config_error(checked.where, err) from err
    try:
        tensors = load_tensors(checked.data)
    except Exception as err:  # safetensors raises its own SafetensorError, and others on odd bytes
        raise unreadable(checkpoint_paths(path)[0], err) from err
    return tensors, checked.header, cfg


def _check_fit(cfg: PolicyConfig, shapes: dict[str, tuple[int, ...]], what: str) -> None:
    """Raise CheckpointError naming the keys where `shapes` differs from what `cfg` builds."""
    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        expected = {k: tuple(v.shape) for k, v in make_policy(cfg).state_dict().items()}
    check_fit(cfg.to_dict(), expected, shapes, what)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m marl_sa.checkpoint", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    exp = sub.add_parser("export", help="write a training state's weights as a policy checkpoint")
    exp.add_argument("state", help="training state, e.g. runs/transformer-1-s0/checkpoint_last")
    exp.add_argument("out", help="policy checkpoint to write, e.g. runs/transformer-1-s0/policy-u150")
    show = sub.add_parser("show", help="print a policy's or a training state's header (config, extra data) as JSON")
    show.add_argument("checkpoint", help="e.g. runs/transformer-1-s0/checkpoint_last")
    args = parser.parse_args(argv)
    try:
        if args.command == "show":
            header = read_header(args.checkpoint)
            if "log" in header:  # the run's metrics.csv rows: a count says enough here
                header["log"] = f"{len(header['log'])} lines"
            print(json.dumps(header, indent=2))
            return 0
        weights, _ = export_policy(args.state, args.out)
    except CheckpointError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # OUT under a file, a folder one cannot write to
        if err.filename is None:
            raise
        print(f"error: cannot write {err.filename}: {err.strerror}: give an OUT you can write to", file=sys.stderr)
        return 2
    print(weights)
    return 0


if __name__ == "__main__":
    sys.exit(main())
