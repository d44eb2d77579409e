"""Khepera speed and encoder units: rim speeds (m/s) ↔ pulses per 10 ms, counters ↔ metres.

Two limits apply to a speed in units: the controller's wheel limits (``speed_limits_units``,
what the driver sends at most) and the robot's physical limit (``physical_limits_units``,
±127 units by default, what the firmware and motors do with anything larger).
"""

from __future__ import annotations

import math

from nsblab.config.schema import PHYSICAL_MAX_UNITS, Robot

MAX_SPEED_UNITS = PHYSICAL_MAX_UNITS  # the firmware clamps D arguments to −127..127
_EPS = 1e-9  # absorbs float error so 0.15 / 0.008 * 0.008 stays inside a 0.15 limit


def speed_limits_units(robot: Robot) -> tuple[int, int]:
    """The widest integer speeds whose rim speed stays inside the robot's wheel limits."""
    lo = math.ceil(robot.wheel_speed_min_m_s / robot.speed_unit_m_s - _EPS)
    hi = math.floor(robot.wheel_speed_max_m_s / robot.speed_unit_m_s + _EPS)
    return max(lo, -MAX_SPEED_UNITS), min(hi, MAX_SPEED_UNITS)


def physical_limits_units(robot: Robot) -> tuple[int, int]:
    """The widest integer speeds the robot itself drives (symmetric, at most ±127)."""
    return -robot.physical_max_units, robot.physical_max_units


def speed_to_units(speed_m_s: float, robot: Robot, *, physical: bool = False) -> int:
    """Nearest speed unit, pulled toward zero where the nearest would pass the wheel limit
    (the controller's, or with ``physical`` the robot's own)."""
    if not math.isfinite(speed_m_s):
        raise ValueError(f"robot {robot.id}: wheel speed {speed_m_s!r} is not a finite number")
    lo, hi = physical_limits_units(robot) if physical else speed_limits_units(robot)
    return min(max(round(speed_m_s / robot.speed_unit_m_s), lo), hi)


def units_to_speed(units: int, robot: Robot) -> float:
    return units * robot.speed_unit_m_s


def wrap_int32(value: int) -> int:
    """Signed 32-bit wrap-around of the firmware's position counters."""
    return (value + 2**31) % 2**32 - 2**31
