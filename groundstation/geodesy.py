"""Local conversions between a drone's NED frame and geodetic coordinates on WGS-84.

Both directions divide (or multiply) by the radii of curvature at the origin, on the tangent
plane there: right to millimetres over the few hundred metres a fleet flies in (see
:func:`ned_to_geodetic` for what it ignores), not for kilometres.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["WGS84_A", "WGS84_E2", "WGS84_F", "geodetic_to_ned", "ned_to_geodetic"]

# WGS-84
WGS84_A = 6378137.0
WGS84_F = 1 / 298.257223563
WGS84_E2 = WGS84_F * (2 - WGS84_F)


def ned_to_geodetic(
    home_lat_deg: float,
    home_lon_deg: float,
    home_alt_m: float,
    north_m: float,
    east_m: float,
    down_m: float,
) -> tuple[float, float, float]:
    """(lat °, lon °, altitude m) of a point ``north_m``/``east_m``/``down_m`` from home.

    A local flat-Earth conversion on the WGS-84 ellipsoid: the offsets are divided by the
    radii of curvature at home (meridian M = a(1−e²)/W³ for north, prime vertical
    N = a/W times cos φ for east, W = √(1 − e² sin² φ), both at the home's height), and the
    altitude is home's minus ``down_m``. What the flat Earth ignores grows as the square of
    the distance d from home: the tangent plane's rise above the ellipsoid, d²/2R (7 mm at
    300 m, 8 cm at 1 km), and a straight east line's drift off the parallel, d²·tan φ/2R
    (under 1 cm at 300 m at mid latitudes); plenty for a fleet flying in a field, not for
    kilometres. Longitude wraps to −180…180°; latitude is clamped to ±90°."""
    _check_finite(home_lat_deg=home_lat_deg, home_lon_deg=home_lon_deg, home_alt_m=home_alt_m,
                  north_m=north_m, east_m=east_m, down_m=down_m)  # fmt: skip
    _check_latitude("home_lat_deg", home_lat_deg)
    meridian, normal, cos_phi = _radii(home_lat_deg, home_alt_m)
    lat = home_lat_deg + math.degrees(north_m / meridian)
    lon = home_lon_deg
    if cos_phi > 1e-9:  # at a pole every longitude is the same point
        lon += math.degrees(east_m / (normal * cos_phi))
    lon = (lon + 180.0) % 360.0 - 180.0
    return max(-90.0, min(90.0, lat)), lon, home_alt_m - down_m


def _check_finite(**values: Any) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{name}: expected a finite number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite number, got {value!r}")


def _check_latitude(name: str, lat_deg: float) -> None:
    if not -90 <= lat_deg <= 90:
        raise ValueError(f"{name}: {lat_deg!r} is outside -90..90")


def _radii(lat_deg: float, height_m: float) -> tuple[float, float, float]:
    """(meridian radius, prime-vertical radius, cos φ) at ``lat_deg`` and ``height_m``."""
    phi = math.radians(lat_deg)
    sin_phi = math.sin(phi)
    w = math.sqrt(1 - WGS84_E2 * sin_phi * sin_phi)
    meridian = WGS84_A * (1 - WGS84_E2) / w**3 + height_m
    normal = WGS84_A / w + height_m
    return meridian, normal, math.cos(phi)


def geodetic_to_ned(
    home: tuple[float, float, float], lat_deg: float, lon_deg: float, alt_m: float
) -> tuple[float, float, float]:
    """The inverse of :func:`ned_to_geodetic`: (north, east, down) m of the point at
    ``lat_deg``/``lon_deg`` and ``alt_m`` (above mean sea level) from ``home`` (lat °, lon °,
    height m), with the same radii of curvature; the longitude difference is taken the short
    way round (across ±180°)."""
    home_lat, home_lon, home_alt = home
    _check_finite(lat_deg=lat_deg, lon_deg=lon_deg, alt_m=alt_m)
    _check_latitude("lat_deg", lat_deg)
    meridian, normal, cos_phi = _radii(home_lat, home_alt)
    north = math.radians(lat_deg - home_lat) * meridian
    d_lon = (lon_deg - home_lon + 180.0) % 360.0 - 180.0
    east = math.radians(d_lon) * normal * cos_phi
    return north, east, home_alt - alt_m
