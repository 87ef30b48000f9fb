"""Actor-critic networks over the paper's ownship and intruder features (Aziz & Wei, Section IV).

Two architectures behind one interface (`ActorCritic`):

- `TransformerPolicy`, the paper's: a learnable base token, concatenated with the ownship features and
  passed through Linear -> GELU -> LayerNorm, is the ownship-conditioned `[CLS]` token; each intruder is
  Linear -> LayerNorm, one token each. `[CLS]` and the intruder tokens go through an M-layer encoder
  (post-norm like BERT and `nn.TransformerEncoderLayer`, GELU, no dropout, padded keys masked). The final
  `[CLS]` feeds a policy head (logits) and a value head (scalar).
- `AttentionPolicy`, the pure-attention baseline of Brittain & Wei (2022): ownship and intruder MLP
  encoders, one ownship-query additive attention over the intruder encodings giving a context vector,
  `[ownship encoding, context]` through dense layers to the same two heads.

Inputs, for a batch of B agents padded to K intruders (K may be 0), in `marl_sa.core.obs_spec`'s columns:
    ownship    [B, OWNSHIP_DIM]      float32  [cas_mps, (cas - desired)_mps]; the paper's network sees
                                              |cas - desired| (the default), `signed_speed_deviation` keeps the sign
    intruders  [B, K, INTRUDER_DIM]  float32  [d - r_nmac (m), d - r_pz (m), sin, cos, los, v_radial,
                                              v_tangential (m/s)]
    mask       [B, K]                bool     True = a real intruder, False = padding (its features are ignored)

Feature scaling is the networks' first step, so every caller hands over SI features: each column is divided
by the scale the spec names for it, distances by `dist_scale_m`, speeds by `speed_scale_mps`, sin / cos / los
pass as they are.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from marl_sa.core.obs_spec import (
    DIST_SCALE_M,
    INTRUDER_DIM,
    INTRUDER_SCALES,
    OWNSHIP_DIM,
    OWNSHIP_SCALES,
    SPEED_SCALE_MPS,
    Ownship,
    inverse_scales,
)

KINDS = ("transformer", "attention")
DEVICES = ("cpu", "cuda", "auto")  # where a network runs (resolve_device)


@dataclass
class PolicyConfig:
    """Architecture of a policy; JSON-able, stored beside the weights in every checkpoint."""

    kind: str = "transformer"  # "transformer" (the paper's) or "attention" (Brittain & Wei baseline)
    layers: int = 1  # encoder layers M (the paper trains 1, 2 and 3); unused by "attention"
    d_model: int = 128  # token / embedding width (both kinds)
    ffn: int = 512  # encoder feed-forward width; unused by "attention"
    heads: int = 16  # attention heads; unused by "attention" (one additive head)
    n_actions: int = 3  # 0 = -5 kt, 1 = hold, 2 = +5 kt
    dist_scale_m: float = DIST_SCALE_M  # distance features are divided by this (5 NM)
    speed_scale_mps: float = SPEED_SCALE_MPS  # speed features are divided by this (140 kt)
    attn_hidden: int = 256  # "attention" only: width of the dense layers after the context vector
    # False is the paper's ownship feature |cas - desired|. True keeps the sign, which the paper's feature
    # hides: at 95 kt and 15 kt off, a desired 80 kt and a desired 110 kt look the same, so the policy cannot
    # know which way to recover once a conflict has passed (experiments/probe_speed_recovery.py).
    signed_speed_deviation: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"PolicyConfig.kind must be one of {KINDS}, got {self.kind!r}")
        for name in ("layers", "d_model", "ffn", "heads", "n_actions", "attn_hidden"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"PolicyConfig.{name} must be a positive int, got {value!r}")
        if not isinstance(self.signed_speed_deviation, bool):
            raise ValueError(f"PolicyConfig.signed_speed_deviation must be a bool, got {self.signed_speed_deviation!r}")
        if self.d_model % self.heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by heads ({self.heads})")
        for name in ("dist_scale_m", "speed_scale_mps"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"PolicyConfig.{name} must be a positive finite number, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        """Inverse of `to_dict`; unknown keys are an error (a config from another program or version)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown PolicyConfig keys {unknown}; known keys are {sorted(known)}")
        return cls(**data)


def _check_inputs(ownship: torch.Tensor, intruders: torch.Tensor, mask: torch.Tensor) -> None:
    if ownship.ndim != 2 or ownship.shape[1] != OWNSHIP_DIM:
        raise ValueError(f"ownship must be [B, {OWNSHIP_DIM}], got {tuple(ownship.shape)}")
    batch = ownship.shape[0]
    if intruders.ndim != 3 or intruders.shape[0] != batch or intruders.shape[2] != INTRUDER_DIM:
        raise ValueError(f"intruders must be [{batch}, K, {INTRUDER_DIM}], got {tuple(intruders.shape)}")
    if mask.shape != intruders.shape[:2] or mask.dtype != torch.bool:
        raise ValueError(
            f"mask must be a bool tensor [{batch}, {intruders.shape[1]}], got {mask.dtype} {tuple(mask.shape)}"
        )


class ActorCritic(nn.Module):
    """Common interface: `forward` gives logits and values, `act` samples / scores actions."""

    cfg: PolicyConfig
    # True while the PPO update trains the critic on a detached encoder output (PPOConfig.critic_grad
    # "detach"): the values are the same numbers, only the value loss no longer reaches the encoder.
    detach_critic: bool = False
    # Buffers (register_buffer below), declared for the type checker.
    ownship_scale: torch.Tensor
    intruder_scale: torch.Tensor

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        # Buffers, not parameters and not saved: they follow from the config stored with the weights.
        for name, scales in (("ownship_scale", OWNSHIP_SCALES), ("intruder_scale", INTRUDER_SCALES)):
            factors = inverse_scales(scales, cfg.dist_scale_m, cfg.speed_scale_mps)
            self.register_buffer(name, torch.tensor(factors, dtype=torch.float32), persistent=False)

    def scale_ownship(self, ownship: torch.Tensor) -> torch.Tensor:
        """The ownship columns scaled, the speed deviation as the config says (the paper's: its absolute value)."""
        if self.cfg.signed_speed_deviation:
            return ownship * self.ownship_scale
        folded = ownship.clone()
        folded[:, Ownship.SPEED_DEVIATION_MPS] = ownship[:, Ownship.SPEED_DEVIATION_MPS].abs()
        return folded * self.ownship_scale

    def scale_inputs(
        self, ownship: torch.Tensor, intruders: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Scaled features; padded intruder slots are zeroed so their content (even NaN) cannot leak."""
        _check_inputs(ownship, intruders, mask)
        own = self.scale_ownship(ownship)
        intr = torch.where(mask.unsqueeze(-1), intruders * self.intruder_scale, 0.0)
        return own, intr

    def forward(
        self, ownship: torch.Tensor, intruders: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits [B, n_actions], value [B])."""
        raise NotImplementedError

    def act(
        self,
        ownship: torch.Tensor,
        intruders: torch.Tensor,
        mask: torch.Tensor,
        action: torch.Tensor | None = None,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(action [B] long, log_prob [B], entropy [B], value [B]).

        With `action` given it is scored (the PPO update); otherwise it is the argmax when
        `deterministic`, else a sample drawn with `generator` (the global torch RNG when None).
        """
        logits, value = self(ownship, intruders, mask)
        return (*act_on_logits(logits, action, deterministic, generator), value)

    def action_logits(self, ownship: torch.Tensor, intruders: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The policy's logits [B, n_actions] alone, for acting: the plugin and the fast evaluation."""
        return self(ownship, intruders, mask)[0]


def act_on_logits(
    logits: torch.Tensor,
    action: torch.Tensor | None = None,
    deterministic: bool = False,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(action [B] long, log_prob [B], entropy [B]) of the categorical policy with `logits` [B, A], as
    `ActorCritic.act` gives them: `action` scored when given, else the argmax or a sample drawn with
    `generator`. Apart from the network so that a network on the GPU can be sampled on the CPU, where the
    run's seeded RNG is."""
    log_p = F.log_softmax(logits, dim=-1)  # [B, A]
    p = log_p.exp()
    if action is None:
        if deterministic:
            action = logits.argmax(dim=-1)
        else:
            action = torch.multinomial(p, 1, generator=generator).squeeze(-1)
    log_prob = log_p.gather(-1, action.long().unsqueeze(-1)).squeeze(-1)
    entropy = -(p * log_p).sum(dim=-1)
    return action, log_prob, entropy


def _init_heads(policy_head: nn.Linear, value_head: nn.Linear) -> None:
    # CleanRL's choice: a near-uniform initial policy and a unit-scale value head.
    nn.init.orthogonal_(policy_head.weight, gain=0.01)
    nn.init.zeros_(policy_head.bias)
    nn.init.orthogonal_(value_head.weight, gain=1.0)
    nn.init.zeros_(value_head.bias)


class EncoderLayer(nn.Module):
    """Post-norm transformer encoder layer: the arithmetic of `nn.TransformerEncoderLayer(d, heads, ffn,
    dropout=0, activation="gelu", batch_first=True)`, on packed tokens.

    Tokens arrive packed, `[M, d]` with the padding left out, so the projections, the feed-forward block
    and the layer norms cost only what the real tokens cost; only the attention itself runs on the padded
    `[B, S]` grid (`scaled_dot_product_attention`, padded keys masked). `pos[m]` is packed token m's flat
    index `b * S + s` in that grid; the first B packed rows are the `[CLS]` tokens (s = 0).

    With `cls_only` only the `[CLS]` queries are computed, over the packed keys without any grid (see
    `_cls_attention`), and only the `[CLS]` rows go through the rest of the layer: in the last layer that
    is the same `[CLS]` output for a fraction of the work.
    """

    def __init__(self, d_model: int, heads: int, ffn: int) -> None:
        super().__init__()
        self.heads = heads
        self.attn_in = nn.Linear(d_model, 3 * d_model)  # packed q, k, v projections
        self.attn_out = nn.Linear(d_model, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.ff_in = nn.Linear(d_model, ffn)
        self.ff_out = nn.Linear(ffn, d_model)
        self.norm2 = nn.LayerNorm(d_model)
        nn.init.xavier_uniform_(self.attn_in.weight)  # as nn.MultiheadAttention does
        nn.init.zeros_(self.attn_in.bias)
        nn.init.zeros_(self.attn_out.bias)

    def forward(
        self,
        x: torch.Tensor,
        pos: torch.Tensor,
        grid: tuple[int, int],
        key_mask: torch.Tensor | None,
        cls_only: bool = False,
    ) -> torch.Tensor:
        """x [M, d] packed, pos [M] long, grid = (B, S), key_mask [B, 1, 1, S] bool (True = attend) or None.

        Returns [M, d] packed, or with `cls_only` the B `[CLS]` rows [B, d].
        """
        batch, seq = grid
        d = x.shape[1]
        h, dh = self.heads, d // self.heads
        if cls_only:
            a = self._cls_attention(x, pos // seq, batch)
            x = x[:batch]
        else:
            qkv = _unpack(self.attn_in(x), pos, grid).view(batch, seq, 3, h, dh)
            q, k, v = qkv.unbind(2)
            a = F.scaled_dot_product_attention(
                q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=key_mask
            )  # [B, h, S, dh]
            a = a.transpose(1, 2).reshape(-1, d).index_select(0, pos)  # packed [M, d]; padded queries dropped
        x = self.norm1(x + self.attn_out(a))
        return self.norm2(x + self.ff_out(F.gelu(self.ff_in(x))))

    def _cls_attention(self, x: torch.Tensor, seg: torch.Tensor, batch: int) -> torch.Tensor:
        """Multi-head attention of each `[CLS]` query over its own sequence's packed tokens, [B, d].

        One query per sequence: a softmax per sequence over the packed keys (seg[m] = sequence of token m)
        needs no padded [B, S] grid, which for one query costs more in zero fills and copies than the
        arithmetic: faster than `scaled_dot_product_attention` on the grid for a whole PPO minibatch step
        (experiments/bench_update.py; docs/performance.md). Every sequence holds its `[CLS]` key, so
        no softmax is empty.
        """
        d = x.shape[1]
        w, b = self.attn_in.weight, self.attn_in.bias
        return self._attend(F.linear(x[:batch], w[:d], b[:d]), F.linear(x, w[d:], b[d:]), seg, batch)

    def cls_output(self, cls: torch.Tensor, token_kv: torch.Tensor, seg: torch.Tensor) -> torch.Tensor:
        """This layer's `cls_only` output [B, d] from the `[CLS]` rows [B, d] and the key/value projections
        [N, 2d] of the intruder tokens (packed; seg[n] = sequence of token n), computed by the caller."""
        batch, d = cls.shape
        w, b = self.attn_in.weight, self.attn_in.bias
        kv = torch.cat([F.linear(cls, w[d:], b[d:]), token_kv])
        seg = torch.cat([torch.arange(batch, device=cls.device), seg])
        x = self.norm1(cls + self.attn_out(self._attend(F.linear(cls, w[:d], b[:d]), kv, seg, batch)))
        return self.norm2(x + self.ff_out(F.gelu(self.ff_in(x))))

    def _attend(self, q: torch.Tensor, kv: torch.Tensor, seg: torch.Tensor, batch: int) -> torch.Tensor:
        """The heads' attention [B, d] of the B queries q [B, d] (unscaled) over the packed keys and values
        kv [M, 2d] of their sequences (seg [M])."""
        d = q.shape[1]
        h, dh = self.heads, d // self.heads
        k, v = kv[:, :d], kv[:, d:]
        q = q * (1.0 / math.sqrt(dh))
        scores = (q.index_select(0, seg) * k).view(-1, h, dh).sum(-1)  # [M, h]
        # Shift by each sequence's largest score (a constant for the softmax, so outside autograd).
        top = scores.new_full((batch, h), -math.inf).scatter_reduce(
            0, seg[:, None].expand(-1, h), scores.detach(), "amax")
        e = (scores - top.index_select(0, seg)).exp()
        weights = e / e.new_zeros(batch, h).index_add(0, seg, e).index_select(0, seg)
        return q.new_zeros(batch, h, dh).index_add(0, seg, weights[:, :, None] * v.view(-1, h, dh)).view(batch, d)


def _unpack(packed: torch.Tensor, pos: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Packed rows [M, c] onto the zero-padded grid [B * S, c]."""
    batch, seq = grid
    return packed.new_zeros(batch * seq, packed.shape[1]).index_copy(0, pos, packed)


class TransformerPolicy(ActorCritic):
    """The paper's network: ownship-conditioned `[CLS]` + intruder tokens through an M-layer encoder.

    Same output as the plain padded computation (tokens [B, 1 + K, d] through `nn.TransformerEncoder`
    with a key padding mask, `[CLS]` at index 0), which tests/test_policy.py checks.
    """

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__(cfg)
        d = cfg.d_model
        self.base_token = nn.Parameter(torch.randn(d))  # standard Gaussian, as the paper says
        self.cls_proj = nn.Linear(d + OWNSHIP_DIM, d)
        self.cls_norm = nn.LayerNorm(d)
        self.intruder_proj = nn.Linear(INTRUDER_DIM, d)
        self.intruder_norm = nn.LayerNorm(d)
        self.encoder = nn.ModuleList(EncoderLayer(d, cfg.heads, cfg.ffn) for _ in range(cfg.layers))
        self.policy_head = nn.Linear(d, cfg.n_actions)
        self.value_head = nn.Linear(d, 1)
        _init_heads(self.policy_head, self.value_head)

    def encode(self, ownship: torch.Tensor, intruders: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The final `[CLS]` token [B, d]."""
        _check_inputs(ownship, intruders, mask)
        batch, n_slots = mask.shape
        seq = 1 + n_slots
        device = mask.device
        real = mask.reshape(-1).nonzero().squeeze(1)  # [N] flat [B, K] index of each real intruder
        # Only real intruders are read: whatever the padding holds (even NaN) cannot reach the output.
        intr = intruders.reshape(-1, INTRUDER_DIM).index_select(0, real) * self.intruder_scale  # [N, INTRUDER_DIM]
        own = self.scale_ownship(ownship)
        base = self.base_token.expand(batch, -1)  # [B, d]
        cls = self.cls_norm(F.gelu(self.cls_proj(torch.cat([base, own], dim=-1))))  # [B, d]
        tokens = self.intruder_norm(self.intruder_proj(intr))  # [N, d]
        x = torch.cat([cls, tokens], dim=0)  # packed [M = B + N, d], [CLS] rows first
        # Grid position b * S + s of each packed token: [CLS] at s = 0, intruder slot j at s = 1 + j.
        pos = torch.cat([torch.arange(batch, device=device) * seq, real + real // max(n_slots, 1) + 1])
        if real.numel() == batch * n_slots or len(self.encoder) == 1:
            key_mask = None  # nothing padded (K = 0 included), or only the grid-free [CLS] layer
        else:
            # [CLS] is always a valid key, so no attention row is ever fully masked (pytorch#41508).
            cls_key = torch.ones(batch, 1, dtype=torch.bool, device=device)
            key_mask = torch.cat([cls_key, mask], dim=1)[:, None, None, :]  # [B, 1, 1, S]
        last = len(self.encoder) - 1
        for i, layer in enumerate(self.encoder):
            x = layer(x, pos, (batch, seq), key_mask, cls_only=i == last)
        return x  # [B, d]: the last layer returns the [CLS] rows only

    def forward(
        self, ownship: torch.Tensor, intruders: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        cls = self.encode(ownship, intruders, mask)
        return self.policy_head(cls), self.value_head(cls.detach() if self.detach_critic else cls).squeeze(-1)

    def action_logits(self, ownship: torch.Tensor, intruders: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The policy's logits alone. With one encoder layer and no autograd, the intruder tokens' keys and
        values come from `_folded_token_kv`: the same function of the features in a fraction of the work."""
        if len(self.encoder) != 1 or torch.is_grad_enabled():
            return super().action_logits(ownship, intruders, mask)
        _check_inputs(ownship, intruders, mask)
        batch, n_slots = mask.shape
        real = mask.reshape(-1).nonzero().squeeze(1)
        intr = intruders.reshape(-1, INTRUDER_DIM).index_select(0, real)  # [N, INTRUDER_DIM], unscaled
        base = self.base_token.expand(batch, -1)
        cls = self.cls_norm(F.gelu(self.cls_proj(torch.cat([base, self.scale_ownship(ownship)], dim=-1))))
        seg = real // max(n_slots, 1)
        first: EncoderLayer = self.encoder[0]  # type: ignore[assignment]  # nn.ModuleList's items are typed Module
        return self.policy_head(first.cls_output(cls, self._folded_token_kv(intr), seg))

    def _folded_token_kv(self, intr: torch.Tensor) -> torch.Tensor:
        """The first layer's key/value projections [N, 2d] of intruder features [N, INTRUDER_DIM] (unscaled),
        W_kv LayerNorm(W_p (x * scale) + b_p) + b_kv, through the features' 8 dimensions instead of d.

        The token before the layer norm is affine in the features, y = W x + b, and so is its centred form,
        y - mean(y) = C x + c. The norm divides that by sigma(x) = sqrt(|C x + c|^2 / d + eps), a quadratic
        form of [x, 1], and applies gamma and beta; so W_kv LN(y) + b_kv = (G [x, 1]) / sigma(x) + k0, with
        G = W_kv diag(gamma) [C, c] [2d, 8] and k0 = W_kv beta + b_kv. Exact algebra; only rounding differs
        from `encode` (tests/test_policy.py holds the two together)."""
        g, k0, quad = self._folded_weights()
        x1 = torch.cat([intr, intr.new_ones(intr.shape[0], 1)], dim=1)  # [N, F + 1]
        x1d = x1.double()
        inv_sigma = ((x1d @ quad * x1d).sum(1) / self.cfg.d_model + self.intruder_norm.eps).rsqrt().to(intr.dtype)
        return torch.addmm(k0, x1 * inv_sigma[:, None], g.T)

    def _folded_weights(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(G [2d, F + 1], k0 [2d], quad [F + 1, F + 1] float64) of `_folded_token_kv`, computed once per state
        of the weights they come from: acting calls this every second, and the weights change only when an
        optimiser step or a load writes them (which bumps their tensors' versions, the cache's key)."""
        d = self.cfg.d_model
        norm = self.intruder_norm
        layer: EncoderLayer = self.encoder[0]  # type: ignore[assignment]  # nn.ModuleList's items are typed Module
        sources = (self.intruder_proj.weight, self.intruder_proj.bias, self.intruder_scale, norm.weight,
                   norm.bias, layer.attn_in.weight, layer.attn_in.bias)
        key = tuple((t.data_ptr(), t._version, t.device) for t in sources)
        cached = getattr(self, "_folded_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        w_p = self.intruder_proj.weight * self.intruder_scale  # [d, F]
        b_p = self.intruder_proj.bias
        centred = torch.cat([w_p - w_p.mean(0, keepdim=True), (b_p - b_p.mean())[:, None]], dim=1)  # [d, F + 1]
        w_kv, b_kv = layer.attn_in.weight[d:], layer.attn_in.bias[d:]
        folded = ((w_kv * norm.weight) @ centred,  # G
                  w_kv @ norm.bias + b_kv,  # k0
                  centred.double().T @ centred.double())  # |C x + c|^2 = [x, 1] quad [x, 1]
        self._folded_cache = (key, folded)
        return folded


class AttentionPolicy(ActorCritic):
    """Pure-attention baseline after Brittain & Wei (2022), on this project's features.

    ownship -> MLP -> h_o [B, d]; each intruder -> MLP -> h_j [B, K, d];
    e_j = w . tanh(W_q h_o + W_k h_j) (additive attention, one head, ownship as the query),
    alpha = softmax over the real intruders, c = sum_j alpha_j h_j (c = 0 with no intruders);
    [h_o, c] -> two dense layers -> policy logits and value.
    """

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__(cfg)
        d, hidden = cfg.d_model, cfg.attn_hidden
        self.ownship_enc = nn.Sequential(nn.Linear(OWNSHIP_DIM, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU())
        self.intruder_enc = nn.Sequential(nn.Linear(INTRUDER_DIM, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU())
        self.attn_query = nn.Linear(d, d, bias=False)
        self.attn_key = nn.Linear(d, d)
        self.attn_score = nn.Linear(d, 1, bias=False)
        self.trunk = nn.Sequential(nn.Linear(2 * d, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.policy_head = nn.Linear(hidden, cfg.n_actions)
        self.value_head = nn.Linear(hidden, 1)
        _init_heads(self.policy_head, self.value_head)

    def forward(
        self, ownship: torch.Tensor, intruders: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        own, intr = self.scale_inputs(ownship, intruders, mask)
        h_o = self.ownship_enc(own)  # [B, d]
        h_j = self.intruder_enc(intr)  # [B, K, d]
        e = self.attn_score(torch.tanh(self.attn_query(h_o).unsqueeze(1) + self.attn_key(h_j)))  # [B, K, 1]
        e = e.squeeze(-1).masked_fill(~mask, torch.finfo(e.dtype).min)  # finite: no NaN on empty rows
        alpha = torch.softmax(e, dim=-1) * mask  # padded weights exactly 0; an empty row all 0
        context = torch.bmm(alpha.unsqueeze(1), h_j).squeeze(1)  # [B, d]
        z = self.trunk(torch.cat([h_o, context], dim=-1))
        return self.policy_head(z), self.value_head(z.detach() if self.detach_critic else z).squeeze(-1)


def make_policy(cfg: PolicyConfig) -> ActorCritic:
    """A freshly initialised policy of `cfg.kind` (uses the global torch RNG: seed it first)."""
    if cfg.kind == "transformer":
        return TransformerPolicy(cfg)
    if cfg.kind == "attention":
        return AttentionPolicy(cfg)
    raise ValueError(f"unknown policy kind {cfg.kind!r}; expected one of {KINDS}")


def compile_encoder(model: ActorCritic) -> ActorCritic:
    """Compile each encoder layer of a transformer policy with `torch.compile` (TorchInductor fuses its
    element-wise work into generated C++ loops; that needs a C++ compiler, and the first calls compile for some
    seconds). The same arithmetic up to rounding; parameters, `state_dict` and checkpoints are unchanged (the
    layers' `forward` is replaced on the instance). The attention baseline has no encoder layers: unchanged.
    Shapes vary with the traffic, so the layers are compiled for dynamic shapes."""
    for layer in getattr(model, "encoder", ()):
        layer.forward = torch.compile(layer.forward, dynamic=True, fullgraph=True)
    return model


def policy_actions(
    model: ActorCritic,
    ownship_np: np.ndarray,
    intruders_np: np.ndarray,
    mask_np: np.ndarray,
    deterministic: bool = True,
    generator: torch.Generator | None = None,
) -> np.ndarray:
    """Actions (int64 [B], 0 / 1 / 2) for numpy features, as the BlueSky plugin needs them: the most likely
    action when `deterministic`, else one drawn from the policy with `generator` (a CPU generator: the
    network runs on its own device, the draw on the CPU)."""
    ownship, intruders, mask = _feature_tensors(model, ownship_np, intruders_np, mask_np)
    if ownship.ndim == 2 and ownship.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    with torch.inference_mode():
        logits = model.action_logits(ownship, intruders, mask)
        action, _, _ = act_on_logits(logits.cpu(), deterministic=deterministic, generator=generator)
    return action.numpy().astype(np.int64)


def policy_probabilities(model: ActorCritic, ownship_np: np.ndarray, intruders_np: np.ndarray,
                         mask_np: np.ndarray) -> np.ndarray:
    """The policy's action probabilities (float64 [B, n_actions]) for numpy features, on the CPU: for a caller
    that draws its own actions (one generator per episode, so that a draw does not depend on the batch)."""
    ownship, intruders, mask = _feature_tensors(model, ownship_np, intruders_np, mask_np)
    if ownship.ndim == 2 and ownship.shape[0] == 0:
        return np.zeros((0, model.cfg.n_actions), dtype=np.float64)
    with torch.inference_mode():
        return torch.softmax(model.action_logits(ownship, intruders, mask).cpu().double(), dim=-1).numpy()


def _feature_tensors(model: ActorCritic, ownship_np, intruders_np, mask_np) -> tuple[torch.Tensor, ...]:
    """Numpy features as the tensors ``model`` takes, on its device."""
    device = next(model.parameters()).device
    return (torch.as_tensor(np.asarray(ownship_np, dtype=np.float32), device=device),
            torch.as_tensor(np.asarray(intruders_np, dtype=np.float32), device=device),
            torch.as_tensor(np.asarray(mask_np, dtype=bool), device=device))


def advising_threads() -> int:
    """Torch threads for acting (the plugin's advisories, the fast evaluation's batched forward pass): 1 unless
    ``MARL_SA_TORCH_THREADS`` says otherwise.

    Acting is a small batch once a simulated second, and BlueSky nodes, evaluation workers and training runs
    share the cores: on a loaded machine two threads wait for each other at every op's barrier, and a cycle
    takes many times longer than on one (docs/performance.md). Parallelism comes from processes instead.
    """
    value = os.environ.get("MARL_SA_TORCH_THREADS", "1")
    try:
        return max(1, int(value))
    except ValueError:
        return 1


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Torch's intra-op thread count set to ``n`` inside the block, and back to what it was after it."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def resolve_device(name: str) -> torch.device:
    """The torch device of a `--device` choice (DEVICES): "auto" is CUDA where torch sees a GPU, else the CPU.
    Raises ValueError, in one line that says what to do, for "cuda" where torch sees none."""
    if name not in DEVICES:
        raise ValueError(f"device must be one of {', '.join(DEVICES)}, got {name!r}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        build = f"a CUDA {torch.version.cuda} build" if torch.version.cuda else "a CPU-only build"
        raise ValueError(f"cuda asked for, but torch {torch.__version__} ({build}) sees no CUDA device: give cpu "
                         "or auto, or install torch for your CUDA (README)")
    return torch.device(name)
