"""The observation's layout, in one place: the ownship and intruder features in column order, their widths, and
the scale the policy divides each by.

Every module that builds, sizes, checks or reads observations takes the layout from here: `marl_sa.core.features`
computes the columns, the environments and the rollout size their arrays, the policy builds its input layers
and scale vectors, `marl_sa.rl.policy_file` the shapes of a checkpoint's input layers, the trainer reads the
columns it reports. A new feature is a member here with its scale, and its computation in `marl_sa.core.features`.

A member's value is its column: ``intruders[..., Intruder.LOS]``. The features are SI (m, m/s); scaling for the
network is the policy's input layer, which divides each column by the `PolicyConfig` scale its kind names
(`inverse_scales`). Neither numpy nor torch: the torch-free checkpoint reader imports it too.
"""

from __future__ import annotations

from enum import IntEnum

from marl_sa.core.units import R_PZ_M, kt_to_mps


class Ownship(IntEnum):
    """The columns of ``ownship`` (..., OWNSHIP_DIM)."""

    CAS_MPS = 0
    # cas - desired, signed; the paper's network sees its absolute value (PolicyConfig.signed_speed_deviation)
    SPEED_DEVIATION_MPS = 1


class Intruder(IntEnum):
    """The columns of ``intruders`` (..., INTRUDER_DIM), for ownship i and intruder j at horizontal distance d.

    theta is the bearing of j relative to i's heading (dead ahead cos = 1, on the left sin = +1); the relative
    velocity is v_j - v_i; the radial axis is the unit vector from i to j, the tangential axis that vector turned
    90 deg counter-clockwise.
    """

    D_NMAC_M = 0  # d - r_nmac
    D_PZ_M = 1  # d - r_pz
    SIN_BEARING = 2  # sin(theta)
    COS_BEARING = 3  # cos(theta)
    LOS = 4  # 1.0 where d <= r_pz, else 0.0
    V_RADIAL_MPS = 5  # relative velocity along the radial axis
    V_TANGENTIAL_MPS = 6  # relative velocity along the tangential axis


OWNSHIP_DIM = len(Ownship)
INTRUDER_DIM = len(Intruder)
OWNSHIP_NAMES = tuple(c.name.lower() for c in Ownship)
INTRUDER_NAMES = tuple(c.name.lower() for c in Intruder)

# What the policy divides a column by: PolicyConfig.dist_scale_m, PolicyConfig.speed_scale_mps, or nothing.
DISTANCE, SPEED, UNSCALED = "distance", "speed", "unscaled"
# Keyed per group: members of two IntEnums with the same column are equal as dict keys.
_OWNSHIP_SCALE = {Ownship.CAS_MPS: SPEED, Ownship.SPEED_DEVIATION_MPS: SPEED}
_INTRUDER_SCALE = {
    Intruder.D_NMAC_M: DISTANCE,
    Intruder.D_PZ_M: DISTANCE,
    Intruder.SIN_BEARING: UNSCALED,
    Intruder.COS_BEARING: UNSCALED,
    Intruder.LOS: UNSCALED,
    Intruder.V_RADIAL_MPS: SPEED,
    Intruder.V_TANGENTIAL_MPS: SPEED,
}
# In column order; a member without a scale fails here, at import.
OWNSHIP_SCALES = tuple(_OWNSHIP_SCALE[c] for c in Ownship)
INTRUDER_SCALES = tuple(_INTRUDER_SCALE[c] for c in Intruder)

# The policy's default scales (PolicyConfig): the protection-zone radius (5 NM) and 140 kt, about the EC35's top
# speed, so the features the network sees are of order 1 in a sector.
DIST_SCALE_M = R_PZ_M
SPEED_SCALE_MPS = kt_to_mps(140.0)


def inverse_scales(scales: tuple[str, ...], dist_scale_m: float, speed_scale_mps: float) -> list[float]:
    """What the policy multiplies each column of a group by (``scales``: OWNSHIP_SCALES or INTRUDER_SCALES):
    1 / dist_scale_m (m) for a distance, 1 / speed_scale_mps (m/s) for a speed, 1.0 for an unscaled column."""
    factor = {DISTANCE: 1.0 / dist_scale_m, SPEED: 1.0 / speed_scale_mps, UNSCALED: 1.0}
    return [factor[s] for s in scales]
