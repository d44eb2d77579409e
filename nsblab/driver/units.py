"""Khepera speed and encoder units: rim speeds (m/s) ↔ pulses per 10 ms, counters ↔ metres."""

from __future__ import annotations

import math

from nsblab.config.schema import Robot

MAX_SPEED_UNITS = 127  # the firmware clamps D arguments to −127..127
_EPS = 1e-9  # absorbs float error so 0.15 / 0.008 * 0.008 stays inside a 0.15 limit


def speed_limits_units(robot: Robot) -> tuple[int, int]:
    """The widest integer speeds whose rim speed stays inside the robot's wheel limits."""
    lo = math.ceil(robot.wheel_speed_min_m_s / robot.speed_unit_m_s - _EPS)
    hi = math.floor(robot.wheel_speed_max_m_s / robot.speed_unit_m_s + _EPS)
    return max(lo, -MAX_SPEED_UNITS), min(hi, MAX_SPEED_UNITS)


def speed_to_units(speed_m_s: float, robot: Robot) -> int:
    """Nearest speed unit, pulled toward zero where the nearest would pass the wheel limit."""
    if not math.isfinite(speed_m_s):
        raise ValueError(f"robot {robot.id}: wheel speed {speed_m_s!r} is not a finite number")
    lo, hi = speed_limits_units(robot)
    return min(max(round(speed_m_s / robot.speed_unit_m_s), lo), hi)


def units_to_speed(units: int, robot: Robot) -> float:
    return units * robot.speed_unit_m_s


def wrap_int32(value: int) -> int:
    """Signed 32-bit wrap-around of the firmware's position counters."""
    return (value + 2**31) % 2**32 - 2**31
