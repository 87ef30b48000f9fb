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
checkpoint's header.
"""

from __future__ import annotations

import argparse
import glob
import hashlib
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
from marl_sa.policy import ActorCritic, PolicyConfig, make_policy

POLICY_FORMAT = "marl-sa-policy"
STATE_FORMAT = "marl-sa-training-state"
FORMAT_VERSION = 1
_TRAIN_HINT = "train one with `python -m marl_sa.train`, or use the `none` / `mvp` baselines instead"


class CheckpointError(Exception):
    """A checkpoint could not be loaded (or saved); the message says what was wrong and what to do."""


def checkpoint_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """(tensor file, JSON file) of a checkpoint named with or without its suffix."""
    base = Path(path)
    if base.suffix in (".safetensors", ".json"):
        base = base.with_suffix("")
    return base.with_name(base.name + ".safetensors"), base.with_name(base.name + ".json")


# ------------------------------------------------------------------------------------------ policy


def save_policy(
    path: str | os.PathLike, model: nn.Module, cfg: PolicyConfig, extra: dict | None = None
) -> tuple[Path, Path]:
    """Write `model`'s weights and `cfg` (plus the JSON-able `extra`) as a policy checkpoint."""
    state = _detached(model.state_dict())
    _check_fit(cfg, {k: tuple(v.shape) for k, v in state.items()}, "the model being saved")
    weights = save_tensors(state, metadata={"format": POLICY_FORMAT})
    header = _header(POLICY_FORMAT, cfg, extra, _sha256(weights))
    return _write_pair(path, weights, header)


def load_policy(path: str | os.PathLike) -> tuple[ActorCritic, PolicyConfig, dict]:
    """(model in eval mode, its config, the extra dict saved with it). Raises CheckpointError."""
    tensors, header, cfg = _read(path, POLICY_FORMAT)
    _check_fit(cfg, {k: tuple(v.shape) for k, v in tensors.items()}, f"the weights in {_name(path)}")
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
    # The pair an older marl-sa saved here, and its save's leftovers (which `_read_pair` may have needed until
    # now), are superseded.
    if _format_of(json_path) == STATE_FORMAT:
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
    name = _name(path)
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
        raise CheckpointError(f"{_name(path)} holds a log that is not a list of lines: it is damaged; start afresh.")
    return log


def export_policy(state_path: str | os.PathLike, out_path: str | os.PathLike) -> tuple[Path, Path]:
    """Write the weights of a training state as a policy checkpoint (what evaluation and the plugin load),
    with the state's extra data (update counter, run arguments) and ``exported_from``. Raises CheckpointError."""
    tensors, header, cfg = _read(state_path, STATE_FORMAT)
    weights = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    _check_fit(cfg, {k: tuple(v.shape) for k, v in weights.items()}, f"the weights in {_name(state_path)}")
    if STATE_FORMAT in (_format_of(p) for p in checkpoint_paths(out_path)):
        raise CheckpointError(f"{_name(out_path)} is a training state: a policy written over it would lose the "
                              "run's optimiser and RNG state (no --resume). Give the policy another name.")
    extra = dict(header.get("extra") or {}, exported_from=str(checkpoint_paths(state_path)[0]))
    data = save_tensors(weights, metadata={"format": POLICY_FORMAT})
    return _write_pair(out_path, data, _header(POLICY_FORMAT, cfg, extra, _sha256(data)))


def read_header(path: str | os.PathLike) -> dict:
    """The JSON header of a policy or a training state, checked as loading checks it. Raises CheckpointError."""
    weights_path, json_path = checkpoint_paths(path)
    fmt = _format_of(weights_path) or _format_of(json_path) or POLICY_FORMAT
    return _read(path, fmt if fmt in (POLICY_FORMAT, STATE_FORMAT) else POLICY_FORMAT)[1]


def discard_interrupted_writes(*files: str | os.PathLike) -> None:
    """Remove the temporary files that `atomic_write`s of `files` left where they were killed before their move
    into place. Only the one writer of those files may call it: another's save in flight would lose its file."""
    for file in map(Path, files):
        for tmp in file.parent.glob(f".{glob.escape(file.name)}.*.tmp"):
            tmp.unlink(missing_ok=True)


def _format_of(path: Path) -> str | None:
    """The 'format' a checkpoint file declares: a JSON header's, or a safetensors file's metadata; None where the
    file is missing or neither."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) == 8 and int.from_bytes(head, "little") <= _MAX_HEADER_BYTES:  # not the start of a JSON
                head += f.read(int.from_bytes(head, "little"))
                meta = _safetensors_metadata(head)
                if meta is not None:
                    return meta.get("format")
            head += f.read()
    except OSError:
        return None
    try:
        header = json.loads(head)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    return header.get("format") if isinstance(header, dict) else None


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


def _name(path: str | os.PathLike) -> str:
    return str(checkpoint_paths(path)[0].with_suffix(""))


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


def _sha256(data) -> str:
    return hashlib.sha256(data).hexdigest()


# A safetensors file: an 8-byte little-endian length, that many bytes of JSON (tensor offsets and the
# string-valued "__metadata__"), then the tensor data, whose bytes do not depend on the metadata.
_MAX_HEADER_BYTES = 100_000_000  # safetensors' own limit


def _data_region(data) -> memoryview:
    return memoryview(data)[8 + int.from_bytes(data[:8], "little"):]


def _safetensors_metadata(data) -> dict | None:
    """The "__metadata__" of safetensors bytes (or of their first bytes, header included); None where they do
    not start with a safetensors header."""
    if len(data) < 8:
        return None
    n = int.from_bytes(data[:8], "little")
    if n > min(len(data) - 8, _MAX_HEADER_BYTES):
        return None
    try:
        head = json.loads(bytes(data[8:8 + n]))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(head, dict):
        return None
    meta = head.get("__metadata__")
    return meta if isinstance(meta, dict) else {}


def _self_describing(tensors: dict[str, torch.Tensor], fmt: str, header: dict) -> bytes:
    """Safetensors bytes that carry `header` (with the SHA-256 of their tensor data) in their metadata."""
    plain = save_tensors(tensors, metadata={"format": fmt})
    header = dict(header, weights_sha256=_sha256(_data_region(plain)))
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
    weights_path, json_path = checkpoint_paths(path)
    try:
        data = weights_path.read_bytes()
    except FileNotFoundError:
        data = None
    meta = _safetensors_metadata(data) if data is not None else None
    if meta is None or "header" not in meta:
        return _read_pair(path, fmt, data)
    try:
        header = json.loads(meta["header"])
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{weights_path} holds a header that is not valid JSON ({err}): the file is "
                              f"damaged. Restore it, or {_TRAIN_HINT}.") from err
    cfg = _checked_header(header, weights_path, _name(path), fmt)
    tensors = _tensors(data, weights_path)
    if header.get("weights_sha256") != _sha256(_data_region(data)):
        raise CheckpointError(f"{weights_path} is damaged: its tensors do not match the SHA-256 saved in it. "
                              f"Restore it from a copy, or {_TRAIN_HINT}.")
    return tensors, header, cfg


def _read_pair(path: str | os.PathLike, fmt: str, data: bytes | None) -> tuple[dict[str, torch.Tensor], dict,
                                                                              PolicyConfig]:
    weights_path, json_path = checkpoint_paths(path)
    name = _name(path)
    what = "policy checkpoint" if fmt == POLICY_FORMAT else "training state"
    if data is None and not json_path.exists():
        hint = _TRAIN_HINT if fmt == POLICY_FORMAT else "check the path, or start the run afresh"
        raise CheckpointError(f"no {what} at {name}: neither {weights_path} nor {json_path} exists; {hint}.")
    for present, missing in ((weights_path, json_path), (json_path, weights_path)):
        if not missing.exists():
            raise CheckpointError(
                f"{missing} is missing ({present} exists): a checkpoint is the two files together. Copy the "
                f"missing one from where {present.name} came from, or {_TRAIN_HINT}."
            )
    try:
        header = json.loads(json_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(
            f"{json_path} is not valid JSON ({err}): the file is damaged. Restore it, or {_TRAIN_HINT}."
        ) from err
    cfg = _checked_header(header, json_path, name, fmt)
    tensors = _tensors(data, weights_path)
    digest = _sha256(data)
    if header.get("weights_sha256") != digest:
        # A pair killed between its two moves (a policy, or a training state of an older marl-sa): the new
        # header may be complete in its temporary file.
        for tmp in sorted(json_path.parent.glob(f".{glob.escape(json_path.name)}.*.tmp")):
            try:
                pending = json.loads(tmp.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                continue
            if isinstance(pending, dict) and pending.get("weights_sha256") == digest:
                return tensors, pending, _checked_header(pending, tmp, name, fmt)
        raise CheckpointError(
            f"{weights_path} does not match {json_path} (SHA-256 differs): the two files come from different "
            "saves (an interrupted save or a copy of only one of them) or the tensors were modified. "
            "Copy both files from the same save."
        )
    return tensors, header, cfg


def _checked_header(header, where: Path, name: str, fmt: str) -> PolicyConfig:
    """The config of a checkpoint header of format `fmt`; raises CheckpointError saying what is wrong."""
    what = "policy checkpoint" if fmt == POLICY_FORMAT else "training state"
    if not isinstance(header, dict) or "format" not in header:
        raise CheckpointError(f"{where} is JSON but not a marl-sa checkpoint header (no 'format' key).")
    if header["format"] != fmt:
        other = {POLICY_FORMAT: "a policy", STATE_FORMAT: "a training state (for resuming a run)"}
        raise CheckpointError(
            f"{name} is {other.get(header['format'], repr(header['format']))}, not a {what}: "
            + (
                "point to the policy checkpoint saved beside it."
                if fmt == POLICY_FORMAT
                else "resume from the training state the trainer saved, not from a policy."
            )
        )
    if header.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{where} has checkpoint format version {header.get('version')!r}; this marl-sa reads "
            f"version {FORMAT_VERSION}. Use the marl-sa version that wrote it (marl_sa_version in the file)."
        )
    try:
        return PolicyConfig.from_dict(header["config"])
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{where} holds no valid config: {err}. Restore it or retrain.") from err


def _tensors(data: bytes, weights_path: Path) -> dict[str, torch.Tensor]:
    try:
        return load_tensors(data)
    except Exception as err:  # safetensors raises its own SafetensorError, and others on odd bytes
        raise CheckpointError(
            f"{weights_path} is not a readable safetensors file ({err}): it is damaged or of another "
            f"format. Restore it, or {_TRAIN_HINT}."
        ) from err


def _check_fit(cfg: PolicyConfig, shapes: dict[str, tuple[int, ...]], what: str) -> None:
    """Raise CheckpointError naming the keys where `shapes` differs from what `cfg` builds."""
    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        expected = {k: tuple(v.shape) for k, v in make_policy(cfg).state_dict().items()}
    missing = sorted(set(expected) - set(shapes))
    unexpected = sorted(set(shapes) - set(expected))
    wrong = [
        f"{k}: {shapes[k]} vs {expected[k]}" for k in sorted(set(shapes) & set(expected)) if shapes[k] != expected[k]
    ]
    if missing or unexpected or wrong:
        parts = []
        for label, items in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", wrong)):
            if items:
                shown = ", ".join(items[:8]) + (f" and {len(items) - 8} more" if len(items) > 8 else "")
                parts.append(f"{label}: {shown}")
        raise CheckpointError(
            f"{what} and the config disagree (kind={cfg.kind}, layers={cfg.layers}, d_model={cfg.d_model}, "
            f"ffn={cfg.ffn}, heads={cfg.heads}); {'; '.join(parts)}. They belong to another architecture: "
            "load them with the config they were saved with."
        )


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
