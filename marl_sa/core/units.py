"""Unit conversions, in one place. Everything inside marl_sa is SI; names carry their unit."""

KT_TO_MPS = 1852.0 / 3600.0  # one knot in m/s
NM_TO_M = 1852.0  # one nautical mile in m
FT_TO_M = 0.3048  # one foot in m
FPM_TO_MPS = FT_TO_M / 60.0

EARTH_RADIUS_M = 6371000.0  # BlueSky's Rearth (bluesky.tools.aero); its kinematics integrate on this sphere

# The paper's separation minima.
R_PZ_M = 5.0 * NM_TO_M  # horizontal protection-zone radius: 5 NM = 9260 m
R_NMAC_M = 500.0 * FT_TO_M  # NMAC radius: 500 ft = 152.4 m
H_PZ_M = 1000.0 * FT_TO_M  # vertical protection zone (BlueSky's default half-height)
H_NMAC_M = 100.0 * FT_TO_M  # the usual NMAC vertical limit


def kt_to_mps(kt):
    return kt * KT_TO_MPS


def mps_to_kt(mps):
    return mps / KT_TO_MPS


def nm_to_m(nm):
    return nm * NM_TO_M


def m_to_nm(m):
    return m / NM_TO_M


def ft_to_m(ft):
    return ft * FT_TO_M


def m_to_ft(m):
    return m / FT_TO_M
