"""``python -m marl_sa.train``: PPO on the training sector, read top to bottom (CleanRL style).

Each update: collect ``horizon`` simulated seconds from each of ``envs`` environments with the policy
batched over every agent of every environment, compute GAE per agent trajectory (terminal aircraft are
not bootstrapped, aircraft still flying at the end of the rollout are), then ``epochs`` passes of
clipped PPO over shuffled minibatches. Writes ``config.json``, ``metrics.csv`` (one row per update),
TensorBoard events under ``tb/`` (CleanRL's layout: ``charts/`` and ``losses/`` tags over env-seconds, the
hyperparameters as a text table), ``checkpoint_last.safetensors`` (every update, in one atomic move:
weights, optimiser, RNG and the metrics rows so far) and ``policy.safetensors`` + ``policy.json`` at the
end. ``--resume`` continues from ``checkpoint_last``, with metrics.csv rewritten to the rows of its
updates: a run killed at any point resumes with every update's row once. Ctrl-C or SIGTERM stops the
run: the update in progress is dropped, and the policy of the last completed update is written as
``policy.*`` (the same weights as ``checkpoint_last``), so a run stopped early is evaluated like a finished
one and can still be resumed.
An environment worker that dies stops the run the same way, with exit code 1.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch

from marl_sa.core import airspace
from marl_sa.core.episode import EpisodeRules
from marl_sa.core.metrics import HOVER_CAS_MPS, adherent
from marl_sa.core.obs_spec import INTRUDER_DIM, Intruder, Ownship
from marl_sa.core.reward import DEFAULT_REWARD_CONFIG
from marl_sa.envs.types import Batch, EnvConfig, WorkerError
from marl_sa.rl import checkpoint
from marl_sa.rl.policy import DEVICES, KINDS, PolicyConfig, act_on_logits, compile_encoder, make_policy, resolve_device
from marl_sa.rl.policy_file import RUN_POLICY_NAME, RUN_STATE_NAME
from marl_sa.rl.ppo import PPOConfig, RolloutBatch, ValueNormalizer, gae, make_optimizer, ppo_update

BACKENDS = ("bluesky", "fast")
REWARD_WEIGHTS = ("alpha_v", "alpha_conflict", "alpha_los")  # the RewardConfig weights a run may set
REWARD_FIELDS = (*REWARD_WEIGHTS, "lookahead_s")  # and the look-ahead L
METRIC_COLUMNS = (
    "update", "env_steps", "transitions", "lambda_return", "mean_reward", "entropy", "policy_loss",
    "value_loss", "approx_kl", "clip_fraction", "episodes", "nmacs", "los_s", "speed_adherence",
    "env_steps_per_s", "rollout_s", "update_s", "hover_share", "explained_variance", "grad_norm", "lr",
)
# The TensorBoard tag of each metrics column but the steps, grouped as CleanRL groups them: what the rollout
# saw and the run's pace under charts/, the PPO update's statistics under losses/. Their step is env_steps.
TB_TAGS = {
    "lambda_return": "charts/lambda_return", "mean_reward": "charts/mean_reward", "episodes": "charts/episodes",
    "nmacs": "charts/nmacs", "los_s": "charts/los_s", "speed_adherence": "charts/speed_adherence",
    "hover_share": "charts/hover_share", "transitions": "charts/transitions", "lr": "charts/learning_rate",
    "env_steps_per_s": "charts/rollout_SPS", "rollout_s": "charts/rollout_s", "update_s": "charts/update_s",
    "policy_loss": "losses/policy_loss", "value_loss": "losses/value_loss", "entropy": "losses/entropy",
    "approx_kl": "losses/approx_kl", "clip_fraction": "losses/clipfrac",
    "explained_variance": "losses/explained_variance", "grad_norm": "losses/grad_norm",
}
# And env-seconds per second of the whole update, rollout and PPO, as CleanRL's SPS counts them.
TB_SPS = "charts/SPS"
# What a resumed run must be given as it was started with: the rest (updates, threads, compile, where env 0
# runs, the device) may change between the parts of a run.
RUN_DEFINING = ("policy", "layers", "envs", "horizon", "seed", "backend", "case", "signed_speed_deviation",
                *REWARD_FIELDS, "ppo", "policy_config")
# The ranges of the integer flags (inclusive): wide around the paper's values (1-3 layers, 8 envs, 4096 s), narrow
# enough that a typo is refused at once rather than met as a traceback, a crash or hours of swapping. Whether
# a run fits in memory is checked apart (`memory_needed_bytes`).
LIMITS = {
    "layers": (1, 3),  # the paper's encoder depths
    "updates": (1, 1_000_000),
    "envs": (1, 1024),
    "horizon": (1, 86_400),  # a simulated day per environment and update
    "seed": (0, 2**32 - 1),  # numpy's SeedSequence takes no negative seed
    "threads": (1, 256),  # more than the cores never helped; 100000 crashed torch's thread pool
}
# The memory check's model, rounded up from measured sizes (docs/performance.md): a rollout row (one agent, one
# second) holds its intruder features twice (as observed, then padded into the batch) and fixed keys and scalars.
ROW_FIXED_BYTES = 320
# Per environment besides the rollout: a BlueSky worker process, or the fast backend's share of its arrays.
ENV_BYTES = {"bluesky": 300_000_000, "fast": 64_000}
BASE_BYTES = 500_000_000  # the trainer with torch, at its smallest


@dataclass
class Args:
    """Every knob of a run; the defaults are the paper's (Table hyperparameters)."""

    policy: str = "transformer"  # transformer (the paper's) or attention (Brittain & Wei baseline)
    layers: int = 1  # encoder layers of the transformer
    updates: int = 200  # PPO updates
    envs: int = 8  # parallel environments
    horizon: int = 4096  # simulated seconds per environment per update
    seed: int = 0
    out: str = "runs/transformer-1"
    resume: bool = False
    backend: str = "bluesky"  # bluesky (the real simulator, one process per env) or fast (NumPy)
    case: str = "training"  # the airspace trained on
    # BlueSky backend: environment 0 in the trainer's process (auto: when the environments are no more than the
    # cores, where it is faster, docs/performance.md; no: every environment in a worker, each with a step timeout).
    env_in_process: str = "auto"
    threads: int = 1  # torch threads: BlueSky's env workers share the cores (ppo.py says when 2 pay)
    compile: bool = False  # torch.compile the transformer's encoder layers (policy.compile_encoder)
    # Where the network runs (policy.DEVICES; auto: cuda where torch sees a GPU). The CPU by default: a same-seed
    # run repeats bit for bit there, on any machine.
    device: str = "cpu"
    signed_speed_deviation: bool = False  # the policy sees cas - desired, not the paper's |cas - desired|
    init_from: str | None = None  # start from this policy's weights (a fresh optimiser), not at random
    ray: str | None = None  # the environments in Ray actors: "" a local Ray, else the cluster's address
    # The reward weights the paper leaves open (alpha_conflict, alpha_los; alpha_v = 1 is implied by its returns).
    alpha_v: float = DEFAULT_REWARD_CONFIG.alpha_v
    alpha_conflict: float = DEFAULT_REWARD_CONFIG.alpha_conflict
    alpha_los: float = DEFAULT_REWARD_CONFIG.alpha_los
    lookahead_s: float = DEFAULT_REWARD_CONFIG.lookahead_s  # L, the conflict look-ahead (the paper gives none)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    # The network's other PolicyConfig fields (d_model, ffn, heads, ...; kind, layers and the ownship feature
    # are the fields above), as given in a config file's "policy_config"; the paper's widths when empty.
    policy_config: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ppo"] = asdict(self.ppo)
        return d

    def policy_cfg(self) -> PolicyConfig:
        return PolicyConfig(kind=self.policy, layers=self.layers, signed_speed_deviation=self.signed_speed_deviation,
                            **self.policy_config)


# The PolicyConfig fields that Args holds under names of its own.
_POLICY_FIELDS_IN_ARGS = {"kind": "policy", "layers": "layers", "signed_speed_deviation": "signed_speed_deviation"}


def load_config(path: str) -> dict:
    """The settings of a JSON config file (``--config``), checked key by key: a dict of Args field names to
    values, "ppo" a dict of PPOConfig fields, "policy_config" a dict of PolicyConfig fields. Any subset may
    be given; a run's own config.json is such a file. Its "resume" records how that run was last started and
    is not applied: whether this call resumes is the command line's --resume. Raises ValueError saying what
    is wrong."""
    try:
        data = json.loads(Path(path).read_text())
    except OSError as err:
        raise ValueError(f"cannot read {path}: {err.strerror}") from err
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not JSON: {err}") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path} holds a JSON {type(data).__name__}; a config is an object of settings")
    defaults = Args()
    known = {f.name for f in fields(Args)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {', '.join(unknown)}; a config's keys are {', '.join(sorted(known))}")
    if not isinstance(data.get("resume", False), bool):
        raise ValueError(f"{path}: resume must be true or false, got {data['resume']!r}")
    settings: dict = {}
    for name, value in data.items():
        if name == "ppo":
            settings["ppo"] = _checked_section(path, "ppo", value, asdict(PPOConfig()))
        elif name == "policy_config":
            cfg = _checked_section(path, "policy_config", value, PolicyConfig().to_dict())
            for key, arg in _POLICY_FIELDS_IN_ARGS.items():
                if key in cfg:
                    own = data.get(arg, getattr(defaults, arg))
                    if cfg[key] != own:
                        raise ValueError(f"{path}: policy_config.{key} is {cfg[key]!r} but {arg} is {own!r}: give one")
                    del cfg[key]
            settings["policy_config"] = cfg
        elif name != "resume":
            settings[name] = _checked_value(path, name, value, getattr(defaults, name))
    return settings


def _checked_section(path: str, section: str, value, defaults: dict) -> dict:
    if not isinstance(value, dict):
        raise ValueError(f"{path}: {section} must be an object of settings, got {value!r}")
    unknown = sorted(set(value) - set(defaults))
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {section}.{', '.join(unknown)}; its keys are "
                         f"{', '.join(sorted(defaults))}")
    return {k: _checked_value(path, f"{section}.{k}", v, defaults[k]) for k, v in value.items()}


PATH_OR_NONE = ("init_from", "ray")  # settings whose default None stands for "not asked for"


def _checked_value(path: str, name: str, value, default):
    """value as the type of the setting's default (an int where a float is due is taken as that float)."""
    if isinstance(default, bool) or default is None and name not in PATH_OR_NONE:
        ok = isinstance(value, bool)
    elif name in PATH_OR_NONE:
        ok = value is None or isinstance(value, str)
    elif isinstance(default, float):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, type(default))
    if not ok:
        want = "null or a string" if name in PATH_OR_NONE else type(default).__name__
        raise ValueError(f"{path}: {name} must be {want}, got {value!r}")
    return value


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(prog="python -m marl_sa.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", choices=("transformer", "attention"), default=Args.policy)
    p.add_argument("--layers", type=int, default=Args.layers, help="transformer encoder layers, 1 to 3")
    p.add_argument("--updates", type=int, default=Args.updates, help="PPO updates, 1 to 1000000 (paper: 200)")
    p.add_argument("--envs", type=int, default=Args.envs,
                   help="parallel environments, 1 to 1024 (paper: 8); with --horizon, refused where the rollout "
                        "would not fit in the memory available")
    p.add_argument("--horizon", type=int, default=Args.horizon,
                   help="simulated seconds per env per update, 1 to 86400 (paper: 4096)")
    p.add_argument("--seed", type=int, default=Args.seed, help="0 to 4294967295")
    p.add_argument("--out", default=None, help="run directory (default runs/<policy>-<layers>-s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint_last")
    p.add_argument("--backend", choices=BACKENDS, default=Args.backend,
                   help="bluesky: the real simulator, one process per env; fast: all envs in one "
                        "NumPy program validated against BlueSky (marl_sa.envs.fastsim), any case")
    p.add_argument("--case", choices=airspace.CASES, default=Args.case, help="airspace to train on")
    p.add_argument("--env-in-process", choices=("auto", "yes", "no"), default=Args.env_in_process,
                   help="bluesky backend: run environment 0 in this process instead of a worker (auto: when "
                        "--envs is no more than the cores; the batches are the same either way)")
    p.add_argument("--threads", type=int, default=Args.threads, help="torch threads, 1 to 256")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the transformer's encoder layers: a faster PPO update at --threads 1, "
                        "not at 2; the same arithmetic up to rounding; needs a C++ compiler; the first update "
                        "compiles first")
    p.add_argument("--device", choices=DEVICES, default=Args.device,
                   help="where the network runs, for the rollout's forward passes and the PPO update: cpu (the "
                        "default), cuda, or auto (cuda where torch sees a GPU, else cpu). A runtime choice: "
                        "actions are drawn on the CPU with the run's seeded RNG and checkpoints hold CPU tensors, "
                        "so a run may be resumed on another device. Same-seed runs repeat bit for bit on the "
                        "CPU; on cuda they do not (its atomic adds sum in varying order), nor match the CPU's")
    p.add_argument("--signed-speed-deviation", action="store_true",
                   help="not the paper's: the policy sees the signed cas - desired instead of |cas - desired|, "
                        "which hides whether an aircraft is below or above its desired speed")
    for name in REWARD_WEIGHTS:
        p.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(Args, name),
                       help=f"reward weight {name} (default {getattr(Args, name)}; see marl_sa/core/reward.py)")
    p.add_argument("--lookahead-s", type=float, default=Args.lookahead_s,
                   help=f"the reward's conflict look-ahead L in s (default {Args.lookahead_s}; the paper gives none)")
    p.add_argument("--ray", nargs="?", const="", default=Args.ray, metavar="ADDRESS",
                   help="the environments in Ray actors, the learner in this process (pip install 'marl-sa[ray]'): "
                        "one BlueSky per actor, or with --backend fast shards spread over the cluster's CPUs; no "
                        "ADDRESS: a local Ray on this machine's cores, else the cluster at ADDRESS; same seed, same "
                        "batches; a dead actor stops the run as a dead worker does. A runtime choice: a run may "
                        "resume with or without it")
    p.add_argument("--init-from", default=None, metavar="POLICY",
                   help="initialise the weights from this policy (safetensors + JSON pair, same kind and "
                        "layers; its ownship-feature setting may differ) with a fresh optimiser")
    ppo_defaults = PPOConfig()
    for f in fields(PPOConfig):
        value = getattr(ppo_defaults, f.name)
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, bool):
            p.add_argument(flag, type=_boolean, default=value, metavar="BOOL", help=f"PPO {f.name} (default {value})")
        else:
            p.add_argument(flag, type=type(value), default=value, help=f"PPO {f.name} (default {value})")
    p.add_argument("--config", metavar="FILE",
                   help="a JSON file of this run's settings (any Args field, 'ppo' and 'policy_config' objects; a "
                        "run's own config.json is one): it replaces the defaults, flags given here replace it")
    ns = p.parse_args(argv)
    explicit = _explicit(p, argv)
    try:
        settings = load_config(ns.config) if ns.config else {}
    except ValueError as err:
        p.error(f"--config: {err}")
    # Defaults < the config file < the flags given.
    values = {f.name: settings.get(f.name, getattr(ns, f.name)) for f in fields(Args)
              if f.name not in ("ppo", "policy_config", "out")}
    values.update({name: getattr(ns, name) for name in explicit if name in values})
    ppo_values = {f.name: getattr(ns, f.name) if f.name in explicit else settings.get("ppo", {}).get(
        f.name, getattr(ns, f.name)) for f in fields(PPOConfig)}
    try:
        ppo = PPOConfig(**ppo_values)
    except ValueError as err:
        p.error(f"PPO settings: {err}")
    out = ns.out if "out" in explicit else settings.get("out")
    out = out or f"runs/{values['policy']}-{values['layers']}-s{values['seed']}"
    args = Args(**values, out=out, ppo=ppo, policy_config=settings.get("policy_config", {}))
    for name, choices in (("policy", KINDS), ("backend", BACKENDS), ("case", airspace.CASES),
                          ("env_in_process", ("auto", "yes", "no")), ("device", DEVICES)):
        if getattr(args, name) not in choices:
            p.error(f"{name} must be one of {', '.join(choices)}, got {getattr(args, name)!r}")
    try:
        resolve_device(args.device)
    except ValueError as err:
        p.error(f"--device: {err}")
    try:
        args.policy_cfg()
    except (TypeError, ValueError) as err:
        p.error(f"policy_config: {err}")
    for name in REWARD_WEIGHTS:
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) >= 0.0):
            p.error(f"--{name.replace('_', '-')} must be a finite number >= 0")
    if not (math.isfinite(args.lookahead_s) and args.lookahead_s > 0.0):
        p.error("--lookahead-s must be a finite number of seconds > 0")
    if args.init_from is not None and args.resume:
        p.error("--init-from starts a run; --resume continues one: give one of them")
    for name, (low, high) in LIMITS.items():
        value = getattr(args, name)
        if value < low:
            p.error(f"--{name} must be at least {low}, got {value}")
        if value > high:
            p.error(f"--{name} must be at most {high}, got {value}")
    if args.policy == "attention" and args.layers != Args.layers:
        p.error("--layers sets the transformer's encoder layers; the attention baseline has none to set")
    if args.resume:  # what the config file sets counts as given, as its flags would
        given = explicit | (set(settings) - {"ppo"}) | set(settings.get("ppo", {}))
        args = _resumed(args, given, p)
    if args.backend == "fast":
        from marl_sa.envs.fastsim import SUPPORTED_CASES

        if args.case not in SUPPORTED_CASES:
            p.error(f"--backend fast simulates cases {', '.join(SUPPORTED_CASES)}, not case {args.case!r}: train "
                    "it with --backend bluesky")
    needed, available = memory_needed_bytes(args), available_memory_bytes()
    if available is not None and needed > available:
        p.error(f"--envs {args.envs} x --horizon {args.horizon} needs up to {needed / 1e9:.1f} GB ({args.backend} "
                f"backend, {airspace.MAX_AIRCRAFT[args.case]} aircraft per env at most), but {available / 1e9:.1f} "
                "GB is available: lower --envs or --horizon")
    return args


def memory_needed_bytes(args: Args) -> int:
    """An upper bound of the memory a run takes: its rollout with every environment at its most aircraft, its
    environments, and the model with gradients and Adam's two moments."""
    n = airspace.MAX_AIRCRAFT[args.case]
    row_bytes = 2 * (n - 1) * (4 * INTRUDER_DIM + 1) + ROW_FIXED_BYTES
    rollout = args.envs * args.horizon * n * row_bytes
    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        parameters = sum(t.numel() for t in make_policy(args.policy_cfg()).parameters())
    return BASE_BYTES + rollout + args.envs * ENV_BYTES[args.backend] + 4 * 4 * parameters


def available_memory_bytes() -> int | None:
    """The memory the kernel says a new allocation can get without swapping (MemAvailable); None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        return None


def _explicit(parser: argparse.ArgumentParser, argv) -> set[str]:
    """The destinations of the options given on the command line (not left at their defaults)."""
    defaults = {a.dest: a.default for a in parser._actions}
    for action in parser._actions:
        action.default = argparse.SUPPRESS
    try:
        return set(vars(parser.parse_args(argv)))
    finally:
        for action in parser._actions:
            action.default = defaults[action.dest]


def _resumed(args: Args, explicit: set[str], parser: argparse.ArgumentParser) -> Args:
    """--resume continues the run as it was started: the run-defining arguments not given come from its
    checkpoint; one given with another value than the run's is refused (`_check_resumed_args`)."""
    ckpt = Path(args.out) / RUN_STATE_NAME
    if not ckpt.with_suffix(".safetensors").exists():
        return args  # train() says there is nothing to resume
    try:
        saved = checkpoint.read_training_state(ckpt)[1].get("args") or {}
    except checkpoint.CheckpointError as err:
        parser.error(f"--resume: {err}")
    # The run's length too, unless given: a run started with --updates 300 resumes towards 300.
    taken = {name: saved[name] for name in (*RUN_DEFINING, "updates")
             if name in saved and name != "ppo" and name not in explicit}
    ppo_fields = {f.name for f in fields(PPOConfig)}
    ppo = {k: v for k, v in (saved.get("ppo") or {}).items() if k in ppo_fields and k not in explicit}
    try:
        return replace(args, **taken, ppo=replace(args.ppo, **ppo))
    except (TypeError, ValueError) as err:
        parser.error(f"--resume: the arguments saved in {ckpt} do not fit this marl-sa ({err}); start a new run")


def _boolean(text: str) -> bool:
    value = {"1": True, "true": True, "yes": True, "on": True, "0": False, "false": False, "no": False,
             "off": False}.get(text.lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"{text!r} is not a boolean: give true or false")
    return value


# --- rollout ----------------------------------------------------------------------------------------------
class Rollout:
    """Transitions of one update, stored per step, linked into per-agent trajectories at the end."""

    def __init__(self):
        self.steps = []  # per step: dict of arrays for its rows

    def add(self, batch, actions, log_probs, values, rewards, terminated, truncated, final_values=None, *,
            nmac=None) -> None:
        """One step; ``final_values`` = V(last observation) of the truncated rows, in their order; ``nmac`` (bool,
        one per row: `VecStep.nmac`) which rows were in an NMAC in that step (None: none were)."""
        k = int(batch.mask.sum(axis=1).max()) if len(batch.callsigns) else 0
        self.steps.append(dict(
            ownship=batch.ownship, intruders=batch.intruders[:, :k], mask=batch.mask[:, :k],
            keys=list(zip(batch.env_index.tolist(), batch.episode.tolist(), batch.callsigns, strict=True)),
            actions=actions, log_probs=log_probs, values=values, rewards=rewards,
            terminated=terminated, truncated=truncated,
            nmac=np.zeros(len(rewards), bool) if nmac is None else np.asarray(nmac, bool),
            final_values=np.zeros(0) if final_values is None else np.asarray(final_values),
        ))

    def build(self, final_keys, final_values, ppo: PPOConfig) -> tuple[RolloutBatch, dict]:
        """Link each transition to the agent's next one, run GAE, and pad into one batch of tensors."""
        n_steps = len(self.steps)
        n_total = sum(len(s["keys"]) for s in self.steps)
        next_value = np.zeros(n_total)
        done = np.zeros(n_total, bool)
        agent = np.zeros(n_total, np.int64)
        order_t = np.zeros(n_total, np.int64)
        agent_id: dict = {}
        offsets = np.cumsum([0] + [len(s["keys"]) for s in self.steps])
        for t, s in enumerate(self.steps):
            nxt = self.steps[t + 1] if t + 1 < n_steps else None
            nxt_keys = nxt["keys"] if nxt is not None else final_keys
            nxt_values = nxt["values"] if nxt is not None else final_values
            nxt_row = {key: r for r, key in enumerate(nxt_keys)}
            base = offsets[t]
            n_trunc = 0
            for r, key in enumerate(s["keys"]):
                i = base + r
                agent[i] = agent_id.setdefault(key, len(agent_id))
                order_t[i] = t
                if s["terminated"][r]:
                    done[i] = True  # no bootstrap: gae treats the next value of a terminal step as 0
                elif s["truncated"][r]:  # the episode's time limit: bootstrap from its last observation
                    done[i] = True
                    next_value[i] = s["final_values"][n_trunc]
                    n_trunc += 1
                else:
                    j = nxt_row.get(key)
                    if j is None:  # not possible for a live agent: fail loudly rather than learn garbage
                        raise RuntimeError(f"agent {key} vanished without termination at rollout step {t}")
                    next_value[i] = nxt_values[j]
                    done[i] = nxt is None  # rollout end: truncated, bootstrapped with V(final obs)

        cat = {name: np.concatenate([s[name] for s in self.steps]) for name in
               ("actions", "log_probs", "values", "rewards", "terminated", "nmac")}
        # Agent-major, time-ordered: every trajectory consecutive, as gae() expects.
        perm = np.lexsort((order_t, agent))
        adv_p, ret_p = gae(cat["rewards"][perm], cat["values"][perm], next_value[perm],
                           cat["terminated"][perm], done[perm], ppo.gamma, ppo.gae_lambda)
        advantages = np.empty(n_total)
        returns = np.empty(n_total)
        advantages[perm] = np.asarray(adv_p)
        returns[perm] = np.asarray(ret_p)

        k_max = max((s["mask"].shape[1] for s in self.steps), default=0)
        intruders = np.zeros((n_total, k_max, INTRUDER_DIM), np.float32)
        mask = np.zeros((n_total, k_max), bool)
        for t, s in enumerate(self.steps):
            n, k = s["mask"].shape
            intruders[offsets[t]:offsets[t] + n, :k] = s["intruders"]
            mask[offsets[t]:offsets[t] + n, :k] = s["mask"]
        ownship = np.concatenate([s["ownship"] for s in self.steps])
        batch = RolloutBatch(
            ownship=torch.from_numpy(ownship),
            intruders=torch.from_numpy(intruders),
            mask=torch.from_numpy(mask),
            n_intruders=torch.from_numpy(mask.sum(axis=1)),
            actions=torch.from_numpy(cat["actions"].astype(np.int64)),
            log_probs=torch.from_numpy(cat["log_probs"].astype(np.float32)),
            values=torch.from_numpy(cat["values"].astype(np.float32)),
            advantages=torch.from_numpy(advantages.astype(np.float32)),
            returns=torch.from_numpy(returns.astype(np.float32)),
        )
        # The rollout's safety and speed figures, from the episode engine's NMAC events and what the agents observed.
        los_rows = sum(float(s["intruders"][..., Intruder.LOS][s["mask"]].sum()) for s in self.steps)
        stats = dict(
            transitions=n_total,
            lambda_return=float(returns.mean()) if n_total else math.nan,
            mean_reward=float(cat["rewards"].mean()) if n_total else math.nan,
            nmacs=int(cat["nmac"].sum()) // 2,  # each pair is two aircraft
            los_s=los_rows / 2.0,  # each pair is seen by both aircraft
            speed_adherence=float(adherent(ownship[:, Ownship.SPEED_DEVIATION_MPS]).mean()) if n_total else math.nan,
            hover_share=float((ownship[:, Ownship.CAS_MPS] < HOVER_CAS_MPS).mean()) if n_total else math.nan,
        )
        return batch, stats


def make_vector_env(args: Args, seed: int):
    reward_cfg = replace(DEFAULT_REWARD_CONFIG, **{name: getattr(args, name) for name in REWARD_FIELDS})
    # Case (c)'s early termination wherever case (c) is flown, as its evaluation does.
    config = EnvConfig(case=args.case, rules=EpisodeRules(
        reward=reward_cfg, remove_stopped_in_los=args.case in airspace.EARLY_TERMINATION_CASES))
    if args.ray is not None:
        from marl_sa.envs.ray import RayVectorEnv

        return RayVectorEnv(args.envs, seed, config, backend=args.backend, address=args.ray or None)
    if args.backend == "bluesky":
        from marl_sa.envs.vector import VectorEnv

        # Environment 0 in this process where the workers would otherwise fill every core: the same batches, and
        # more rollout steps/s while the cores are not oversubscribed (experiments/bench_polling.py;
        # docs/performance.md).
        auto = args.envs <= len(os.sched_getaffinity(0))
        return VectorEnv(args.envs, seed, config, in_process={"yes": True, "no": False}.get(args.env_in_process, auto))
    if args.backend == "fast":
        from marl_sa.envs.fastsim import FastVectorEnv

        return FastVectorEnv(args.envs, seed, config)
    raise ValueError(f"unknown backend {args.backend!r}")


def collect(vec, batch, model, horizon: int, rollout: Rollout, episodes: list,
            vnorm: ValueNormalizer | None = None) -> Batch:
    """Step `vec` for `horizon` seconds; the values stored are V in return units (`vnorm` denormalises the
    value head's output when the run normalises its value targets)."""
    for _ in range(horizon):
        with torch.inference_mode():
            logits, value = model(*_on_device(batch, model))
            # Drawn on the CPU with the global torch RNG whatever the network's device: that RNG's state is the
            # one a checkpoint saves, so a run resumed on any device draws on from it.
            action, log_prob, _ = act_on_logits(logits.cpu())
        actions = action.numpy()
        out = vec.step(actions)
        value = value.cpu().numpy()
        values = value if vnorm is None else vnorm.denormalize(value.astype(np.float64))
        rollout.add(batch, actions, log_prob.numpy(), values, out.rewards, out.terminated,
                    out.truncated, final_values(model, out.final, vnorm) if out.truncated.any() else None,
                    nmac=out.nmac)
        episodes.extend(out.episodes)
        batch = out.batch
    return batch


def final_values(model, batch, vnorm: ValueNormalizer | None = None) -> np.ndarray:
    if not len(batch.callsigns):
        return np.zeros(0)
    with torch.inference_mode():
        _, value = model(*_on_device(batch, model))
    value = value.cpu().numpy()
    return value if vnorm is None else vnorm.denormalize(value.astype(np.float64))


def _on_device(batch, model) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A vector env batch's (ownship, intruders, mask) as tensors on `model`'s device."""
    device = next(model.parameters()).device
    ownship, intruders, mask = (torch.from_numpy(x).to(device) for x in (batch.ownship, batch.intruders, batch.mask))
    return ownship, intruders, mask


def normalized_targets(batch: RolloutBatch, vnorm: ValueNormalizer) -> RolloutBatch:
    """The batch with its old values back in the value head's units and its returns normalised by the
    statistics updated with this rollout's returns (MAPPO: the head is clipped around its own old output)."""
    old_head = vnorm.normalize(batch.values.double())
    vnorm.update(batch.returns)
    return batch._replace(values=old_head.float(), returns=vnorm.normalize(batch.returns.double()).float())


def learning_rate(ppo: PPOConfig, update: int, updates: int) -> float:
    """The learning rate of update `update` (0-based) of `updates`: constant, or annealed linearly to 0."""
    if ppo.lr_schedule == "linear":
        return ppo.lr * (1.0 - update / updates)
    return ppo.lr


# --- the run ------------------------------------------------------------------------------------------------
def train(args: Args) -> Path:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise SystemExit(f"--out {out} is a file: give a directory for the run")
    ckpt = out / RUN_STATE_NAME
    metrics_path = out / "metrics.csv"
    if not args.resume and (ckpt.with_suffix(".safetensors").exists() or _has_rows(metrics_path)):
        # A fresh start writes over config.json and metrics.csv: never over a run by a forgotten --resume (a
        # run stopped in its first update has nothing to lose and starts again).
        raise SystemExit(f"{out} already holds a run (checkpoint_last, metrics.csv): continue it with --resume, "
                         "or give another --out")
    try:
        device = resolve_device(args.device)
    except ValueError as err:
        raise SystemExit(f"--device: {err}") from err
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    pcfg = args.policy_cfg()
    model = make_policy(pcfg)  # on the CPU, from the CPU RNG: the same initial weights on every device
    init_extra = _init_weights(model, args.init_from) if args.init_from is not None else {}
    model.to(device)
    optimizer = make_optimizer(model, args.ppo)
    if args.compile:
        compile_encoder(model)
    generator = torch.Generator().manual_seed(args.seed)
    vnorm = ValueNormalizer() if args.ppo.value_norm else None
    if vnorm is not None and args.init_from is not None:
        # The value head of a value-normalised policy predicts (V - mean) / std: its statistics come with it.
        if "value_norm" in init_extra:
            vnorm = ValueNormalizer(**init_extra["value_norm"])
        else:
            print(f"--init-from: {args.init_from} holds no value-normalisation statistics; they start afresh",
                  file=sys.stderr)
    start = 0
    log = None  # the metrics.csv lines committed with the checkpoint
    if args.resume:
        if not ckpt.with_suffix(".safetensors").exists():
            raise SystemExit(f"--resume: no checkpoint at {ckpt}.safetensors; start without --resume")
        try:
            _check_resumed_args(args, checkpoint.read_training_state(ckpt)[1].get("args") or {}, ckpt)
            _, extra = checkpoint.load_training_state(ckpt, model, optimizer, {"minibatch": generator})
            log = checkpoint.read_training_log(ckpt)
        except checkpoint.CheckpointError as err:
            raise SystemExit(f"--resume: {err}") from err
        start = int(extra["update"])
        if vnorm is not None:
            if "value_norm" not in extra:
                raise SystemExit(f"--resume: {ckpt} holds no value-normalisation statistics for this --value-norm run")
            vnorm = ValueNormalizer(**extra["value_norm"])
        print(f"resuming {out} after update {start}", file=sys.stderr)

    # New traffic after a resume: the episodes in flight when the run stopped are not recoverable. Built before
    # anything is written, so that a run that cannot start leaves the folder as it was.
    vec = make_vector_env(args, seed=args.seed * 100_003 + start)
    try:
        out.mkdir(parents=True, exist_ok=True)
        # What writes killed before this run left behind is no one's now (the checkpoint's own pair header is
        # save_training_state's to clear).
        checkpoint.discard_interrupted_writes(ckpt.with_suffix(".safetensors"), metrics_path, out / "config.json",
                                              *checkpoint.checkpoint_paths(out / RUN_POLICY_NAME))
        run_config = dict(args.to_dict(), policy_config=pcfg.to_dict())
        checkpoint.atomic_write(out / "config.json", json.dumps(run_config, indent=2).encode())
        if args.resume and log is None and metrics_path.exists():  # a checkpoint of an older marl-sa, without its log
            log = metrics_path.read_text().splitlines(keepends=True)
        rows = _rows_of_updates(log or [], start)
        lost = sorted(set(range(1, start + 1)) - {int(r["update"]) for r in rows})
        if lost:
            print(f"warning: {metrics_path} has no rows for updates {_ranges(lost)} of the {start} in {ckpt}: an "
                  "older marl-sa lost them; the others are kept", file=sys.stderr)
        log = [_metrics_line(None), *map(_metrics_line, rows)]
        checkpoint.atomic_write(metrics_path, "".join(log).encode())
    except BaseException:
        vec.close()
        raise

    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    # A resumed part hides whatever an earlier part logged after its last committed update (TensorBoard's purge
    # step), so an update that the checkpoint does not hold never shows twice.
    writer = SummaryWriter(str(out / "tb"), purge_step=start * args.envs * args.horizon + 1 if start else None)
    # At the env-seconds this part of the run starts from: a resumed run records what it resumed with.
    writer.add_text("hyperparameters", hyperparameters_markdown(run_config, device), start * args.envs * args.horizon)
    writer.flush()
    done = start
    failure = None
    stop = _Stop()
    previous_handlers = {signum: signal.signal(signum, stop) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        batch = vec.reset()
        bar = tqdm(range(start, args.updates), initial=start, total=args.updates, unit="update",
                   dynamic_ncols=True)
        for update in bar:
            t0 = time.perf_counter()
            rollout = Rollout()
            episodes: list[dict] = []
            model.eval()
            batch = collect(vec, batch, model, args.horizon, rollout, episodes, vnorm)
            rb, stats = rollout.build(
                list(zip(batch.env_index.tolist(), batch.episode.tolist(), batch.callsigns, strict=True)),
                final_values(model, batch, vnorm), args.ppo)
            if vnorm is not None:
                rb = normalized_targets(rb, vnorm)
            lr = learning_rate(args.ppo, update, args.updates)
            for group in optimizer.param_groups:
                group["lr"] = lr
            t1 = time.perf_counter()
            model.train()
            try:
                loss_stats = ppo_update(model, optimizer, rb, args.ppo, generator)
            except FloatingPointError as exc:
                raise SystemExit(f"update {update + 1}: non-finite PPO loss ({exc}); the weights of update "
                                 f"{update} in {ckpt} are kept; lower the learning rate or check the data") from exc
            t2 = time.perf_counter()
            row = dict(update=update + 1, env_steps=(update + 1) * args.envs * args.horizon,
                       episodes=len(episodes), env_steps_per_s=args.envs * args.horizon / (t1 - t0),
                       rollout_s=t1 - t0, update_s=t2 - t1, lr=lr, **stats,
                       **{k: loss_stats[k] for k in ("entropy", "policy_loss", "value_loss", "approx_kl",
                                                      "clip_fraction", "explained_variance", "grad_norm")})
            line = _metrics_line({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
            extra = dict(update=update + 1, args=args.to_dict())
            if vnorm is not None:
                extra["value_norm"] = vnorm.to_dict()
            with stop.held():  # a Ctrl-C or SIGTERM here would leave metrics.csv a row behind the checkpoint
                # The update's commit point: its weights, optimiser, RNG states and metrics row move into place
                # in one file. metrics.csv follows it: a kill before the append below leaves the row to --resume.
                checkpoint.save_training_state(ckpt, model, optimizer, pcfg, extra, {"minibatch": generator},
                                               log=[*log, line])
                log.append(line)
                done = update + 1
                with open(metrics_path, "a", newline="") as f:
                    f.write(line)
            for key, tag in TB_TAGS.items():
                writer.add_scalar(tag, row[key], row["env_steps"])
            writer.add_scalar(TB_SPS, args.envs * args.horizon / (t2 - t0), row["env_steps"])
            writer.flush()
            bar.set_postfix(ret=f"{row['lambda_return']:.1f}", ent=f"{row['entropy']:.2f}",
                            nmac=row["nmacs"], sps=f"{row['env_steps_per_s']:.0f}")
    except KeyboardInterrupt:
        if done == 0:
            raise
        print(f"\nstopped during update {done + 1}: it is dropped; {out}/policy.* holds update {done} "
              f"(resume with --resume)", file=sys.stderr)
    except WorkerError as err:  # a worker killed or failed: the run stops as on Ctrl-C, but as an error
        failure = err
    finally:
        for signum, handler in previous_handlers.items():
            signal.signal(signum, handler)
        vec.close()
        writer.close()
    if 0 < done < args.updates:  # stopped early: the weights in memory may be half an update on
        checkpoint.export_policy(ckpt, out / RUN_POLICY_NAME)
    elif done >= args.updates:
        final = {"update": done, "args": args.to_dict()}
        if vnorm is not None:
            final["value_norm"] = vnorm.to_dict()
        checkpoint.save_policy(out / RUN_POLICY_NAME, model, pcfg, final)
    if failure is not None:
        summary, _, worker_traceback = str(failure).partition("\n")
        if worker_traceback:
            print(worker_traceback.rstrip(), file=sys.stderr)
        kept = f"{out}/policy.* holds update {done} (resume with --resume)" if done else "no update was completed"
        raise SystemExit(f"error: update {done + 1} stopped: {summary.rstrip(':')}; {kept}")
    return out


def hyperparameters_markdown(run_config: dict, device: torch.device) -> str:
    """A run's config.json settings as the Markdown table CleanRL writes to TensorBoard ("|param|value|"), the
    ppo and policy_config sections as dotted names, and the device the run found its --device to be."""
    rows = []
    for name, value in run_config.items():
        if isinstance(value, dict):
            rows += [(f"{name}.{k}", v) for k, v in value.items()]
        else:
            rows.append((name, value))
    rows.append(("device (resolved)", str(device)))
    cells = [(name, str(value).replace("|", r"\|")) for name, value in rows]  # a "|" in a path would split its cell
    return "|param|value|\n|-|-|\n" + "\n".join(f"|{name}|{value}|" for name, value in cells)


def _init_weights(model, path: str) -> dict:
    """Copy a saved policy's weights into `model` (everything but the ownship-feature setting must match);
    returns the policy's extra data."""
    try:
        source, cfg, extra = checkpoint.load_policy(path)
    except checkpoint.CheckpointError as err:
        raise SystemExit(f"--init-from: {err}") from err
    if replace(cfg, signed_speed_deviation=model.cfg.signed_speed_deviation) != model.cfg:
        raise SystemExit(f"--init-from: {path} is a {cfg.to_dict()} policy; this run builds {model.cfg.to_dict()}: "
                         "give --policy and --layers of the saved policy")
    model.load_state_dict(source.state_dict())
    return extra


def _metrics_line(values: dict | None) -> str:
    """One line of metrics.csv: the row `values`, or the header for None."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=METRIC_COLUMNS, restval="", extrasaction="ignore")
    if values is None:
        w.writeheader()
    else:
        w.writerow(values)
    return buf.getvalue()


def _rows_of_updates(lines: list[str], last: int) -> list[dict]:
    """The rows of updates 1 to `last` in metrics.csv `lines` (header first), in order, each once; a line cut
    short (by a kill in its write) is no row."""
    rows: dict[int, dict] = {}
    for r in csv.DictReader(io.StringIO("".join(lines))):
        if None in r.values():
            continue
        try:
            update = int(r["update"])
        except (KeyError, TypeError, ValueError):
            continue
        if 1 <= update <= last:
            rows.setdefault(update, r)
    return [rows[u] for u in sorted(rows)]


def _ranges(numbers: list[int]) -> str:
    """Sorted integers as "3, 7-9"."""
    spans: list[list[int]] = []
    for n in numbers:
        if spans and n == spans[-1][1] + 1:
            spans[-1][1] = n
        else:
            spans.append([n, n])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in spans)


def _has_rows(csv_path: Path) -> bool:
    if not csv_path.is_file():
        return False
    with open(csv_path) as f:
        return sum(1 for line in f if line.strip()) > 1  # more than the header


def _check_resumed_args(args: Args, saved: dict, ckpt: Path) -> None:
    """Refuse to resume with other run-defining arguments than the run was started with (the saved ones)."""
    given = args.to_dict()
    changed = []
    for name in RUN_DEFINING:
        if name not in saved:  # a run saved before this argument existed
            continue
        if name == "ppo":
            changed += [(f"--{k.replace('_', '-')}", v, given["ppo"].get(k)) for k, v in saved["ppo"].items()
                        if given["ppo"].get(k, v) != v]
        elif saved[name] != given[name]:
            changed.append((f"--{name.replace('_', '-')}", saved[name], given[name]))
    if changed:
        started = ", ".join(f"{flag} {old}" for flag, old, _ in changed)
        now = ", ".join(f"{flag} {new}" for flag, _, new in changed)
        raise SystemExit(f"--resume: {ckpt.parent} was started with {started} (this call: {now}); resume with "
                         "the run's own values, or start a new run in another --out")


class _Stop:
    """The handler of Ctrl-C and SIGTERM: a KeyboardInterrupt, held back while an update commits."""

    def __init__(self):
        self.holding = False
        self.pending: int | None = None

    def __call__(self, signum, frame):
        if self.holding:
            self.pending = signum
        else:
            raise KeyboardInterrupt(f"signal {signum}")

    @contextlib.contextmanager
    def held(self):
        self.holding = True
        try:
            yield
        finally:
            self.holding = False
        if self.pending is not None:
            signum, self.pending = self.pending, None
            raise KeyboardInterrupt(f"signal {signum}")


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        out = train(args)
    except OSError as err:  # --out under a file, a folder one cannot write to, a full disk
        if err.filename is None:  # not about a file of the run
            raise
        raise SystemExit(f"error: cannot write {err.filename}: {err.strerror}: give an --out you can write to "
                         "(a resumable run keeps its checkpoint_last)") from err
    print(f"done: {out}/policy.safetensors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
