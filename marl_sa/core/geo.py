"""Local east/north coordinates around a sector centre, on BlueSky's spherical earth.

BlueSky integrates positions as lat += dt * v_north / R and lon += dt * v_east / (R cos lat) with
R = 6371 km, so this equirectangular projection about the sector centre is the inverse of its own
kinematics to within cos(lat) / cos(lat0) - 1 (below 4e-5 within 30 NM of the equator, about 2 m).
"""

import numpy as np

from marl_sa.core.units import EARTH_RADIUS_M


def enu_to_latlon(east_m, north_m, lat0_deg: float, lon0_deg: float):
    """East/north offsets (m) from (lat0, lon0) to latitude/longitude (deg). Arrays broadcast."""
    east_m = np.asarray(east_m, dtype=float)
    north_m = np.asarray(north_m, dtype=float)
    lat_deg = lat0_deg + np.degrees(north_m / EARTH_RADIUS_M)
    lon_deg = lon0_deg + np.degrees(east_m / (EARTH_RADIUS_M * np.cos(np.radians(lat0_deg))))
    return lat_deg, lon_deg


def latlon_to_enu(lat_deg, lon_deg, lat0_deg: float, lon0_deg: float):
    """Latitude/longitude (deg) to east/north offsets (m) from (lat0, lon0). Arrays broadcast."""
    lat_deg = np.asarray(lat_deg, dtype=float)
    lon_deg = np.asarray(lon_deg, dtype=float)
    north_m = np.radians(lat_deg - lat0_deg) * EARTH_RADIUS_M
    dlon = (lon_deg - lon0_deg + 180.0) % 360.0 - 180.0
    east_m = np.radians(dlon) * EARTH_RADIUS_M * np.cos(np.radians(lat0_deg))
    return east_m, north_m


def compass_to_math_rad(heading_deg):
    """BlueSky compass heading (0 = north, clockwise, deg) to a math angle (0 = east, counter-clockwise, rad)."""
    return np.radians(90.0 - np.asarray(heading_deg, dtype=float))


def bearing_deg(east_m, north_m):
    """Compass bearing (deg, 0 = north, clockwise) of a direction given by east/north components."""
    return np.degrees(np.arctan2(east_m, north_m)) % 360.0


def stereographic_view(lat_deg, lon_deg, vel_mps, heading_deg, lat0_deg: float, lon0_deg: float):
    """Aircraft on a stereographic projection about (lat0, lon0): distances true for any scene.

    Returns (pos_m (N, 2) east/north, vel_mps (N, 2), heading_deg (N,)): positions on the conformal
    projection, velocities (east, north, m/s) and compass headings turned by each aircraft's grid convergence,
    so that they stay consistent with the positions. Every pair's distance is true to within 1 / cos^2(c / 2) - 1
    (0.3 % for aircraft 600 km from the centre, 1e-5 in a 30 NM sector, where the equirectangular
    `latlon_to_enu` agrees with it).
    """
    lat0, lon0 = np.radians(lat0_deg), np.radians(lon0_deg)
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    east, north = _stereographic(lat, lon, lat0, lon0)
    # True north on the grid: the image of a small step north (south near the pole).
    dlat = np.where(lat < np.radians(89.0), 1e-6, -1e-6)
    e2, n2 = _stereographic(lat + dlat, lon, lat0, lon0)
    theta = np.arctan2(np.sign(dlat) * (e2 - east), np.sign(dlat) * (n2 - north))
    c, s = np.cos(theta), np.sin(theta)
    ve, vn = vel_mps[:, 0], vel_mps[:, 1]
    return (np.stack([east, north], axis=1), np.stack([ve * c + vn * s, vn * c - ve * s], axis=1),
            (heading_deg + np.degrees(theta)) % 360.0)


def _stereographic(lat, lon, lat0, lon0):
    dlon = lon - lon0
    cos_lat = np.cos(lat)
    denom = np.maximum(1.0 + np.sin(lat0) * np.sin(lat) + np.cos(lat0) * cos_lat * np.cos(dlon), 1e-12)
    k = 2.0 * EARTH_RADIUS_M / denom
    return k * cos_lat * np.sin(dlon), k * (np.cos(lat0) * np.sin(lat) - np.sin(lat0) * cos_lat * np.cos(dlon))
