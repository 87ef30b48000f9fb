"""Policy networks: shapes, masks, zero intruders, padding and permutation invariance, the reference encoder."""

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM, Intruder, Ownship
from marl_sa.rl.policy import KINDS, PolicyConfig, compile_encoder, make_policy, policy_actions

SMALL = {"d_model": 32, "ffn": 64, "heads": 4, "attn_hidden": 48}


def features(n_intruders, k_max, seed=0):
    """Realistic-scale features: SI distances and speeds, real intruders first, NaN in the padding."""
    g = torch.Generator().manual_seed(seed)
    b = len(n_intruders)
    d = torch.rand(b, k_max, generator=g) * 100_000.0
    theta = torch.rand(b, k_max, generator=g) * 2 * math.pi
    columns = {
        Intruder.D_NMAC_M: d - 152.4,
        Intruder.D_PZ_M: d - 9260.0,
        Intruder.SIN_BEARING: torch.sin(theta),
        Intruder.COS_BEARING: torch.cos(theta),
        Intruder.LOS: (d <= 9260.0).float(),
        Intruder.V_RADIAL_MPS: torch.randn(b, k_max, generator=g) * 40.0,
        Intruder.V_TANGENTIAL_MPS: torch.randn(b, k_max, generator=g) * 40.0,
    }
    intruders = torch.stack([columns[c] for c in Intruder], dim=-1)
    own = {Ownship.CAS_MPS: torch.rand(b, generator=g) * 72.0,
           Ownship.SPEED_DEVIATION_MPS: torch.rand(b, generator=g) * 20.0}
    ownship = torch.stack([own[c] for c in Ownship], dim=-1)
    mask = torch.arange(k_max)[None, :] < torch.as_tensor(n_intruders)[:, None]
    intruders[~mask] = float("nan")  # padding content must never matter
    return ownship, intruders, mask


def model_of(kind, layers=1, seed=0, **kw):
    torch.manual_seed(seed)
    return make_policy(PolicyConfig(kind=kind, layers=layers, **kw))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k_max", [0, 3, 19])
def test_shapes_and_finite(kind, k_max):
    model = model_of(kind)
    n = [min(k, k_max) for k in (0, 1, 2, 3, 19, 0)]
    ownship, intruders, mask = features(n, k_max)
    logits, value = model(ownship, intruders, mask)
    assert logits.shape == (6, 3) and value.shape == (6,)
    assert torch.isfinite(logits).all() and torch.isfinite(value).all()
    action, log_prob, entropy, value2 = model.act(ownship, intruders, mask)
    assert action.shape == log_prob.shape == entropy.shape == (6,)
    assert action.dtype == torch.long and ((action >= 0) & (action < 3)).all()
    assert torch.equal(value, value2)


@pytest.mark.parametrize("kind", KINDS)
def test_gradients_finite_with_empty_rows(kind):
    """Rows whose intruders are all padding (and a K = 0 batch) backpropagate without NaN."""
    model = model_of(kind, layers=2)
    for n, k_max in (([0, 0, 19, 2], 19), ([0, 0], 0), ([0, 0, 0], 5)):
        model.zero_grad()
        ownship, intruders, mask = features(n, k_max)
        logits, value = model(ownship, intruders, mask)
        (logits.sum() + value.sum()).backward()
        for name, p in model.named_parameters():
            assert p.grad is None or torch.isfinite(p.grad).all(), name


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("layers", [1, 3])
def test_padding_amount_does_not_change_a_row(kind, layers):
    """The same rows padded to K = 3 or to K = 19, or alone, give the same outputs."""
    model = model_of(kind, layers)
    ownship, intruders, mask = features([0, 1, 2, 3, 19, 2], 19, seed=1)
    logits_19, value_19 = model(ownship, intruders, mask)
    rows = [0, 1, 2, 3, 5]  # those with at most 3 intruders
    logits_3, value_3 = model(ownship[rows], intruders[rows, :3], mask[rows, :3])
    torch.testing.assert_close(logits_3, logits_19[rows], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(value_3, value_19[rows], atol=1e-5, rtol=1e-5)
    logits_1, _ = model(ownship[:1], intruders[:1, :0], mask[:1, :0])  # zero intruders: K = 0
    torch.testing.assert_close(logits_1, logits_19[:1], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kind", KINDS)
def test_permutation_invariance(kind):
    """Shuffling intruder slots (padding moved into the middle included) changes nothing."""
    model = model_of(kind, layers=2)
    ownship, intruders, mask = features([0, 4, 19, 7], 19, seed=2)
    logits, value = model(ownship, intruders, mask)
    g = torch.Generator().manual_seed(3)
    perm = torch.stack([torch.randperm(19, generator=g) for _ in range(4)])  # a different one per row
    intr_p = torch.gather(intruders, 1, perm[..., None].expand(-1, -1, INTRUDER_DIM))
    mask_p = torch.gather(mask, 1, perm)
    logits_p, value_p = model(ownship, intr_p, mask_p)
    torch.testing.assert_close(logits_p, logits, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(value_p, value, atol=1e-5, rtol=1e-5)


def reference_transformer(model, ownship, intruders, mask):
    """The plain padded computation: PyTorch's own encoder layers carrying the model's weights."""
    cfg = model.cfg
    x_own = ownship * model.ownship_scale
    x_intr = torch.where(mask[..., None], intruders * model.intruder_scale, 0.0)
    base = model.base_token.expand(len(x_own), -1)
    cls = model.cls_norm(F.gelu(model.cls_proj(torch.cat([base, x_own], -1))))
    tokens = torch.cat([cls[:, None], model.intruder_norm(model.intruder_proj(x_intr))], 1)
    pad = torch.cat([torch.zeros(len(x_own), 1, dtype=torch.bool), ~mask], 1)
    for mine in model.encoder:
        layer = nn.TransformerEncoderLayer(
            cfg.d_model, cfg.heads, cfg.ffn, dropout=0.0, activation="gelu", batch_first=True
        )
        names = {
            "self_attn.in_proj_weight": mine.attn_in.weight,
            "self_attn.in_proj_bias": mine.attn_in.bias,
            "self_attn.out_proj.weight": mine.attn_out.weight,
            "self_attn.out_proj.bias": mine.attn_out.bias,
            "linear1.weight": mine.ff_in.weight,
            "linear1.bias": mine.ff_in.bias,
            "linear2.weight": mine.ff_out.weight,
            "linear2.bias": mine.ff_out.bias,
        }
        for norm in ("norm1", "norm2"):
            names[f"{norm}.weight"] = getattr(mine, norm).weight
            names[f"{norm}.bias"] = getattr(mine, norm).bias
        layer.load_state_dict({k: v.detach() for k, v in names.items()})
        tokens = layer(tokens, src_key_padding_mask=pad)
    return model.policy_head(tokens[:, 0]), model.value_head(tokens[:, 0]).squeeze(-1)


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_transformer_matches_pytorch_encoder(layers):
    """Packed tokens and the [CLS]-only last layer compute what nn.TransformerEncoderLayer computes."""
    model = model_of("transformer", layers)
    ownship, intruders, mask = features([0, 1, 2, 3, 19, 0, 5], 19, seed=4)
    logits, value = model(ownship, intruders, mask)
    with torch.no_grad():
        ref_logits, ref_value = reference_transformer(model, ownship, intruders, mask)
    torch.testing.assert_close(logits, ref_logits, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(value, ref_value, atol=1e-5, rtol=1e-4)
    # The backward too: gradients reaching the embeddings pass through every attention of the encoder.
    weights = torch.randn(logits.shape[1] + 1, generator=torch.Generator().manual_seed(1))
    embeddings = [model.base_token, model.cls_proj.weight, model.intruder_proj.weight, model.intruder_norm.bias]

    def grads(logits, value):
        loss = (logits * weights[:-1]).sum() + (value * weights[-1]).sum()
        return torch.autograd.grad(loss, embeddings)

    for mine, ref in zip(grads(*model(ownship, intruders, mask)),
                         grads(*reference_transformer(model, ownship, intruders, mask)), strict=True):
        torch.testing.assert_close(mine, ref, atol=1e-5, rtol=1e-4)


def test_paper_sizes_and_base_token():
    model = model_of("transformer", 1)
    assert model.base_token.shape == (128,) and model.base_token.requires_grad
    assert len(model.encoder) == 1 and model.encoder[0].heads == 16
    assert model.encoder[0].ff_in.out_features == 512
    assert len(model_of("transformer", 3).encoder) == 3


def test_feature_scaling_is_the_input_layer():
    """Scaling the SI features by hand and the scales by 1 gives the same network output."""
    model = model_of("transformer", 1, **SMALL)
    ownship, intruders, mask = features([2, 0, 5], 5)
    cfg = model.cfg
    unit = make_policy(PolicyConfig(**{**cfg.to_dict(), "dist_scale_m": 1.0, "speed_scale_mps": 1.0}))
    unit.load_state_dict(model.state_dict())
    dist, speed = cfg.dist_scale_m, cfg.speed_scale_mps
    by_column = {Intruder.D_NMAC_M: dist, Intruder.D_PZ_M: dist, Intruder.SIN_BEARING: 1.0, Intruder.COS_BEARING: 1.0,
                 Intruder.LOS: 1.0, Intruder.V_RADIAL_MPS: speed, Intruder.V_TANGENTIAL_MPS: speed}
    scale = torch.tensor([by_column[c] for c in Intruder])
    logits, _ = model(ownship, intruders, mask)
    logits_unit, _ = unit(ownship / cfg.speed_scale_mps, intruders / scale, mask)
    torch.testing.assert_close(logits, logits_unit)


@pytest.mark.parametrize("kind", KINDS)
def test_act_scores_and_samples(kind):
    model = model_of(kind, **SMALL)
    ownship, intruders, mask = features([0, 3, 1, 2] * 8, 3)
    logits, _ = model(ownship, intruders, mask)
    log_p = torch.log_softmax(logits, -1)
    best, lp_best, ent, _ = model.act(ownship, intruders, mask, deterministic=True)
    assert torch.equal(best, logits.argmax(-1))
    torch.testing.assert_close(lp_best, log_p.gather(1, best[:, None]).squeeze(1))
    torch.testing.assert_close(ent, -(log_p.exp() * log_p).sum(-1))
    assert (ent <= math.log(3) + 1e-6).all()
    given = torch.tensor([0, 1, 2, 1] * 8)
    out, lp_given, _, _ = model.act(ownship, intruders, mask, action=given)
    assert torch.equal(out, given)
    torch.testing.assert_close(lp_given, log_p.gather(1, given[:, None]).squeeze(1))
    draw = [model.act(ownship, intruders, mask, generator=torch.Generator().manual_seed(7))[0] for _ in "ab"]
    assert torch.equal(draw[0], draw[1])


@pytest.mark.parametrize("kind", KINDS)
def test_policy_actions_numpy(kind):
    model = model_of(kind, **SMALL)
    ownship, intruders, mask = features([0, 2, 19], 19)
    acts = policy_actions(model, ownship.numpy(), intruders.numpy(), mask.numpy())
    assert acts.dtype == np.int64 and acts.shape == (3,)
    logits, _ = model(ownship, intruders, mask)
    assert np.array_equal(acts, logits.argmax(-1).numpy())
    empty = policy_actions(model, np.zeros((0, OWNSHIP_DIM)), np.zeros((0, 0, INTRUDER_DIM)), np.zeros((0, 0), bool))
    assert empty.shape == (0,)
    lone = policy_actions(model, ownship[:1].numpy(), np.zeros((1, 0, INTRUDER_DIM)), np.zeros((1, 0), bool))
    assert lone.shape == (1,)


@pytest.mark.parametrize("kind", KINDS)
def test_speed_deviation_sign_is_seen_only_when_configured(kind):
    ownship, intruders, mask = features([2, 0, 1], 2, seed=5)
    flipped = ownship.clone()
    flipped[:, Ownship.SPEED_DEVIATION_MPS] *= -1  # the same |cas - desired|, the other side of the desired speed
    torch.manual_seed(0)
    paper = make_policy(PolicyConfig(kind=kind, **SMALL))
    logits, value = paper(ownship, intruders, mask)
    logits_f, value_f = paper(flipped, intruders, mask)
    torch.testing.assert_close(logits_f, logits, rtol=0, atol=0)  # the paper's feature is |dv|
    torch.testing.assert_close(value_f, value, rtol=0, atol=0)
    signed = make_policy(PolicyConfig(kind=kind, signed_speed_deviation=True, **SMALL))
    signed.load_state_dict(paper.state_dict())  # same weights: only the input folding differs
    torch.testing.assert_close(signed(ownship.abs(), intruders, mask)[0], logits)
    assert not torch.allclose(signed(-ownship.abs(), intruders, mask)[0], logits)


def test_config_round_trip_and_validation():
    cfg = PolicyConfig(kind="attention", layers=2)
    assert PolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="kind"):
        PolicyConfig(kind="lstm")
    with pytest.raises(ValueError, match="divisible"):
        PolicyConfig(d_model=100, heads=16)
    with pytest.raises(ValueError, match="layers"):
        PolicyConfig(layers=0)
    with pytest.raises(ValueError, match="unknown"):
        PolicyConfig.from_dict({"kind": "transformer", "dropout": 0.1})


def test_bad_input_shapes_are_rejected():
    model = model_of("transformer", **SMALL)
    ownship, intruders, mask = features([1, 2], 2)
    with pytest.raises(ValueError, match="mask"):
        model(ownship, intruders, mask.float())
    with pytest.raises(ValueError, match="intruders"):
        model(ownship, intruders[..., :6], mask)


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::UserWarning")  # torch's compiler, on itself
def test_compiled_encoder_gives_the_same_outputs_and_gradients():
    """`compile_encoder` (the trainer's --compile) changes the speed, not the numbers: logits, values and
    gradients as the eager model's to rounding, over batches of other shapes (dynamic shapes, no recompile
    per shape needed), and the same state_dict."""
    eager, compiled = model_of("transformer", layers=2, **SMALL), model_of("transformer", layers=2, **SMALL)
    keys = list(compiled.state_dict())
    compile_encoder(compiled)
    assert list(compiled.state_dict()) == keys
    for seed, counts, k_max in ((0, [0, 3, 5, 1], 6), (1, [2, 7, 0, 4, 4, 1, 3], 9), (2, [1, 1, 2], 2)):
        own, intr, mask = features(counts, k_max, seed=seed)
        outs = []
        for model in (eager, compiled):
            model.zero_grad(set_to_none=True)
            logits, value = model(own, intr, mask)
            (logits.square().sum() + value.sum()).backward()
            outs.append((logits.detach(), value.detach(), [p.grad.clone() for p in model.parameters()]))
        (l_e, v_e, g_e), (l_c, v_c, g_c) = outs
        torch.testing.assert_close(l_c, l_e, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(v_c, v_e, rtol=1e-4, atol=1e-5)
        for a, b in zip(g_c, g_e, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)
    attention = model_of("attention", **SMALL)
    assert compile_encoder(attention) is attention  # nothing to compile


@pytest.mark.parametrize("signed", [False, True])
@pytest.mark.parametrize("k_max", [0, 3, 19])
def test_folded_action_logits_are_the_encoders_logits(signed, k_max):
    """The one-layer transformer acts through `_folded_token_kv` (keys and values through the features' 8
    dimensions): the same logits as the encoder up to rounding, on paper-sized and on small layers with
    layer norms that are not the identity; with autograd on, or with two layers, it is the forward pass."""
    for kw in ({}, SMALL):
        model = model_of("transformer", signed_speed_deviation=signed, **kw)
        with torch.no_grad():
            for norm in (model.intruder_norm, model.cls_norm, model.encoder[0].norm1):
                norm.weight.normal_(1.0, 0.3)
                norm.bias.normal_(0.0, 0.3)
        ownship, intruders, mask = features([min(k, k_max) for k in (0, 1, 2, 3, 19, 0, 7)], k_max, seed=3)
        with torch.inference_mode():
            reference = model(ownship, intruders, mask)[0]
            folded = model.action_logits(ownship, intruders, mask)
        assert torch.allclose(folded, reference, atol=1e-5, rtol=1e-5), (folded - reference).abs().max()
        assert torch.equal(model.action_logits(ownship, intruders, mask), model(ownship, intruders, mask)[0])
    deep = model_of("transformer", layers=2)
    with torch.inference_mode():
        assert torch.equal(deep.action_logits(ownship, intruders, mask), deep(ownship, intruders, mask)[0])


def test_folded_weights_follow_a_change_of_the_weights():
    model = model_of("transformer", **SMALL)
    ownship, intruders, mask = features([0, 2, 3], 3, seed=5)
    with torch.inference_mode():
        before = model.action_logits(ownship, intruders, mask)
    with torch.no_grad():
        model.encoder[0].attn_in.weight.mul_(1.5)  # in place, as an optimiser step or a load writes it
        model.intruder_norm.weight.add_(0.2)
    with torch.inference_mode():
        after, reference = model.action_logits(ownship, intruders, mask), model(ownship, intruders, mask)[0]
    assert not torch.allclose(after, before) and torch.allclose(after, reference, atol=1e-5, rtol=1e-5)
