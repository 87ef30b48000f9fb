"""GAE, the clipped PPO loss and the minibatch update."""

import math
import time

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_sa.core import obs_spec
from marl_sa.rl.policy import PolicyConfig, make_policy
from marl_sa.rl.ppo import (
    NonFiniteLossError,
    PPOConfig,
    RolloutBatch,
    ValueNormalizer,
    _minibatches,
    gae,
    make_optimizer,
    ppo_loss,
    ppo_update,
)

# ------------------------------------------------------------------------------------------- gae


def segment(n, c, terminated_at_end):
    """n transitions of reward 1 and value c, one segment."""
    rewards = np.ones(n)
    values = np.full(n, c)
    next_values = np.full(n, c)
    done = np.zeros(n, bool)
    done[-1] = True
    terminated = done & terminated_at_end
    return rewards, values, next_values, terminated, done


@pytest.mark.parametrize("gamma,lam,c", [(0.99, 0.95, 2.0), (0.9, 0.5, -1.0), (1.0, 1.0, 0.3)])
def test_gae_constant_value_truncated_closed_form(gamma, lam, c):
    """Every delta is 1 + gamma c - c; A_t is a geometric sum of (gamma lam)^l over the steps left."""
    n = 7
    adv, ret = gae(*segment(n, c, False), gamma=gamma, lam=lam)
    delta = 1.0 + gamma * c - c
    left = np.arange(n, 0, -1)  # steps to the end of the segment, t included
    gl = gamma * lam
    expected = delta * left if gl == 1.0 else delta * (1 - gl**left) / (1 - gl)
    np.testing.assert_allclose(adv, expected, rtol=1e-6)
    np.testing.assert_allclose(ret, expected + c, rtol=1e-6)


@pytest.mark.parametrize("c", [0.0, 5.0, -3.0])
def test_gae_lambda_one_terminated_is_discounted_return(c):
    """lam = 1 and a termination: the return is the plain discounted reward sum, whatever V is."""
    gamma, n = 0.9, 6
    _, ret = gae(*segment(n, c, True), gamma=gamma, lam=1.0)
    left = np.arange(n, 0, -1)
    np.testing.assert_allclose(ret, (1 - gamma**left) / (1 - gamma), rtol=1e-6)


def test_gae_bootstraps_only_on_truncation():
    gamma, lam, c = 0.99, 0.95, 4.0
    adv_trunc, _ = gae(*segment(5, c, False), gamma=gamma, lam=lam)
    adv_term, _ = gae(*segment(5, c, True), gamma=gamma, lam=lam)
    # Only the last delta differs, by gamma * next value; it reaches step t discounted by (gamma lam)^(4-t).
    diff = adv_trunc - adv_term
    np.testing.assert_allclose(diff, gamma * c * (gamma * lam) ** np.arange(4, -1, -1), rtol=1e-6)
    # A NaN next value where it is not used (a termination) does not leak.
    r, v, nv, term, done = segment(5, c, True)
    nv[-1] = np.nan
    adv_nan, _ = gae(r, v, nv, term, done, gamma=gamma, lam=lam)
    np.testing.assert_allclose(adv_nan, adv_term)


def test_gae_cuts_the_chain_between_segments():
    rng = np.random.default_rng(0)
    parts = []
    for n, term in ((4, True), (1, False), (6, False), (3, True)):
        r, v = rng.normal(size=n), rng.normal(size=n)
        nv = np.append(v[1:], rng.normal())  # V(s_{t+1}), and a bootstrap value at the end
        done = np.zeros(n, bool)
        done[-1] = True
        parts.append((r, v, nv, done & term, done))
    joined = [np.concatenate(cols) for cols in zip(*parts, strict=True)]
    adv, ret = gae(*joined, gamma=0.97, lam=0.9)
    separate = [gae(*p, gamma=0.97, lam=0.9) for p in parts]
    np.testing.assert_allclose(adv, np.concatenate([s[0] for s in separate]), rtol=1e-6)
    np.testing.assert_allclose(ret, np.concatenate([s[1] for s in separate]), rtol=1e-6)


@settings(max_examples=50, deadline=None)
@given(
    segments=st.lists(st.tuples(st.integers(1, 6), st.booleans()), min_size=1, max_size=5),
    gamma=st.floats(0.0, 1.0),
    lam=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**16),
)
def test_gae_matches_its_definition(segments, gamma, lam, seed):
    """A_t = sum over the rest of t's segment of (gamma lam)^l delta_{t+l}, by explicit sums."""
    rng = np.random.default_rng(seed)
    n = sum(length for length, _ in segments)
    r, v, nv = rng.normal(size=(3, n))
    done, term = np.zeros(n, bool), np.zeros(n, bool)
    ends = np.cumsum([length for length, _ in segments]) - 1
    done[ends] = True
    term[ends] = [t for _, t in segments]
    adv, ret = gae(r, v, nv, term, done, gamma=gamma, lam=lam)
    delta = r + gamma * np.where(term, 0.0, nv) - v
    expected = np.empty(n)
    for t in range(n):
        end = ends[np.searchsorted(ends, t)]
        expected[t] = sum((gamma * lam) ** (u - t) * delta[u] for u in range(t, end + 1))
    np.testing.assert_allclose(adv, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, expected + v, rtol=1e-5, atol=1e-5)


def test_gae_torch_in_torch_out():
    cols = segment(4, 1.0, False)
    adv, ret = gae(*(torch.as_tensor(x) for x in cols), gamma=0.99, lam=0.95)
    adv_np, _ = gae(*cols, gamma=0.99, lam=0.95)
    assert isinstance(adv, torch.Tensor) and isinstance(ret, torch.Tensor)
    np.testing.assert_allclose(adv.numpy(), adv_np, rtol=1e-6)


def test_gae_rejects_bad_input():
    r, v, nv, term, done = segment(4, 1.0, False)
    with pytest.raises(ValueError, match="values"):
        gae(r, v[:3], nv, term, done, 0.99, 0.95)
    with pytest.raises(ValueError, match="1-D"):
        gae(r[None], v, nv, term, done, 0.99, 0.95)
    with pytest.raises(ValueError, match=r"done\[-1\]"):
        gae(r, v, nv, term, np.zeros(4, bool), 0.99, 0.95)
    bad_term = np.array([True, False, False, False])
    with pytest.raises(ValueError, match="terminated"):
        gae(r, v, nv, bad_term, done, 0.99, 0.95)


def test_gae_is_fast_enough_for_a_rollout():
    rng = np.random.default_rng(1)
    n = 200_000
    done = rng.random(n) < 0.002
    done[-1] = True
    args = (rng.normal(size=n), rng.normal(size=n), rng.normal(size=n), done & (rng.random(n) < 0.5), done)
    start = time.perf_counter()
    gae(*args, gamma=0.99, lam=0.95)
    assert time.perf_counter() - start < 1.0


# -------------------------------------------------------------------------------------- ppo_loss


def loss_inputs():
    ratio = torch.tensor([1.5, 0.5, 1.1])
    return dict(
        new_log_prob=ratio.log(),
        old_log_prob=torch.zeros(3),
        advantages=torch.tensor([1.0, 1.0, -2.0]),
        new_values=torch.tensor([0.5, -0.1, 0.3]),
        old_values=torch.zeros(3),
        returns=torch.tensor([1.0, 1.0, -1.0]),
        entropy=torch.tensor([1.0, 0.5, 0.9]),
    )


def test_ppo_loss_by_hand():
    cfg = PPOConfig(norm_adv=False)  # clip 0.2, ent 0.01, vf 0.5
    loss, stats = ppo_loss(**loss_inputs(), cfg=cfg)
    # -A r = [-1.5, -0.5, 2.2]; -A clip(r) = [-1.2, -0.8, 2.2]; max = [-1.2, -0.5, 2.2]
    assert float(stats["policy_loss"]) == pytest.approx(0.5 / 3)
    # (V - R)^2 = [0.25, 1.21, 1.69]; clipped V = [0.2, -0.1, 0.2] -> [0.64, 1.21, 1.44]; max, mean, / 2
    assert float(stats["value_loss"]) == pytest.approx(0.5 * (0.64 + 1.21 + 1.69) / 3)
    assert float(stats["entropy"]) == pytest.approx(0.8)
    assert float(stats["clip_fraction"]) == pytest.approx(2 / 3)
    kl = ((0.5 - math.log(1.5)) + (-0.5 - math.log(0.5)) + (0.1 - math.log(1.1))) / 3
    assert float(stats["approx_kl"]) == pytest.approx(kl, rel=1e-5)
    assert float(loss) == pytest.approx(0.5 / 3 - 0.01 * 0.8 + 0.5 * 0.59, rel=1e-6)
    assert float(stats["loss"]) == pytest.approx(float(loss))

    _, stats = ppo_loss(**loss_inputs(), cfg=PPOConfig(norm_adv=False, clip_vloss=False))
    assert float(stats["value_loss"]) == pytest.approx(0.5 * (0.25 + 1.21 + 1.69) / 3)


def test_ppo_loss_normalises_advantages_per_minibatch():
    inputs = loss_inputs()
    _, stats = ppo_loss(**inputs, cfg=PPOConfig(norm_adv=True))
    adv = inputs["advantages"]
    norm = (adv - adv.mean()) / (adv.std() + 1e-8)
    ratio = inputs["new_log_prob"].exp()
    expected = torch.max(-norm * ratio, -norm * ratio.clamp(0.8, 1.2)).mean()
    assert float(stats["policy_loss"]) == pytest.approx(float(expected), rel=1e-6)
    one = {k: v[:1] for k, v in inputs.items()}  # a minibatch of one is left as is (no NaN std)
    loss, _ = ppo_loss(**one, cfg=PPOConfig(norm_adv=True))
    assert torch.isfinite(loss)


def test_ppo_loss_gradient_is_zero_outside_the_clip():
    inputs = loss_inputs()
    new_log_prob = inputs.pop("new_log_prob").clone().requires_grad_(True)
    loss, _ = ppo_loss(new_log_prob, **inputs, cfg=PPOConfig(norm_adv=False, ent_coef=0.0, vf_coef=0.0))
    loss.backward()
    # r = 1.5 with A > 0 is past 1 + eps: clipped, no gradient. r = 0.5 with A > 0 is below 1 - eps, but the
    # max keeps the unclipped (more pessimistic) term, so it still gets a gradient; r = 1.1 is inside.
    grad = new_log_prob.grad
    assert grad[0] == 0.0 and grad[1] != 0.0 and grad[2] != 0.0


# ---------------------------------------------------------------------------------------- update

SMALL = PolicyConfig(d_model=32, ffn=64, heads=4, layers=1)
# Magnitudes of a sector's features, per column of the observation spec (m, m/s, unitless).
TYPICAL_INTRUDER = {obs_spec.DISTANCE: 9e3, obs_spec.SPEED: 40.0, obs_spec.UNSCALED: 1.0}
TYPICAL_OWNSHIP = {obs_spec.Ownship.CAS_MPS: 72.0, obs_spec.Ownship.SPEED_DEVIATION_MPS: 20.0}


def synthetic_batch(n=512, k_max=19, seed=0, model=None):
    g = torch.Generator().manual_seed(seed)
    counts = torch.clamp(torch.poisson(torch.full((n,), 3.0), generator=g), max=k_max).long()
    mask = torch.arange(k_max)[None] < counts[:, None]
    scale = torch.tensor([TYPICAL_INTRUDER[kind] for kind in obs_spec.INTRUDER_SCALES])
    intruders = torch.randn(n, k_max, obs_spec.INTRUDER_DIM, generator=g) * scale
    intruders[~mask] = 0.0
    ownship = torch.rand(n, obs_spec.OWNSHIP_DIM, generator=g) * torch.tensor([TYPICAL_OWNSHIP[c] for c in
                                                                                obs_spec.Ownship])
    if model is None:
        actions = torch.randint(0, 3, (n,), generator=g)
        log_probs = torch.full((n,), -math.log(3))
        values = torch.zeros(n)
    else:
        with torch.no_grad():
            actions, log_probs, _, values = model.act(ownship, intruders, mask, generator=g)
    # Returns that depend on the state, so the value function has something to learn.
    returns = ownship[:, 0] / 36.0 - counts.float() / 3.0
    advantages = returns - values + 0.1 * torch.randn(n, generator=g)
    return RolloutBatch(ownship, intruders, mask, counts, actions, log_probs, values, advantages, returns)


def full_batch_loss(model, batch, cfg):
    with torch.no_grad():
        _, lp, ent, v = model.act(batch.ownship, batch.intruders, batch.mask, action=batch.actions)
        loss, _ = ppo_loss(lp, batch.log_probs, batch.advantages, v, batch.values, batch.returns, ent, cfg)
    return float(loss)


def test_ppo_update_reduces_the_loss_and_stays_finite():
    torch.manual_seed(0)
    model = make_policy(SMALL)
    batch = synthetic_batch(model=model)
    cfg = PPOConfig(epochs=2, minibatch_size=64, lr=1e-3)
    before = full_batch_loss(model, batch, cfg)
    stats = ppo_update(model, make_optimizer(model, cfg), batch, cfg, torch.Generator().manual_seed(0))
    after = full_batch_loss(model, batch, cfg)
    assert after < before
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert stats["n_minibatches"] == 2 * 8
    for key in ("loss", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "grad_norm"):
        assert math.isfinite(stats[key]), key


def test_ppo_update_is_reproducible_and_padding_free():
    """Same seed, same weights; extra padding in the rollout (K_max 19 -> 30) changes nothing."""
    cfg = PPOConfig(epochs=1, minibatch_size=100)
    batch = synthetic_batch(n=300)
    pad = 11
    wide = batch._replace(
        intruders=torch.cat([batch.intruders, torch.full((300, pad, obs_spec.INTRUDER_DIM), float("nan"))], 1),
        mask=torch.cat([batch.mask, torch.zeros(300, pad, dtype=torch.bool)], 1),
    )
    weights = []
    for b in (batch, batch, wide):
        torch.manual_seed(1)
        model = make_policy(SMALL)
        ppo_update(model, make_optimizer(model, cfg), b, cfg, torch.Generator().manual_seed(2))
        weights.append(torch.cat([p.detach().flatten() for p in model.parameters()]))
    assert torch.equal(weights[0], weights[1])
    torch.testing.assert_close(weights[2], weights[0], atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("bucket", [False, True])
def test_minibatches_cover_every_transition_once(bucket):
    counts = torch.randint(0, 20, (1000,), generator=torch.Generator().manual_seed(0))
    cfg = PPOConfig(minibatch_size=128, bucket_by_intruders=bucket)
    chunks = _minibatches(counts, cfg, torch.Generator().manual_seed(1))
    assert sorted(torch.cat(chunks).tolist()) == list(range(1000))
    assert sorted(len(c) for c in chunks) == [1000 - 7 * 128] + [128] * 7
    spread = [int(counts[c].max() - counts[c].min()) for c in chunks]
    if bucket:
        assert max(spread) <= 3  # about 50 transitions per count: a chunk spans one or two counts
    else:
        assert min(spread) >= 15


def test_bucketed_update_runs():
    torch.manual_seed(0)
    model = make_policy(SMALL)
    cfg = PPOConfig(epochs=1, minibatch_size=64, bucket_by_intruders=True)
    stats = ppo_update(model, make_optimizer(model, cfg), synthetic_batch(), cfg, torch.Generator())
    assert math.isfinite(stats["loss"])


def snapshot(model):
    return [p.detach().clone() for p in model.parameters()]


def seeded_model(cfg):
    """The SMALL policy of seed 0 and its optimizer."""
    torch.manual_seed(0)
    model = make_policy(SMALL)
    return model, make_optimizer(model, cfg)


def assert_refused_without_a_step(model, optimizer, batch, cfg, match):
    """ppo_update raises NonFiniteLossError saying `match`, and no weight has moved."""
    before = snapshot(model)
    with pytest.raises(NonFiniteLossError, match=match):
        ppo_update(model, optimizer, batch, cfg, torch.Generator())
    assert all(torch.equal(a, b) for a, b in zip(before, snapshot(model), strict=True))


def test_nan_loss_raises_before_the_step():
    cfg = PPOConfig(epochs=1, minibatch_size=128)
    model, optimizer = seeded_model(cfg)
    forward = model.forward

    def nan_forward(*args):
        logits, value = forward(*args)
        return logits, value * float("nan")

    model.forward = nan_forward
    assert_refused_without_a_step(model, optimizer, synthetic_batch(), cfg, r"epoch 1/1, minibatch 1/4")
    assert not optimizer.state


def test_nan_gradient_raises_before_the_step():
    cfg = PPOConfig(epochs=1, minibatch_size=128)
    model, optimizer = seeded_model(cfg)
    model.value_head.weight.register_hook(lambda grad: grad * float("inf"))
    assert_refused_without_a_step(model, optimizer, synthetic_batch(), cfg, "gradient")


def test_non_finite_rollout_is_refused_before_any_step():
    cfg = PPOConfig(epochs=1)
    model, optimizer = seeded_model(cfg)
    batch = synthetic_batch()
    returns = batch.returns.clone()
    returns[400] = float("inf")
    assert_refused_without_a_step(model, optimizer, batch._replace(returns=returns), cfg, "returns")


def test_batch_shapes_are_checked():
    cfg = PPOConfig()
    model = make_policy(SMALL)
    batch = synthetic_batch(n=64)
    with pytest.raises(ValueError, match="actions"):
        ppo_update(
            model, make_optimizer(model, cfg), batch._replace(actions=batch.actions[:10]), cfg, torch.Generator()
        )
    with pytest.raises(ValueError, match="n_intruders"):
        ppo_update(
            model, make_optimizer(model, cfg), batch._replace(n_intruders=batch.n_intruders + 1), cfg, torch.Generator()
        )


def test_zero_intruder_rollout():
    torch.manual_seed(0)
    model = make_policy(SMALL)
    batch = synthetic_batch(n=64)
    empty = batch._replace(
        intruders=batch.intruders[:, :0], mask=batch.mask[:, :0], n_intruders=torch.zeros(64, dtype=torch.long)
    )
    cfg = PPOConfig(epochs=1, minibatch_size=32)
    stats = ppo_update(model, make_optimizer(model, cfg), empty, cfg, torch.Generator())
    assert math.isfinite(stats["loss"])


# ------------------------------------------------------------------------- the open training choices


def test_num_minibatches_cuts_each_epoch_into_that_many():
    counts = torch.zeros(1000, dtype=torch.long)
    chunks = _minibatches(counts, PPOConfig(num_minibatches=128), torch.Generator().manual_seed(1))
    assert sorted(torch.cat(chunks).tolist()) == list(range(1000))
    assert len(chunks) == 125 and {len(c) for c in chunks} == {8}  # ceil(1000 / 128) = 8 each
    chunks = _minibatches(torch.zeros(100_000, dtype=torch.long), PPOConfig(num_minibatches=128), torch.Generator())
    assert len(chunks) == 128 and max(len(c) for c in chunks) == 782


def _grads_after(cfg, loss_of):
    """The .grad of each parameter after one update step's backward, with the optimiser's step a no-op."""
    torch.manual_seed(0)
    model = make_policy(SMALL)
    batch = synthetic_batch(n=64, model=model)
    seen = {}

    class Recorder(torch.optim.SGD):
        def step(self, closure=None):
            for name, p in model.named_parameters():
                seen[name] = None if p.grad is None else p.grad.clone()

    ppo_update(model, Recorder(model.parameters(), lr=0.0), batch, cfg, torch.Generator().manual_seed(0))
    return model, seen


def test_detached_critic_leaves_the_encoder_to_the_policy_loss():
    """critic_grad "detach": the encoder's gradient is that of the actor part alone, the value head's that of
    the value loss; the model's values are the same numbers before and after."""
    base = dict(epochs=1, minibatch_size=64, norm_adv=False, max_grad_norm=1e9)  # no clip: grads compare raw
    _, detached = _grads_after(PPOConfig(critic_grad="detach", **base), None)
    _, actor_only = _grads_after(PPOConfig(vf_coef=0.0, **base), None)
    _, shared = _grads_after(PPOConfig(**base), None)
    encoder = [n for n in detached if not n.startswith(("value_head", "policy_head"))]
    assert encoder
    for name in encoder:
        torch.testing.assert_close(detached[name], actor_only[name])
    assert any(not torch.allclose(shared[n], actor_only[n]) for n in encoder)  # the shared critic does reach it
    torch.testing.assert_close(detached["value_head.weight"], shared["value_head.weight"])
    model, _ = _grads_after(PPOConfig(critic_grad="detach", **base), None)
    assert model.detach_critic is False  # switched back after the update


def test_separate_clip_bounds_each_part_by_max_grad_norm():
    cfg = PPOConfig(epochs=1, minibatch_size=64, critic_grad="separate_clip", max_grad_norm=0.5)
    torch.manual_seed(0)
    model = make_policy(SMALL)
    stats = ppo_update(model, make_optimizer(model, cfg), synthetic_batch(model=model), cfg, torch.Generator())
    assert stats["grad_norm_value"] > 0.5 and stats["grad_norm_policy"] > 0.0
    # The gradient stepped on: each part scaled to at most 0.5, so their sum to at most 1.0.
    _, grads = _grads_after(cfg, None)
    total = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads.values()
                                                  if g is not None]))
    assert float(total) <= 1.0 + 1e-5


def test_value_normalizer_tracks_the_returns_and_round_trips():
    vn = ValueNormalizer(beta=0.9)
    assert (vn.mean, vn.std) == (0.0, 1.0)
    rng = np.random.default_rng(0)
    vn.update(rng.normal(80.0, 20.0, 10_000))
    assert vn.mean == pytest.approx(80.0, abs=1.0) and vn.std == pytest.approx(20.0, rel=0.05)  # debiased
    x = np.array([0.0, 50.0, 100.0])
    np.testing.assert_allclose(vn.denormalize(vn.normalize(x)), x)
    again = ValueNormalizer(**vn.to_dict())
    assert (again.mean, again.std) == (vn.mean, vn.std)
    for _ in range(50):  # the returns move: the statistics follow within tens of updates
        vn.update(rng.normal(20.0, 5.0, 1000))
    assert vn.mean == pytest.approx(20.0, abs=0.5)


@pytest.mark.parametrize("bad", [dict(critic_grad="x"), dict(lr_schedule="cosine"), dict(num_minibatches=-1)])
def test_open_choice_values_are_checked(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        PPOConfig(**bad)
