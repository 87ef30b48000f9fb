"""The observation spec pinned: names, order, widths and scales, and the features, the policy and the checkpoint
reader agreeing with it. A change here is a change of the observation: checkpoints trained on another layout
do not load, and the policy's scales change meaning."""

import numpy as np
import pytest
import torch

from marl_sa.core import features, obs_spec
from marl_sa.core.obs_spec import (
    DISTANCE,
    INTRUDER_DIM,
    INTRUDER_NAMES,
    INTRUDER_SCALES,
    OWNSHIP_DIM,
    OWNSHIP_NAMES,
    OWNSHIP_SCALES,
    SPEED,
    UNSCALED,
    Intruder,
    Ownship,
)
from marl_sa.core.units import KT_TO_MPS, R_NMAC_M, R_PZ_M
from marl_sa.rl import policy_file
from marl_sa.rl.policy import KINDS, PolicyConfig, make_policy


def test_names_order_and_widths():
    assert OWNSHIP_NAMES == ("cas_mps", "speed_deviation_mps")
    assert INTRUDER_NAMES == ("d_nmac_m", "d_pz_m", "sin_bearing", "cos_bearing", "los", "v_radial_mps",
                              "v_tangential_mps")
    assert (OWNSHIP_DIM, INTRUDER_DIM) == (2, 7)
    for group in (Ownship, Intruder):
        # Columns 0..n-1, none an alias of another (an IntEnum folds a repeated value into an alias silently).
        assert [c.value for c in group] == list(range(len(group))) == list(range(len(group.__members__)))


def test_scales():
    assert OWNSHIP_SCALES == (SPEED, SPEED)
    assert INTRUDER_SCALES == (DISTANCE, DISTANCE, UNSCALED, UNSCALED, UNSCALED, SPEED, SPEED)
    assert obs_spec.DIST_SCALE_M == R_PZ_M == PolicyConfig().dist_scale_m
    assert obs_spec.SPEED_SCALE_MPS == 140.0 * KT_TO_MPS == PolicyConfig().speed_scale_mps
    assert obs_spec.inverse_scales(INTRUDER_SCALES, 2.0, 4.0) == [0.5, 0.5, 1.0, 1.0, 1.0, 0.25, 0.25]


@pytest.mark.parametrize("kind", KINDS)
def test_the_policy_takes_its_widths_and_scale_vectors_from_the_spec(kind):
    cfg = PolicyConfig(kind=kind, d_model=16, ffn=32, heads=2, attn_hidden=8, dist_scale_m=1000.0,
                       speed_scale_mps=50.0)
    model = make_policy(cfg)
    inv_dist, inv_speed = np.float32(1.0 / 1000.0), np.float32(1.0 / 50.0)
    intruder = {Intruder.D_NMAC_M: inv_dist, Intruder.D_PZ_M: inv_dist, Intruder.SIN_BEARING: 1.0,
                Intruder.COS_BEARING: 1.0, Intruder.LOS: 1.0, Intruder.V_RADIAL_MPS: inv_speed,
                Intruder.V_TANGENTIAL_MPS: inv_speed}
    np.testing.assert_array_equal(model.intruder_scale.numpy(), [intruder[c] for c in Intruder])
    np.testing.assert_array_equal(model.ownship_scale.numpy(), [inv_speed, inv_speed])
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert policy_file.expected_shapes(cfg.to_dict()) == shapes
    first = ("intruder_proj", "cls_proj") if kind == "transformer" else ("intruder_enc.0", "ownship_enc.0")
    assert shapes[f"{first[0]}.weight"][1] == INTRUDER_DIM
    assert shapes[f"{first[1]}.weight"][1] == (cfg.d_model if kind == "transformer" else 0) + OWNSHIP_DIM


def test_the_policy_folds_the_speed_deviation_column():
    model = make_policy(PolicyConfig())
    own = torch.tensor([[30.0, -5.0], [40.0, 6.0]])
    scaled = model.scale_ownship(own)
    expect = own.clone()
    expect[:, Ownship.SPEED_DEVIATION_MPS] = own[:, Ownship.SPEED_DEVIATION_MPS].abs()
    torch.testing.assert_close(scaled, expect * model.ownship_scale, rtol=0.0, atol=0.0)


def test_the_features_fill_each_column_with_what_its_name_says():
    # Ownship at the origin heading north at 30 m/s (desired 35); intruder 3 km east and 4 km north, heading west
    # at 20 m/s: d = 5 km, in LoS, bearing 36.87 deg to the right, closing on the radial axis.
    pos = np.array([[0.0, 0.0], [3000.0, 4000.0]])
    vel = np.array([[0.0, 30.0], [-20.0, 0.0]])
    own, intruders = features.observe(pos, vel, [0.0, 270.0], [30.0, 20.0], [35.0, 20.0])
    assert own.shape == (2, OWNSHIP_DIM) and intruders.shape == (2, 1, INTRUDER_DIM)
    assert own[0, Ownship.CAS_MPS] == 30.0 and own[0, Ownship.SPEED_DEVIATION_MPS] == -5.0
    e = np.array([0.6, 0.8])  # radial unit vector east, north
    rel_v = vel[1] - vel[0]
    expect = {Intruder.D_NMAC_M: 5000.0 - R_NMAC_M, Intruder.D_PZ_M: 5000.0 - R_PZ_M, Intruder.SIN_BEARING: -0.6,
              Intruder.COS_BEARING: 0.8, Intruder.LOS: 1.0, Intruder.V_RADIAL_MPS: rel_v @ e,
              Intruder.V_TANGENTIAL_MPS: rel_v @ np.array([-e[1], e[0]])}
    np.testing.assert_allclose(intruders[0, 0], [expect[c] for c in Intruder], rtol=0.0, atol=1e-9)
    batch = features.observe_within(pos, vel, [0.0, 270.0], [30.0, 20.0], [35.0, 20.0], features.Screen(1e5))
    np.testing.assert_array_equal(batch.intruders, intruders.astype(np.float32))


@pytest.mark.parametrize("first, second", [(a, b) for a in range(INTRUDER_DIM) for b in range(INTRUDER_DIM) if a != b])
def test_the_features_paired_writes_follow_the_columns_wherever_they_are(first, second):
    rows = np.arange(INTRUDER_DIM)[features._two_rows(first, second)]
    assert rows.tolist() == [first, second]
