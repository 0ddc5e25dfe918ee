"""Geo-reference of the map frame: local metres to WGS84 latitude/longitude.

The user gives the WGS84 position of the map origin and the compass heading of the map's +x
axis (degrees clockwise from true north; 90 when the map frame is ENU-aligned). Points are
rotated into east/north and converted on the local tangent plane with the WGS84 ellipsoid's
radii of curvature at the origin: the error is below a centimetre within 1 km of the origin,
plenty for a forest plot surveyed by a small UAV.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mapreview.errors import ExportError

_A = 6378137.0  # WGS84 semi-major axis (m)
_F = 1 / 298.257223563
_E2 = _F * (2 - _F)


def check_origin(origin_lat_lon: Sequence[float] | np.ndarray | None) -> tuple[float, float]:
    """``(lat, lon)`` of the map origin; ExportError when it is missing or no WGS84 position."""
    try:
        lat, lon = (float(v) for v in (origin_lat_lon if origin_lat_lon is not None else ()))
    except (TypeError, ValueError) as exc:
        raise ExportError(f"maps.geo_origin_lat_lon must be [latitude, longitude] in degrees, got {origin_lat_lon!r}") from exc
    if not (-90 < lat < 90 and -180 <= lon <= 180):
        raise ExportError(f"maps.geo_origin_lat_lon {lat}, {lon} is not a WGS84 position (latitude -90..90, longitude -180..180 degrees)")
    return lat, lon


def local_to_east_north(xy_m: np.ndarray, heading_deg: float) -> np.ndarray:
    """``(N, 2)`` map-frame metres → ``(N, 2)`` east, north metres."""
    h = np.radians(heading_deg)
    ex = np.array([np.sin(h), np.cos(h)])  # map +x in (east, north)
    ey = np.array([-np.cos(h), np.sin(h)])  # map +y: +x turned 90° counter-clockwise
    xy = np.asarray(xy_m, float).reshape(-1, 2)
    return xy[:, :1] * ex + xy[:, 1:] * ey


def local_to_wgs84(xy_m: np.ndarray, origin_lat_lon: Sequence[float] | np.ndarray | None, heading_deg: float) -> np.ndarray:
    """``(N, 2)`` map-frame metres → ``(N, 2)`` ``(longitude, latitude)`` degrees (GeoJSON order)."""
    lat0, lon0 = check_origin(origin_lat_lon)
    en = local_to_east_north(xy_m, heading_deg)
    phi = np.radians(lat0)
    w = np.sqrt(1 - _E2 * np.sin(phi) ** 2)
    m = _A * (1 - _E2) / w**3  # meridional radius of curvature
    n = _A / w  # prime-vertical radius of curvature
    lat = lat0 + np.degrees(en[:, 1] / m)
    lon = lon0 + np.degrees(en[:, 0] / (n * np.cos(phi)))
    return np.column_stack([lon, lat])
