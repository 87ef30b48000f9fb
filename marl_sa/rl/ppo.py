"""Generalised advantage estimation and the clipped PPO update, as pure functions (CleanRL / TorchRL style).

`gae` works on the rollout buffer's flat layout: many agents' trajectories concatenated, each agent's
transitions consecutive and in time order. `ppo_update` takes a `RolloutBatch` of torch tensors and runs
`epochs` passes of shuffled minibatches over it.

Threads: the update is a long series of small operations, bound by per-op overhead rather than FLOPs,
and each multi-threaded op ends in a barrier that waits for every thread. Call `torch.set_num_threads(2)`
once before training on a 2-core machine the trainer has to itself (the caller's job, not this module's),
and `torch.set_num_threads(1)` when other processes keep the cores busy (BlueSky workers stepping during
the update, other jobs): on an oversubscribed machine every barrier waits for a descheduled thread, and 2
threads run the update many times slower than 1 (docs/performance.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch
from torch import nn

from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM

if TYPE_CHECKING:
    from marl_sa.rl.policy import ActorCritic

CRITIC_GRADS = ("shared", "separate_clip", "detach")
LR_SCHEDULES = ("constant", "linear")


@dataclass
class PPOConfig:
    """PPO hyperparameters; the defaults are the paper's Table "hyperparameters" unless said otherwise."""

    gamma: float = 0.99  # discount factor
    gae_lambda: float = 0.95  # GAE lambda
    clip: float = 0.2  # clip coefficient epsilon, for the ratio and (clip_vloss) for the value
    clip_vloss: bool = True  # value-function clipping, CleanRL style
    ent_coef: float = 0.01  # entropy bonus coefficient
    vf_coef: float = 0.5  # value loss coefficient
    max_grad_norm: float = 0.5  # global gradient-norm clip
    epochs: int = 4  # passes over the rollout per update
    # The paper's "batch size 128", read as the number of transitions per gradient step (the minibatch);
    # the rollout itself is 8 environments x 4096 s of every agent's transitions.
    minibatch_size: int = 128
    norm_adv: bool = True  # normalise advantages per minibatch (CleanRL)
    # Adam's learning rate and epsilon: the paper gives neither; these are CleanRL's PPO defaults.
    lr: float = 3e-4
    adam_eps: float = 1e-5
    # When True, minibatches are drawn within buckets of similar intruder count rather than uniformly at
    # random from the whole rollout: a minibatch then holds transitions of one traffic density, so its
    # gradient (and its per-minibatch advantage normalisation) is not an unbiased sample of the rollout's.
    # Cheaper (little padding), but different sampling semantics, hence off by default.
    bucket_by_intruders: bool = False
    # The choices below the paper leaves open (experiments/results/open_choices.md); the defaults are the
    # readings this project started from.
    # The other reading of "batch size 128": each epoch cut into this many minibatches (0: off, minibatches
    # of minibatch_size transitions).
    num_minibatches: int = 0
    # Value targets normalised by running statistics of the lambda-returns (MAPPO's ValueNorm): the value
    # head predicts (V - mean) / std, so value clipping's 0.2 and the value loss are on a unit scale instead
    # of returns of about 100.
    value_norm: bool = False
    # How the actor and critic share the encoder's gradient: "shared" (one loss, one norm clip: the paper's
    # network as read), "separate_clip" (the policy and the value loss clipped to max_grad_norm each, then
    # added), "detach" (the value head reads a detached [CLS]: only the policy loss trains the encoder).
    critic_grad: str = "shared"
    # "constant", or "linear": annealed from lr to 0 over the run's updates (CleanRL's anneal_lr).
    lr_schedule: str = "constant"

    def __post_init__(self) -> None:
        if self.minibatch_size < 1 or self.epochs < 1:
            raise ValueError(f"minibatch_size and epochs must be >= 1, got {self.minibatch_size}, {self.epochs}")
        if self.num_minibatches < 0:
            raise ValueError(f"num_minibatches must be >= 0 (0: use minibatch_size), got {self.num_minibatches}")
        if self.critic_grad not in CRITIC_GRADS:
            raise ValueError(f"critic_grad must be one of {CRITIC_GRADS}, got {self.critic_grad!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"gamma and gae_lambda must lie in [0, 1], got {self.gamma}, {self.gae_lambda}")
        # A learning rate or coefficient of 0 switches its part off (a test's frozen run); below 0 or not
        # finite, each would train towards the opposite of what it names, or to NaN.
        for name, zero_ok in (("clip", False), ("max_grad_norm", False), ("adam_eps", False), ("lr", True),
                              ("ent_coef", True), ("vf_coef", True)):
            value = getattr(self, name)
            if not (math.isfinite(value) and (value >= 0.0 if zero_ok else value > 0.0)):
                raise ValueError(f"{name} must be a finite number {'>=' if zero_ok else '>'} 0, got {value}")


class NonFiniteLossError(FloatingPointError):
    """A PPO loss, gradient or input was NaN or infinite; raised before `optimizer.step()`."""


def make_optimizer(model: nn.Module, cfg: PPOConfig) -> torch.optim.Adam:
    """Adam with the config's learning rate and epsilon, in its fused implementation where torch has it
    (faster than `foreach` for this model's step on CPU: docs/performance.md)."""
    params = [p for p in model.parameters() if p.requires_grad]
    try:
        return torch.optim.Adam(params, lr=cfg.lr, eps=cfg.adam_eps, fused=True)
    except (RuntimeError, TypeError):  # a device or dtype the fused kernel does not cover
        return torch.optim.Adam(params, lr=cfg.lr, eps=cfg.adam_eps, foreach=True)


# --------------------------------------------------------------------------------------------- GAE


def gae(rewards, values, next_values, terminated, done, gamma: float, lam: float):
    """Generalised advantage estimates and lambda-returns over concatenated trajectory segments.

    All inputs are 1-D, length T (numpy arrays or torch tensors; the outputs follow `rewards`' kind):
      rewards[t], values[t] = V(s_t), next_values[t] = V(s_{t+1}) (the value of the state after t; only
      read where it is used: within a segment and at truncations),
      terminated[t]  True where the agent really left after t (arrival, NMAC, ETA limit): nothing to
                     bootstrap, the next value counts as 0,
      done[t]        True at the last transition of each segment: cuts the lambda chain. done and not
                     terminated is a truncation (rollout end, time limit): bootstrapped with next_values[t].
    terminated implies done, and done[T - 1] must be True (the buffer ends every segment).

        delta_t = r_t + gamma * (1 - terminated_t) * next_values_t - values_t
        A_t     = delta_t + gamma * lam * (1 - done_t) * A_{t+1},      returns_t = A_t + values_t

    Returns (advantages, returns), float32 in numpy's case, `rewards`' dtype in torch's.
    """
    as_torch = isinstance(rewards, torch.Tensor)
    arrays = [_to_numpy(x) for x in (rewards, values, next_values, terminated, done)]
    names = ("rewards", "values", "next_values", "terminated", "done")
    length = arrays[0].shape
    for name, arr in zip(names, arrays, strict=True):
        if arr.ndim != 1 or arr.shape != length:
            raise ValueError(f"gae: {name} must be 1-D of length {length}, got shape {arr.shape}")
    r, v, nv = (a.astype(np.float64) for a in arrays[:3])
    term, dn = (a.astype(bool) for a in arrays[3:])
    n = r.shape[0]
    if n and not dn[-1]:
        raise ValueError("gae: done[-1] must be True: the last transition ends its segment")
    if np.any(term & ~dn):
        raise ValueError("gae: terminated[t] without done[t]: an agent that left ends its segment")
    # Where next_values is not used it may hold anything (a NaN placeholder included).
    bootstrap = np.where(term, 0.0, nv)
    delta = r + gamma * bootstrap - v
    carry = np.where(dn, 0.0, gamma * lam)
    adv = np.empty(n, dtype=np.float64)
    # Plain reverse recurrence over Python floats: about 0.1 s for T = 200k (see tests/test_ppo.py).
    acc = 0.0
    delta_l, carry_l = delta.tolist(), carry.tolist()
    for t in range(n - 1, -1, -1):
        acc = delta_l[t] + carry_l[t] * acc
        adv[t] = acc
    ret = adv + v
    if as_torch:
        kind = rewards.dtype if rewards.is_floating_point() else torch.float32
        return (
            torch.as_tensor(adv, dtype=kind, device=rewards.device),
            torch.as_tensor(ret, dtype=kind, device=rewards.device),
        )
    return adv.astype(np.float32), ret.astype(np.float32)


def _to_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


# ---------------------------------------------------------------------------------------- the loss


class LossInputs(NamedTuple):
    """One minibatch's inputs to the PPO loss, each [n]: what the policy being updated gives for the stored
    transitions, and what the rollout stored."""

    new_log_prob: torch.Tensor  # log pi(a | s), the policy being updated
    old_log_prob: torch.Tensor  # log pi_old(a | s), the rollout's
    advantages: torch.Tensor
    new_values: torch.Tensor  # V(s), the critic being updated
    old_values: torch.Tensor  # V_old(s), the rollout's
    returns: torch.Tensor
    entropy: torch.Tensor  # of pi(. | s)


def ppo_loss(
    new_log_prob: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantages: torch.Tensor,
    new_values: torch.Tensor,
    old_values: torch.Tensor,
    returns: torch.Tensor,
    entropy: torch.Tensor,
    cfg: PPOConfig,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Clipped PPO objective of one minibatch (all inputs [n]); returns (loss, stats).

    loss = policy_loss - ent_coef * entropy + vf_coef * value_loss, with
      policy_loss = mean(max(-A r, -A clip(r, 1 - eps, 1 + eps))),  r = exp(new_log_prob - old_log_prob),
      value_loss  = 0.5 mean(max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2)) (clip_vloss),
    A normalised over this minibatch when cfg.norm_adv (left as is for a minibatch of one).
    stats (detached 0-d tensors): loss, policy_loss, value_loss, entropy, approx_kl
    (mean((r - 1) - log r), Schulman's low-variance estimator), clip_fraction (share with |r - 1| > eps).
    """
    inputs = LossInputs(new_log_prob, old_log_prob, advantages, new_values, old_values, returns, entropy)
    policy_part, value_part, stats = ppo_loss_parts(inputs, cfg)
    return policy_part + value_part, stats


def ppo_loss_parts(inputs: LossInputs, cfg: PPOConfig) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """`ppo_loss` as its actor part (policy_loss - ent_coef * entropy), its critic part (vf_coef *
    value_loss) and the stats: the parts apart, for a gradient clipped per part (critic_grad)."""
    new_log_prob, old_log_prob, advantages, new_values, old_values, returns, entropy = inputs
    n = new_log_prob.shape
    for name, x in zip(inputs._fields[1:], inputs[1:], strict=True):
        if x.shape != n:
            raise ValueError(f"ppo_loss: {name} has shape {tuple(x.shape)}, expected {tuple(n)}")
    log_ratio = new_log_prob - old_log_prob
    ratio = log_ratio.exp()
    adv = advantages
    if cfg.norm_adv and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip)).mean()
    value_err = (new_values - returns).square()
    if cfg.clip_vloss:
        clipped = old_values + (new_values - old_values).clamp(-cfg.clip, cfg.clip)
        value_loss = 0.5 * torch.max(value_err, (clipped - returns).square()).mean()
    else:
        value_loss = 0.5 * value_err.mean()
    entropy_mean = entropy.mean()
    policy_part = policy_loss - cfg.ent_coef * entropy_mean
    value_part = cfg.vf_coef * value_loss
    with torch.no_grad():
        stats = {
            "loss": (policy_part + value_part).detach(),
            "policy_loss": policy_loss.detach(),
            "value_loss": value_loss.detach(),
            "entropy": entropy_mean.detach(),
            "approx_kl": ((ratio - 1.0) - log_ratio).mean(),
            "clip_fraction": ((ratio - 1.0).abs() > cfg.clip).float().mean(),
        }
    return policy_part, value_part, stats


# -------------------------------------------------------------------------------------- the update


class RolloutBatch(NamedTuple):
    """One update's transitions, flat over agents and time (T of them), as torch tensors."""

    ownship: torch.Tensor  # [T, OWNSHIP_DIM] float32
    intruders: torch.Tensor  # [T, K_max, INTRUDER_DIM] float32, padded
    mask: torch.Tensor  # [T, K_max] bool, True = real intruder
    n_intruders: torch.Tensor  # [T] long, mask.sum(1)
    actions: torch.Tensor  # [T] long
    log_probs: torch.Tensor  # [T] float32, log pi_old(a | s)
    values: torch.Tensor  # [T] float32, V_old(s)
    advantages: torch.Tensor  # [T] float32
    returns: torch.Tensor  # [T] float32


def _check_batch(batch: RolloutBatch) -> None:
    t = batch.ownship.shape[0]
    expect = {
        "ownship": (t, OWNSHIP_DIM),
        "intruders": (t, batch.mask.shape[1] if batch.mask.ndim == 2 else -1, INTRUDER_DIM),
        "mask": (t, batch.intruders.shape[1] if batch.intruders.ndim == 3 else -1),
        "n_intruders": (t,),
        "actions": (t,),
        "log_probs": (t,),
        "values": (t,),
        "advantages": (t,),
        "returns": (t,),
    }
    for name, shape in expect.items():
        got = tuple(getattr(batch, name).shape)
        if got != shape:
            raise ValueError(f"RolloutBatch.{name} has shape {got}, expected {shape}")
    if batch.mask.dtype != torch.bool:
        raise ValueError(f"RolloutBatch.mask must be bool, got {batch.mask.dtype}")
    if not torch.equal(batch.mask.sum(1), batch.n_intruders.long()):
        raise ValueError("RolloutBatch.n_intruders differs from mask.sum(1)")
    # Padding may hold anything; real entries may not: a NaN there would reach the weights.
    real_intruders = batch.intruders[batch.mask]
    for name, x in (
        ("ownship", batch.ownship),
        ("intruders (real entries)", real_intruders),
        ("log_probs", batch.log_probs),
        ("values", batch.values),
        ("advantages", batch.advantages),
        ("returns", batch.returns),
    ):
        bad = ~torch.isfinite(x)
        if bool(bad.any()):
            raise NonFiniteLossError(
                f"RolloutBatch.{name} holds {int(bad.sum())} non-finite values; nothing was updated. "
                "Look for NaN/inf in the features, rewards or value estimates of the rollout."
            )


def _minibatches(n_intruders: torch.Tensor, cfg: PPOConfig, generator: torch.Generator) -> list[torch.Tensor]:
    """One epoch's minibatch index tensors: a shuffle cut into chunks (the last may be short)."""
    t = n_intruders.shape[0]
    size = cfg.minibatch_size if cfg.num_minibatches == 0 else max(1, math.ceil(t / cfg.num_minibatches))
    order = torch.randperm(t, generator=generator)
    if cfg.bucket_by_intruders:
        # Sort the shuffle by intruder count (stable: random order within a count), cut it into
        # minibatches of neighbouring counts, then visit those in random order.
        order = order[torch.sort(n_intruders[order], stable=True).indices]
        chunks = list(order.split(size))
        visit = torch.randperm(len(chunks), generator=generator).tolist()
        return [chunks[i] for i in visit]
    return list(order.split(size))


def ppo_update(
    model: ActorCritic,
    optimizer: torch.optim.Optimizer,
    batch: RolloutBatch,
    cfg: PPOConfig,
    generator: torch.Generator,
) -> dict[str, Any]:
    """`cfg.epochs` passes of shuffled minibatches of `cfg.minibatch_size` transitions over `batch`.

    `model.act(ownship, intruders, mask, action=...)` scores the stored actions. Each minibatch is
    sliced by index and trimmed to the longest intruder prefix it holds: the same numbers as padding
    every minibatch to K_max (masked keys get zero attention weight), without the padded work.
    `generator` drives the shuffles, so a seeded generator gives the same minibatches. It is a CPU generator
    and the shuffles and trim lengths are worked out on the CPU whatever the model's device, so a run's
    minibatches are the same on every device; the batch's tensors go to the model's device once.

    Raises NonFiniteLossError naming the epoch and minibatch, before `optimizer.step()`, when the loss
    or the gradient norm is not finite (and before any step when the batch itself holds NaN / inf).
    Returns the mean over minibatches of `ppo_loss`'s stats and of the pre-clip gradient norm, plus
    `explained_variance` of the old values and `n_minibatches`.
    """
    _check_batch(batch)
    n_trans = batch.ownship.shape[0]
    if n_trans == 0:
        raise ValueError("ppo_update: the batch holds no transitions")
    # The trim length of each transition: one past its last real intruder (n_intruders when the
    # real intruders come first, as features.observe and the vector env produce them).
    n_intruders = batch.n_intruders.long().cpu()
    slots = torch.arange(1, batch.mask.shape[1] + 1, dtype=torch.long)
    prefix = (batch.mask.cpu().long() * slots).amax(1) if batch.mask.shape[1] else n_intruders
    device = next(model.parameters()).device
    ownship = batch.ownship.float().contiguous().to(device)
    intruders = batch.intruders.float().contiguous().to(device)
    mask = batch.mask.contiguous().to(device)
    actions = batch.actions.long().to(device)
    old_log_probs, old_values = batch.log_probs.float().to(device), batch.values.float().to(device)
    advantages, returns = batch.advantages.float().to(device), batch.returns.float().to(device)
    params = [p for p in model.parameters() if p.requires_grad]

    model.train()
    history: list[dict[str, torch.Tensor]] = []
    detach_before = model.detach_critic
    model.detach_critic = cfg.critic_grad == "detach"
    try:
        for epoch in range(cfg.epochs):
            chunks = _minibatches(n_intruders, cfg, generator)
            for i, idx in enumerate(chunks):
                k_mb = int(prefix.index_select(0, idx).max())
                idx = idx.to(device)
                _, new_log_prob, entropy, new_values = model.act(
                    ownship.index_select(0, idx),
                    intruders[:, :k_mb].index_select(0, idx),
                    mask[:, :k_mb].index_select(0, idx),
                    action=actions.index_select(0, idx),
                )
                policy_part, value_part, stats = ppo_loss_parts(
                    LossInputs(
                        new_log_prob,
                        old_log_probs.index_select(0, idx),
                        advantages.index_select(0, idx),
                        new_values,
                        old_values.index_select(0, idx),
                        returns.index_select(0, idx),
                        entropy,
                    ),
                    cfg,
                )
                loss = policy_part + value_part
                where = f"epoch {epoch + 1}/{cfg.epochs}, minibatch {i + 1}/{len(chunks)}"
                if not bool(torch.isfinite(loss)):
                    parts = ", ".join(f"{k}={float(v):.4g}" for k, v in stats.items())
                    raise NonFiniteLossError(
                        f"non-finite PPO loss at {where} ({parts}); its step was not taken ({len(history)} "
                        "earlier steps of this update were, all finite). The inputs were finite, so the network "
                        "produced it: lower the learning rate or check for exploding weights."
                    )
                optimizer.zero_grad(set_to_none=True)
                if cfg.critic_grad == "separate_clip":
                    grad_norm = _separately_clipped(params, policy_part, value_part, cfg.max_grad_norm, stats)
                else:
                    loss.backward()
                    grad_norm = nn.utils.clip_grad_norm_(params, cfg.max_grad_norm, foreach=True)
                if not bool(torch.isfinite(grad_norm)):
                    optimizer.zero_grad(set_to_none=True)
                    raise NonFiniteLossError(
                        f"non-finite gradient norm at {where} (loss {float(loss.detach()):.4g}); its step was not "
                        f"taken ({len(history)} earlier steps of this update were, all finite)."
                    )
                optimizer.step()
                stats["grad_norm"] = grad_norm.detach()
                history.append(stats)
    finally:
        model.detach_critic = detach_before

    out: dict[str, Any] = {k: float(torch.stack([h[k] for h in history]).mean()) for k in history[0]}
    out["n_minibatches"] = len(history)
    out["explained_variance"] = explained_variance(old_values, returns)
    return out


def _separately_clipped(params: list[nn.Parameter], policy_part: torch.Tensor, value_part: torch.Tensor,
                        max_norm: float, stats: dict[str, torch.Tensor]) -> torch.Tensor:
    """Set each parameter's .grad to the actor part's gradient plus the critic part's, each scaled to a
    global norm of at most max_norm; records both pre-clip norms in stats; returns their sum's norm."""
    grads_pi = torch.autograd.grad(policy_part, params, retain_graph=True, allow_unused=True)
    grads_v = torch.autograd.grad(value_part, params, allow_unused=True)
    g_pi = [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads_pi, strict=True)]
    g_v = [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads_v, strict=True)]
    norms = []
    for grads in (g_pi, g_v):
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
        torch._foreach_mul_(grads, torch.clamp(max_norm / (norm + 1e-6), max=1.0))
        norms.append(norm)
    stats["grad_norm_policy"], stats["grad_norm_value"] = norms[0].detach(), norms[1].detach()
    for p, a, b in zip(params, g_pi, g_v, strict=True):
        p.grad = a + b
    return torch.linalg.vector_norm(torch.stack(norms))


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """1 - Var(target - predicted) / Var(target); NaN when the target is constant."""
    var = float(target.var(unbiased=False)) if target.numel() else 0.0
    if var == 0.0:
        return math.nan
    return 1.0 - float((target - predicted).var(unbiased=False)) / var


# ------------------------------------------------------------------------------- value normalisation


@dataclass
class ValueNormalizer:
    """Running mean and standard deviation of the value targets (PPOConfig.value_norm), MAPPO's ValueNorm.

    The value head predicts normalised values v; the trainer reads V = mean + std * v for GAE and trains the
    head on (R - mean) / std. The statistics are a debiased exponential average over updates with weight
    `beta` on the past, so they follow the returns as the policy improves (a cumulative mean would lag
    behind returns that rise from 0 to about 80 over a run). JSON-able for the checkpoint.
    """

    beta: float = 0.9
    mean_acc: float = 0.0  # the averages' accumulators, before debiasing
    sq_acc: float = 0.0
    weight: float = 0.0  # 1 - beta^(updates seen): the debiasing term
    min_std: float = 1e-2

    def update(self, returns: np.ndarray | torch.Tensor) -> None:
        r = _to_numpy(returns).astype(np.float64)
        if r.size == 0:
            return
        self.mean_acc = self.beta * self.mean_acc + (1.0 - self.beta) * float(r.mean())
        self.sq_acc = self.beta * self.sq_acc + (1.0 - self.beta) * float(np.square(r).mean())
        self.weight = self.beta * self.weight + (1.0 - self.beta)

    @property
    def mean(self) -> float:
        return self.mean_acc / self.weight if self.weight > 0.0 else 0.0

    @property
    def std(self) -> float:
        if self.weight <= 0.0:
            return 1.0
        var = self.sq_acc / self.weight - self.mean**2
        return max(math.sqrt(max(var, 0.0)), self.min_std)

    def normalize(self, x):
        return (x - self.mean) / self.std

    def denormalize(self, x):
        return x * self.std + self.mean

    def to_dict(self) -> dict[str, float]:
        return {"beta": self.beta, "mean_acc": self.mean_acc, "sq_acc": self.sq_acc, "weight": self.weight,
                "min_std": self.min_std}
