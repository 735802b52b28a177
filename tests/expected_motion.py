"""Expected move times written out in the tests, independent of the code under test.

A rest-to-rest move of ``d`` degrees at top speed ``v`` with equal acceleration and
deceleration ``a`` (the M-660's 5000 °/s² by default) is a trapezoid when the distance
allows reaching ``v`` (``d ≥ v²/a``): ``t = d/v + v/a``; otherwise a triangle with peak
speed ``√(a·d)``: ``t = 2·√(d/a)``.
"""

from __future__ import annotations

import math

M660_ACCEL_DEG_S2 = 5000.0
"""The PI M-660's acceleration and deceleration, °/s² (datasheet figure)."""


def rest_to_rest_s(distance_deg: float, speed_deg_s: float, accel_deg_s2: float) -> float:
    """Duration of a move of ``|distance_deg|`` from rest to rest, s."""
    d = abs(distance_deg)
    if d >= speed_deg_s**2 / accel_deg_s2:
        return d / speed_deg_s + speed_deg_s / accel_deg_s2
    return 2 * math.sqrt(d / accel_deg_s2)
