"""The world the drone flies in: where home is, the atmosphere, the Earth's magnetic field.

Frames as DESIGN.md: NED (north, east, down) from home; body FRD; ZYX Euler angles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["ISA_LAPSE_K_PER_M", "WGS84_A", "WGS84_E2", "World", "rotation_body_to_ned"]

ISA_LAPSE_K_PER_M = 0.0065  # troposphere temperature lapse rate (ICAO standard atmosphere)
_G = 9.80665
_R_AIR = 287.05287  # J/(kg·K), ICAO
WGS84_A = 6378137.0  # semi-major axis, m
WGS84_F = 1 / 298.257223563
WGS84_E2 = WGS84_F * (2 - WGS84_F)  # first eccentricity squared


@dataclass(frozen=True)
class World:
    """Constants of one simulated flight site (defaults: a field near Ankara, where the
    thesis drone was built; any site works)."""

    home_lat_deg: float = 39.8700
    home_lon_deg: float = 32.7500
    home_alt_msl_m: float = 1000.0
    sea_level_pa: float = 101325.0
    sea_level_temp_c: float = 15.0
    field_ut: float = 49.0  # total intensity of the Earth's field
    inclination_deg: float = 56.0  # dip, positive down
    declination_deg: float = 5.5  # east of true north

    def pressure_pa(self, alt_msl_m: float) -> float:
        """ICAO standard atmosphere pressure at an altitude above mean sea level."""
        t0 = self.sea_level_temp_c + 273.15
        return self.sea_level_pa * (1 - ISA_LAPSE_K_PER_M * alt_msl_m / t0) ** (
            _G / (_R_AIR * ISA_LAPSE_K_PER_M)
        )

    def temperature_c(self, alt_msl_m: float) -> float:
        return self.sea_level_temp_c - ISA_LAPSE_K_PER_M * alt_msl_m

    def magnetic_field_ned(self) -> tuple[float, float, float]:
        """The Earth's field in NED (µT)."""
        inc, dec = math.radians(self.inclination_deg), math.radians(self.declination_deg)
        h = self.field_ut * math.cos(inc)
        return h * math.cos(dec), h * math.sin(dec), self.field_ut * math.sin(inc)

    def geodetic(self, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        """(lat°, lon°, alt MSL m) of a NED offset from home: the local tangent plane with
        the WGS-84 radii of curvature at home (meridian M and prime vertical N, at the home
        altitude), good to a few millimetres over the few hundred metres of a flight."""
        phi = math.radians(self.home_lat_deg)
        w = math.sqrt(1 - WGS84_E2 * math.sin(phi) ** 2)
        meridian = WGS84_A * (1 - WGS84_E2) / w**3 + self.home_alt_msl_m
        prime_vertical = WGS84_A / w + self.home_alt_msl_m
        lat = self.home_lat_deg + math.degrees(north_m / meridian)
        lon = self.home_lon_deg + math.degrees(east_m / (prime_vertical * math.cos(phi)))
        return lat, lon, self.home_alt_msl_m - down_m


def rotation_body_to_ned(roll: float, pitch: float, yaw: float) -> tuple[tuple[float, ...], ...]:
    """R = Z(ψ)·Y(θ)·X(φ) (thesis eq. 3.3), rows of the matrix taking body to NED."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    sy, cy = math.sin(yaw), math.cos(yaw)
    return (
        (cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy),
        (cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy),
        (-sp, sr * cp, cr * cp),
    )
