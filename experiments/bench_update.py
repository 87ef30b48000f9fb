"""Time the PPO update phase: a naive implementation against `marl_sa.rl.ppo.ppo_update`.

    .venv/bin/python experiments/bench_update.py [--transitions 60000] [--layers 1] [--epochs 4]

A synthetic rollout with intruder counts like the training sector's (mean about 4.6, max 19, about half
of the transitions with 0-3 intruders) goes through `epochs` passes of 128-transition minibatches:

- naive: `nn.TransformerEncoder` (PyTorch's layers, same architecture and weights shapes), every
  minibatch padded to K_max = 19 and converted from numpy on the fly, `torch.distributions.Categorical`,
  plain Adam: what a first CleanRL-style port looks like.
- ppo_update: tensors prepared once, minibatches sliced by index and trimmed to their own longest
  intruder list, packed tokens, `[CLS]`-only last layer, foreach Adam and clipping.
- ppo_update --bucket: the same with `bucket_by_intruders=True` (different sampling semantics: shown for
  its cost only).
- with `--num-minibatches N`, then: ppo_update with N minibatches an epoch (the trainer's `--num-minibatches`)
  against `--minibatch`-transition minibatches, in `--rounds` alternating rounds of one epoch over the whole
  rollout, wall and CPU time per transition; `--transitions 155000` is the paper's update.
- with `--compile`, then: ppo_update with the encoder layers compiled (`policy.compile_encoder`, the trainer's
  `--compile`) against ppo_update as it is, in `--rounds` alternating rounds of one epoch over the first
  `--compile-transitions` transitions, after one compiling round each: the median of the rounds' ratios is
  what a shared machine's drifting load leaves alone.

Effective GFLOP/s counts the forward + backward (3x forward) FLOPs of the full model on the real tokens
only (no padding, every query in every layer), the same numerator for every row: it is a rate of
useful work, so its ratio between rows is their speed ratio.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM, Intruder, Ownship
from marl_sa.core.units import R_NMAC_M, R_PZ_M
from marl_sa.rl.policy import PolicyConfig, compile_encoder, make_policy
from marl_sa.rl.ppo import PPOConfig, RolloutBatch, make_optimizer, ppo_loss, ppo_update

K_MAX = 19
PAPER_TRANSITIONS = 140_000  # about 8 environments x 4096 s of every agent's transitions


def synthetic_rollout(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Padded numpy arrays shaped like the vector environment's output."""
    counts = np.minimum(rng.negative_binomial(1.5, 1.5 / 6.1, n), K_MAX)
    counts[0] = K_MAX
    mask = np.arange(K_MAX)[None, :] < counts[:, None]
    d = rng.uniform(0.0, 60 * 1852.0, (n, K_MAX))
    theta = rng.uniform(-np.pi, np.pi, (n, K_MAX))
    columns = {
        Intruder.D_NMAC_M: d - R_NMAC_M,
        Intruder.D_PZ_M: d - R_PZ_M,
        Intruder.SIN_BEARING: np.sin(theta),
        Intruder.COS_BEARING: np.cos(theta),
        Intruder.LOS: (d <= R_PZ_M).astype(float),
        Intruder.V_RADIAL_MPS: rng.normal(0, 40, (n, K_MAX)),
        Intruder.V_TANGENTIAL_MPS: rng.normal(0, 40, (n, K_MAX)),
    }
    intruders = np.stack([columns[c] for c in Intruder], axis=-1).astype(np.float32)
    intruders[~mask] = 0.0
    own = {Ownship.CAS_MPS: rng.uniform(0, 72, n), Ownship.SPEED_DEVIATION_MPS: np.abs(rng.normal(0, 10, n))}
    ownship = np.stack([own[c] for c in Ownship], -1).astype(np.float32)
    return {"ownship": ownship, "intruders": intruders, "mask": mask, "n_intruders": counts}


def model_flops(counts: np.ndarray, cfg: PolicyConfig) -> float:
    """Forward + backward FLOPs (3x forward) of the full model on the real tokens of these transitions."""
    d, f = cfg.d_model, cfg.ffn
    s = counts.astype(np.float64) + 1.0  # tokens: [CLS] + intruders
    per_layer = 2 * s * d * 3 * d + 2 * 2 * s * s * d + 2 * s * d * d + 2 * 2 * s * d * f
    embed = 2 * (d + OWNSHIP_DIM) * d + 2 * counts * INTRUDER_DIM * d + 2 * d * (cfg.n_actions + 1)
    return float(3.0 * np.sum(cfg.layers * per_layer + embed))


class NaivePolicy(nn.Module):
    """The paper's network on PyTorch's own encoder, with every sequence padded to K_max."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        ref = make_policy(cfg)  # borrow the embeddings, heads and feature scales
        self.base_token, self.cls_proj, self.cls_norm = ref.base_token, ref.cls_proj, ref.cls_norm
        self.intruder_proj, self.intruder_norm = ref.intruder_proj, ref.intruder_norm
        self.policy_head, self.value_head = ref.policy_head, ref.value_head
        self.register_buffer("ownship_scale", ref.ownship_scale)
        self.register_buffer("intruder_scale", ref.intruder_scale)
        layer = nn.TransformerEncoderLayer(
            cfg.d_model, cfg.heads, cfg.ffn, dropout=0.0, activation="gelu", batch_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)

    def forward(self, ownship, intruders, mask):
        own = ownship * self.ownship_scale
        intr = torch.where(mask[..., None], intruders * self.intruder_scale, 0.0)
        base = self.base_token.expand(len(own), -1)
        cls = self.cls_norm(F.gelu(self.cls_proj(torch.cat([base, own], -1))))
        tokens = torch.cat([cls[:, None], self.intruder_norm(self.intruder_proj(intr))], 1)
        pad = torch.cat([torch.zeros(len(own), 1, dtype=torch.bool), ~mask], 1)
        out = self.encoder(tokens, src_key_padding_mask=pad)[:, 0]
        return self.policy_head(out), self.value_head(out).squeeze(-1)


def naive_update(model, optimizer, data, extra, cfg: PPOConfig, rng: np.random.Generator, limit=None) -> int:
    """CleanRL-shaped loop over numpy data; returns the number of minibatches run."""
    n = len(data["ownship"])
    done = 0
    for _ in range(cfg.epochs):
        perm = rng.permutation(n)
        for start in range(0, n, cfg.minibatch_size):
            if limit is not None and done >= limit:
                return done
            idx = perm[start : start + cfg.minibatch_size]
            ownship = torch.as_tensor(data["ownship"][idx])
            intruders = torch.as_tensor(data["intruders"][idx])
            mask = torch.as_tensor(data["mask"][idx])
            logits, values = model(ownship, intruders, mask)
            dist = torch.distributions.Categorical(logits=logits)
            actions = torch.as_tensor(extra["actions"][idx])
            loss, _ = ppo_loss(
                dist.log_prob(actions),
                torch.as_tensor(extra["log_probs"][idx]),
                torch.as_tensor(extra["advantages"][idx]),
                values,
                torch.as_tensor(extra["values"][idx]),
                torch.as_tensor(extra["returns"][idx]),
                dist.entropy(),
                cfg,
            )
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
            optimizer.step()
            done += 1
    return done


def matmul_gflops() -> float:
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    for _ in range(3):
        a @ b
    start = time.perf_counter()
    for _ in range(20):
        a @ b
    return 20 * 2 * 1024**3 / (time.perf_counter() - start) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--transitions", type=int, default=60_000, help="rollout size (default 60000)")
    parser.add_argument("--layers", type=int, default=1, help="encoder layers (default 1)")
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--minibatch", type=int, default=128)
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    parser.add_argument(
        "--naive-transitions",
        type=int,
        default=20_000,
        help="the naive row runs on the first N transitions only (default 20000; its rate is what counts)",
    )
    parser.add_argument("--no-bucket", action="store_true", help="skip the bucket_by_intruders row")
    parser.add_argument("--num-minibatches", type=int, default=0,
                        help="also compare N minibatches an epoch against --minibatch transitions (alternating rounds)")
    parser.add_argument("--compile", action="store_true", help="also compare the compiled encoder (alternating rounds)")
    parser.add_argument("--rounds", type=int, default=15, help="--compile: alternating rounds (default 15)")
    parser.add_argument("--compile-transitions", type=int, default=4000,
                        help="--compile: transitions per round (default 4000)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    pcfg = PolicyConfig(layers=args.layers)
    ppo_cfg = PPOConfig(epochs=args.epochs, minibatch_size=args.minibatch)
    data = synthetic_rollout(args.transitions, rng)
    counts = data["n_intruders"]
    print(
        f"rollout: {args.transitions} transitions, intruders mean {counts.mean():.2f}, max {counts.max()}, "
        f"share with 0-3: {np.mean(counts <= 3):.2f}; {args.layers}-layer transformer, {args.epochs} epochs "
        f"x minibatch {args.minibatch}, {torch.get_num_threads()} threads; "
        f"fp32 1024^2 matmul here: {matmul_gflops():.0f} GFLOP/s; load average {os.getloadavg()[0]:.1f}"
    )

    model = make_policy(pcfg)
    tensors = {k: torch.as_tensor(v) for k, v in data.items()}
    with torch.inference_mode():
        actions, log_probs, _, values = model.act(tensors["ownship"], tensors["intruders"], tensors["mask"])
    advantages = torch.randn(args.transitions, generator=torch.Generator().manual_seed(args.seed))
    returns = values + advantages
    batch = RolloutBatch(
        tensors["ownship"],
        tensors["intruders"],
        tensors["mask"],
        tensors["n_intruders"].long(),
        actions,
        log_probs,
        values,
        advantages,
        returns,
    )
    extra = {k: v.numpy() for k, v in batch._asdict().items() if k in ("actions", "log_probs", "values")}
    extra.update(advantages=advantages.numpy(), returns=returns.numpy())

    rows = []

    def record(name, start, n_trans):
        seconds, cpu_s = time.perf_counter() - start[0], time.process_time() - start[1]
        samples = n_trans * args.epochs
        flops = model_flops(counts[:n_trans], pcfg) * args.epochs
        n_mb = args.epochs * -(-n_trans // args.minibatch)
        rows.append((name, seconds, cpu_s, samples / seconds, seconds / n_mb * 1e3, flops / seconds / 1e9))

    def clock():
        return time.perf_counter(), time.process_time()

    # naive
    n_naive = min(args.naive_transitions, args.transitions)
    naive = NaivePolicy(pcfg)
    naive_opt = torch.optim.Adam(naive.parameters(), lr=ppo_cfg.lr, eps=ppo_cfg.adam_eps)
    sub = {k: v[:n_naive] for k, v in data.items()}
    sub_extra = {k: v[:n_naive] for k, v in extra.items()}
    naive_update(naive, naive_opt, sub, sub_extra, ppo_cfg, rng, limit=20)  # warm-up
    start = clock()
    naive_update(naive, naive_opt, sub, sub_extra, ppo_cfg, rng)
    record("naive (nn.TransformerEncoder, pad 19)", start, n_naive)

    variants = [("ppo_update", False)] + ([] if args.no_bucket else [("ppo_update, bucket_by_intruders", True)])
    for name, bucket in variants:
        cfg = PPOConfig(epochs=args.epochs, minibatch_size=args.minibatch, bucket_by_intruders=bucket)
        torch.manual_seed(args.seed)
        fast = make_policy(pcfg)
        optimizer = make_optimizer(fast, cfg)
        warm = batch._replace(**{k: v[:2000] for k, v in batch._asdict().items()})
        ppo_update(fast, optimizer, warm, PPOConfig(epochs=1, minibatch_size=args.minibatch), torch.Generator())
        start = clock()
        ppo_update(fast, optimizer, batch, cfg, torch.Generator().manual_seed(args.seed))
        record(name, start, args.transitions)

    compared = compare_compiled(batch, pcfg, args) if args.compile else None
    by_count = compare_minibatches(batch, pcfg, args) if args.num_minibatches else None
    base_rate = rows[0][3]
    header = (
        "update",
        "wall s",
        "cpu s",
        "samples/s",
        "ms/minibatch",
        "eff. GFLOP/s",
        "speed-up",
        "paper update wall s",
        "paper update cpu s",
    )
    print("\n| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name, seconds, cpu_s, rate, ms_mb, gflops in rows:
        paper_s = PAPER_TRANSITIONS * args.epochs / rate
        paper_cpu_s = paper_s * cpu_s / seconds
        cells = (
            name,
            f"{seconds:.1f}",
            f"{cpu_s:.1f}",
            f"{rate:.0f}",
            f"{ms_mb:.2f}",
            f"{gflops:.1f}",
            f"{rate / base_rate:.2f}x",
            f"{paper_s:.0f}",
            f"{paper_cpu_s:.0f}",
        )
        print("| " + " | ".join(cells) + " |")
    print(
        f"\nsamples/s = transitions x epochs / wall time; naive row on {n_naive} transitions; 'paper update' = "
        f"projected time of one update on {PAPER_TRANSITIONS} transitions x {args.epochs} epochs, wall and CPU "
        "(the CPU figure approximates a quiet machine at --threads 1). "
        f"Load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
        + (" (busy machine: numbers are inflated; with --threads 2 badly so)" if os.getloadavg()[0] > 1.5 else "")
    )
    if by_count is not None:
        wall_us, cpu_us = by_count
        size = -(-args.transitions // args.num_minibatches)
        print(f"\n{args.num_minibatches} minibatches an epoch ({size} transitions each) vs {args.minibatch}-transition "
              f"minibatches, {args.rounds} alternating rounds of 1 epoch x {args.transitions} transitions, per "
              f"transition and epoch: wall {np.median(wall_us[:, 1]):.0f} vs {np.median(wall_us[:, 0]):.0f} us, "
              f"CPU {np.median(cpu_us[:, 1]):.0f} vs {np.median(cpu_us[:, 0]):.0f} us (medians); ratio "
              f"{np.median(wall_us[:, 1] / wall_us[:, 0]):.3f} wall, {np.median(cpu_us[:, 1] / cpu_us[:, 0]):.3f} CPU "
              "(medians of the rounds' ratios)")
    if compared is not None:
        eager, compiled = compared
        print(f"\ncompiled encoder vs as it is, {args.rounds} alternating rounds of 1 epoch x "
              f"{args.compile_transitions} transitions: {np.median(compiled):.0f} vs {np.median(eager):.0f} samples/s "
              f"(medians); ratio {np.median(compiled / eager):.3f} (median of the rounds' ratios)")


def compare_compiled(batch: RolloutBatch, pcfg: PolicyConfig, args) -> tuple[np.ndarray, np.ndarray]:
    """samples/s of ppo_update per round, (as it is, compiled encoder), in alternating rounds."""
    n = min(args.compile_transitions, batch.ownship.shape[0])
    sub = batch._replace(**{k: v[:n] for k, v in batch._asdict().items()})
    cfg = PPOConfig(epochs=1, minibatch_size=args.minibatch)
    setups = []
    for compiled in (False, True):
        torch.manual_seed(args.seed)
        model = make_policy(pcfg)
        if compiled:
            compile_encoder(model)
        optimizer = make_optimizer(model, cfg)
        ppo_update(model, optimizer, sub, cfg, torch.Generator())  # compiles (and warms up) before timing
        setups.append((model, optimizer))
    wall_s, _ = alternating_rounds([(model, optimizer, cfg) for model, optimizer in setups], sub, args.rounds)
    rates = n / wall_s
    return rates[:, 0], rates[:, 1]


def alternating_rounds(setups, batch: RolloutBatch, rounds: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall and CPU seconds of one `ppo_update` over ``batch`` per round and setup (model, optimizer, PPOConfig),
    (rounds, len(setups)) each: the setups take turns in every round, so a shared machine's drifting load
    falls on each alike."""
    wall_s, cpu_s = np.zeros((rounds, len(setups))), np.zeros((rounds, len(setups)))
    for r in range(rounds):
        for j, (model, optimizer, cfg) in enumerate(setups):
            start, cpu = time.perf_counter(), time.process_time()
            ppo_update(model, optimizer, batch, cfg, torch.Generator().manual_seed(r))
            wall_s[r, j], cpu_s[r, j] = time.perf_counter() - start, time.process_time() - cpu
    return wall_s, cpu_s


def compare_minibatches(batch: RolloutBatch, pcfg: PolicyConfig, args) -> tuple[np.ndarray, np.ndarray]:
    """Microseconds of wall and CPU time per transition and epoch, (--minibatch transitions, --num-minibatches
    an epoch) per round, in alternating rounds of one epoch over the whole rollout."""
    cfgs = (PPOConfig(epochs=1, minibatch_size=args.minibatch),
            PPOConfig(epochs=1, num_minibatches=args.num_minibatches))
    warm = batch._replace(**{k: v[:2000] for k, v in batch._asdict().items()})
    setups = []
    for cfg in cfgs:
        torch.manual_seed(args.seed)
        model = make_policy(pcfg)
        optimizer = make_optimizer(model, cfg)
        ppo_update(model, optimizer, warm, PPOConfig(epochs=1, minibatch_size=args.minibatch), torch.Generator())
        setups.append((model, optimizer, cfg))
    wall_s, cpu_s = alternating_rounds(setups, batch, args.rounds)
    n = batch.ownship.shape[0]
    return wall_s / n * 1e6, cpu_s / n * 1e6


if __name__ == "__main__":
    main()
