"""A checkpoint file read and checked without torch: its header, its JSON, the SHA-256 of its weights and their
shapes, all from bytes. A process that only needs to know whether a policy will load (the evaluation's parent,
before any BlueSky starts) asks `check_policy`; `marl_sa.rl.checkpoint` loads through the same functions.

A policy ``PATH`` is ``PATH.safetensors`` (tensors) beside ``PATH.json`` (config, extra data and the SHA-256 of
the tensor file); a training state is one ``PATH.safetensors`` whose safetensors metadata carries that header,
with the SHA-256 of its tensor data. See `marl_sa.rl.checkpoint` for how they are written.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM

POLICY_FORMAT = "marl-sa-policy"
STATE_FORMAT = "marl-sa-training-state"
FORMAT_VERSION = 1
# A training run's folder holds its policy as policy.safetensors / .json and its training state as
# checkpoint_last.safetensors / .json (python -m marl_sa.train).
RUN_POLICY_NAME = "policy"
RUN_STATE_NAME = "checkpoint_last"
TRAIN_HINT = "train one with `python -m marl_sa.train`, or use the `none` / `mvp` baselines instead"

# A safetensors file: an 8-byte little-endian length, that many bytes of JSON (each tensor's dtype, shape and byte
# offsets in the data, and the string-valued "__metadata__"), then the tensor data, whose bytes do not depend on
# the metadata.
MAX_HEADER_BYTES = 100_000_000  # safetensors' own limit
DTYPE_BYTES = {"BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
               "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8}


class CheckpointError(Exception):
    """A checkpoint could not be loaded (or saved); the message says what was wrong and what to do."""


class CheckedFile(NamedTuple):
    """A checkpoint that passed `read_checked`."""

    data: bytes  # the tensor file, whole
    header: dict  # its marl-sa header: format, version, config (a dict), extra, weights_sha256, ...
    where: Path  # the file the header was read from, for messages
    shapes: dict[str, tuple[int, ...]]  # tensor name -> shape, from the safetensors header


def checkpoint_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """(tensor file, JSON file) of a checkpoint named with or without its suffix."""
    base = Path(path)
    if base.suffix in (".safetensors", ".json"):
        base = base.with_suffix("")
    return base.with_name(base.name + ".safetensors"), base.with_name(base.name + ".json")


def run_policy(path: str | os.PathLike) -> Path:
    """The policy checkpoint a path names: a run's folder names the ``policy.*`` the trainer writes in it."""
    path = Path(path)
    return path / RUN_POLICY_NAME if path.is_dir() else path


def run_name(path: str | os.PathLike) -> str:
    """What a checkpoint is called: its run's folder name for a run's own policy or training state
    (runs/transformer-1-s0/policy.safetensors -> transformer-1-s0), else the file's own name."""
    stem = checkpoint_paths(path)[0].with_suffix("")
    return stem.parent.name if stem.name in (RUN_POLICY_NAME, RUN_STATE_NAME) else stem.name


def checkpoint_name(path: str | os.PathLike) -> str:
    return str(checkpoint_paths(path)[0].with_suffix(""))


def sha256(data) -> str:
    return hashlib.sha256(data).hexdigest()


def data_region(data) -> memoryview:
    """The tensor data of safetensors bytes: what the SHA-256 of a self-describing file covers."""
    return memoryview(data)[8 + int.from_bytes(data[:8], "little"):]


def safetensors_header(data) -> dict | None:
    """The JSON header of safetensors bytes (or of their first bytes, header included); None where they do not
    start with one."""
    if len(data) < 8:
        return None
    n = int.from_bytes(data[:8], "little")
    if n > min(len(data) - 8, MAX_HEADER_BYTES):
        return None
    try:
        head = json.loads(bytes(data[8:8 + n]))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    return head if isinstance(head, dict) else None


def safetensors_metadata(data) -> dict | None:
    """The "__metadata__" of safetensors bytes ({} where it has none); None where they do not start with a
    safetensors header."""
    head = safetensors_header(data)
    if head is None:
        return None
    meta = head.get("__metadata__")
    return meta if isinstance(meta, dict) else {}


def format_of(path: Path) -> str | None:
    """The 'format' a checkpoint file declares: a JSON header's, or a safetensors file's metadata; None where the
    file is missing or neither."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) == 8 and int.from_bytes(head, "little") <= MAX_HEADER_BYTES:  # not the start of a JSON
                head += f.read(int.from_bytes(head, "little"))
                meta = safetensors_metadata(head)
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


def unreadable(weights_path: Path, why: object) -> CheckpointError:
    return CheckpointError(f"{weights_path} is not a readable safetensors file ({why}): it is damaged or of another "
                           f"format. Restore it, or {TRAIN_HINT}.")


def tensor_shapes(data: bytes, weights_path: Path) -> dict[str, tuple[int, ...]]:
    """The shape of each tensor in safetensors ``data``, from its JSON header, checked as safetensors checks it
    before loading: known dtypes, each tensor's bytes as many as its shape needs, laid end to end, and the data
    exactly as long as they are (a truncated or padded file is refused). Raises CheckpointError."""
    head = safetensors_header(data)
    if head is None:
        raise unreadable(weights_path, "no safetensors header: its first 8 bytes are not the length of a JSON "
                                       "header within the file")
    region = len(data_region(data))
    spans = []
    for name, entry in head.items():
        if name == "__metadata__":
            continue
        try:
            dtype, shape, (start, end) = entry["dtype"], entry["shape"], entry["data_offsets"]
            ok = (dtype in DTYPE_BYTES and all(type(v) is int and v >= 0 for v in (*shape, start, end))
                  and end - start == DTYPE_BYTES[dtype] * _product(shape))
        except (TypeError, KeyError, ValueError):
            ok = False
        if not ok:
            raise unreadable(weights_path, f"tensor {name!r} is described as {_clip(entry)}")
        spans.append((start, end, name, tuple(shape)))
    spans.sort()
    at = 0
    for start, end, name, _ in spans:
        if start != at:
            raise unreadable(weights_path, f"tensor {name!r} starts at byte {start} of the data, not {at}")
        at = end
    if at != region:
        raise unreadable(weights_path, f"its header describes {at} bytes of tensor data, the file holds {region}"
                                       + (" (truncated?)" if region < at else ""))
    return {name: shape for _, _, name, shape in spans}


def _product(shape) -> int:
    n = 1
    for v in shape:
        n *= v
    return n


def _clip(value, n: int = 80) -> str:
    text = json.dumps(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def config_error(where: Path, why: object) -> CheckpointError:
    return CheckpointError(f"{where} holds no valid config: {why}. Restore it or retrain.")


def checked_header(header, where: Path, name: str, fmt: str) -> dict:
    """The config (a dict) of a checkpoint header of format ``fmt``; raises CheckpointError saying what is wrong.
    What the config holds is for `marl_sa.rl.policy.PolicyConfig` to judge."""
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
    if not isinstance(header.get("config"), dict):
        raise config_error(where, "no 'config' object" if "config" not in header else "'config' is no object")
    return header["config"]


def read_checked(path: str | os.PathLike, fmt: str) -> CheckedFile:
    """A checkpoint of format ``fmt`` (a self-describing file, or a pair), its header and the layout of its tensors
    checked, and its SHA-256. Raises CheckpointError."""
    weights_path, _ = checkpoint_paths(path)
    try:
        data = weights_path.read_bytes()
    except FileNotFoundError:
        data = None
    meta = safetensors_metadata(data) if data is not None else None
    if data is None or meta is None or "header" not in meta:
        return _read_pair(path, fmt, data)
    try:
        header = json.loads(meta["header"])
    except (TypeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{weights_path} holds a header that is not valid JSON ({err}): the file is "
                              f"damaged. Restore it, or {TRAIN_HINT}.") from err
    checked_header(header, weights_path, checkpoint_name(path), fmt)
    shapes = tensor_shapes(data, weights_path)
    if header.get("weights_sha256") != sha256(data_region(data)):
        raise CheckpointError(f"{weights_path} is damaged: its tensors do not match the SHA-256 saved in it. "
                              f"Restore it from a copy, or {TRAIN_HINT}.")
    return CheckedFile(data, header, weights_path, shapes)


def _read_pair(path: str | os.PathLike, fmt: str, data: bytes | None) -> CheckedFile:
    weights_path, json_path = checkpoint_paths(path)
    name = checkpoint_name(path)
    what = "policy checkpoint" if fmt == POLICY_FORMAT else "training state"
    if data is None and not json_path.exists():
        hint = TRAIN_HINT if fmt == POLICY_FORMAT else "check the path, or start the run afresh"
        raise CheckpointError(f"no {what} at {name}: neither {weights_path} nor {json_path} exists; {hint}.")
    for present, missing in ((weights_path, json_path), (json_path, weights_path)):
        if not missing.exists():
            raise CheckpointError(
                f"{missing} is missing ({present} exists): a checkpoint is the two files together. Copy the "
                f"missing one from where {present.name} came from, or {TRAIN_HINT}."
            )
    try:
        header = json.loads(json_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(
            f"{json_path} is not valid JSON ({err}): the file is damaged. Restore it, or {TRAIN_HINT}."
        ) from err
    checked_header(header, json_path, name, fmt)
    assert data is not None  # weights_path exists: the loop above raised otherwise
    shapes = tensor_shapes(data, weights_path)
    digest = sha256(data)
    if header.get("weights_sha256") != digest:
        # A pair killed between its two moves (a policy, or a training state of an older marl-sa): the new
        # header may be complete in its temporary file.
        for tmp in sorted(json_path.parent.glob(f".{glob.escape(json_path.name)}.*.tmp")):
            try:
                pending = json.loads(tmp.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                continue
            if isinstance(pending, dict) and pending.get("weights_sha256") == digest:
                checked_header(pending, tmp, name, fmt)
                return CheckedFile(data, pending, tmp, shapes)
        raise CheckpointError(
            f"{weights_path} does not match {json_path} (SHA-256 differs): the two files come from different "
            "saves (an interrupted save or a copy of only one of them) or the tensors were modified. "
            "Copy both files from the same save."
        )
    return CheckedFile(data, header, json_path, shapes)


# -------------------------------------------------------------------------------------- shapes


TABLE_LAYERS_MAX = 1000  # far beyond the paper's 1 to 3: a config claiming more is left to the loader to judge


def expected_shapes(config: Mapping[str, Any]) -> dict[str, tuple[int, ...]] | None:
    """The tensor shapes, by name, of `marl_sa.rl.policy`'s network for ``config`` (a PolicyConfig as a dict), without
    building it; None for a config it cannot read. tests/test_policy_file.py holds it to ``make_policy``'s."""
    try:
        kind, d, n_actions = config["kind"], config["d_model"], config["n_actions"]
        sizes = [d, n_actions, *((config["layers"], config["ffn"]) if kind == "transformer" else ()),
                 *((config["attn_hidden"],) if kind == "attention" else ())]
    except (KeyError, TypeError):
        return None
    if not all(type(v) is int and v > 0 for v in sizes) or kind not in ("transformer", "attention"):
        return None

    def linear(name: str, n_in: int, n_out: int, bias: bool = True) -> dict[str, tuple[int, ...]]:
        return {f"{name}.weight": (n_out, n_in), **({f"{name}.bias": (n_out,)} if bias else {})}

    def norm(name: str, n: int) -> dict[str, tuple[int, ...]]:
        return {f"{name}.weight": (n,), f"{name}.bias": (n,)}

    if kind == "transformer":
        layers, ffn = config["layers"], config["ffn"]
        if layers > TABLE_LAYERS_MAX:
            return None
        shapes = {"base_token": (d,), **linear("cls_proj", d + OWNSHIP_DIM, d), **norm("cls_norm", d),
                  **linear("intruder_proj", INTRUDER_DIM, d), **norm("intruder_norm", d)}
        for i in range(layers):
            shapes |= {**linear(f"encoder.{i}.attn_in", d, 3 * d), **linear(f"encoder.{i}.attn_out", d, d),
                       **norm(f"encoder.{i}.norm1", d), **linear(f"encoder.{i}.ff_in", d, ffn),
                       **linear(f"encoder.{i}.ff_out", ffn, d), **norm(f"encoder.{i}.norm2", d)}
        width = d
    else:
        width = config["attn_hidden"]
        shapes = {**linear("ownship_enc.0", OWNSHIP_DIM, d), **linear("ownship_enc.2", d, d),
                  **linear("intruder_enc.0", INTRUDER_DIM, d), **linear("intruder_enc.2", d, d),
                  **linear("attn_query", d, d, bias=False), **linear("attn_key", d, d),
                  **linear("attn_score", d, 1, bias=False), **linear("trunk.0", 2 * d, width),
                  **linear("trunk.2", width, width)}
    return shapes | linear("policy_head", width, n_actions) | linear("value_head", width, 1)


def check_fit(config: Mapping[str, Any], expected: Mapping[str, tuple[int, ...]],
              shapes: Mapping[str, tuple[int, ...]], what: str) -> None:
    """Raise CheckpointError naming the keys where ``shapes`` (of the tensors in ``what``) differ from the
    ``expected`` ones of the network that ``config`` builds."""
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
        described = ", ".join(f"{k}={config.get(k)}" for k in ("kind", "layers", "d_model", "ffn", "heads"))
        raise CheckpointError(
            f"{what} and the config disagree ({described}); {'; '.join(parts)}. They belong to another "
            "architecture: load them with the config they were saved with."
        )


def check_policy(path: str | os.PathLike) -> dict:
    """The header of the policy checkpoint at ``path``, after every check that needs no torch: the files, the
    header and its JSON, the layout of the tensors, their SHA-256 and, for a config read here, their shapes.
    Raises CheckpointError with what `marl_sa.rl.checkpoint.load_policy` would say."""
    checked = read_checked(path, POLICY_FORMAT)
    expected = expected_shapes(checked.header["config"])
    if expected is not None:
        check_fit(checked.header["config"], expected, checked.shapes, f"the weights in {checkpoint_name(path)}")
    return checked.header
