"""Unit conversions at the edges of the library.

Everything inside jax4wis is SI with angles in radians. Degrees, km/h, rpm and g
appear only in CLI flags, tables, plots and paper comparisons, converted here.
"""

import math

G = 9.81  # [m/s^2] standard gravity used throughout (also for "g" noise units)

_DEG = math.pi / 180.0
_RPM = 2.0 * math.pi / 60.0


def deg(x):
    """Degrees -> radians."""
    return x * _DEG


def to_deg(x):
    """Radians -> degrees."""
    return x / _DEG


def kmh(x):
    """km/h -> m/s."""
    return x / 3.6


def to_kmh(x):
    """m/s -> km/h."""
    return x * 3.6


def rpm(x):
    """rev/min -> rad/s."""
    return x * _RPM


def to_rpm(x):
    """rad/s -> rev/min."""
    return x / _RPM


def gs(x):
    """Multiples of g -> m/s^2."""
    return x * G


# Variances convert with the square of the factor.
def deg2_var(v):
    """Variance in deg^2 (or (deg/s)^2) -> rad^2 (or (rad/s)^2)."""
    return v * _DEG**2


def rpm2_var(v):
    """Variance in rpm^2 -> (rad/s)^2."""
    return v * _RPM**2


def g2_var(v):
    """Variance in g^2 -> (m/s^2)^2."""
    return v * G**2
