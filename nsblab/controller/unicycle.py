"""Unicycle conversion of the commands (paper §IV-B, eq. (12), in ``nsblab.khepera.kinematics``)
and their quantisation to the firmware's speed lattice.

The firmware takes integer speeds (one unit = ``speed_unit_m_s``, 8 mm/s on the Khepera II, see
``nsblab.khepera.units``). ``quantise_wheels`` first clips each wheel into its limits, as the
motors would (only commands whose saturation was not managed in wheel space get there), then
picks, per robot, the nearest of the (up to four) lattice points around it that keeps both wheels
inside their limits and, when asked, ‖v_P‖ ≤ v_max; if none qualifies it starts from the point
toward zero and steps the faster wheel toward zero until both constraints hold (at worst the
robot stops). So the world never sees a wheel beyond its limit nor, when bounded, a point P
faster than v_max.
"""

from __future__ import annotations

import numpy as np

from nsblab.khepera.kinematics import point_speed

_SPEED_TOL = 1e-12  # m/s: float slack of the ‖v_P‖ ≤ v_max test

_CORNERS = np.array([[0, 0], [0, 1], [1, 0], [1, 1]])  # floor/ceil choice per wheel


def quantise_wheels(
    wheels: np.ndarray,
    unit: np.ndarray,
    lower_units: np.ndarray,
    upper_units: np.ndarray,
    ratio: np.ndarray,
    v_max: np.ndarray | None = None,
) -> np.ndarray:
    """Rim speeds (l, 2) rounded to multiples of ``unit`` inside the wheel limits (m/s).

    unit: (l,) m/s per firmware unit; lower_units, upper_units: (l,) integer wheel limits;
    ratio: (l,) b/Δ_P; v_max: (l,) bound on ‖v_P‖, or None for wheel limits only.
    """
    x = np.clip(wheels / unit[:, None], lower_units[:, None], upper_units[:, None])
    # The nearest corner is the per-wheel rounding; search the others only where it fails.
    units = np.rint(x)
    ok = _admissible(units, unit, lower_units, upper_units, ratio, v_max)
    if not ok.all():
        bad = np.flatnonzero(~ok)
        units[bad] = _nearest_admissible(
            x[bad],
            unit[bad],
            lower_units[bad],
            upper_units[bad],
            ratio[bad],
            None if v_max is None else v_max[bad],
        )
    return units * unit[:, None]


def _admissible(
    units: np.ndarray,
    unit: np.ndarray,
    lower_units: np.ndarray,
    upper_units: np.ndarray,
    ratio: np.ndarray,
    v_max: np.ndarray | None,
) -> np.ndarray:
    """Which lattice points (…, l, 2) keep both wheels in their limits and ‖v_P‖ ≤ v_max."""
    ok = ((units >= lower_units[..., None]) & (units <= upper_units[..., None])).all(axis=-1)
    if v_max is not None:
        ok &= point_speed(units * unit[..., None], ratio) <= v_max + _SPEED_TOL
    return ok


def _nearest_admissible(
    x: np.ndarray,
    unit: np.ndarray,
    lower_units: np.ndarray,
    upper_units: np.ndarray,
    ratio: np.ndarray,
    v_max: np.ndarray | None,
) -> np.ndarray:
    """The nearest admissible of the four lattice points around x, else ``_toward_zero``."""
    cand = np.floor(x)[:, None, :] + _CORNERS[None, :, :]  # (k, 4, 2) in units
    ok = _admissible(
        cand,
        unit[:, None],
        lower_units[:, None],
        upper_units[:, None],
        ratio[:, None],
        None if v_max is None else v_max[:, None],
    )
    dist = ((cand - x[:, None, :]) ** 2).sum(axis=2)
    dist[~ok] = np.inf
    chosen = cand[np.arange(cand.shape[0]), np.argmin(dist, axis=1)]
    stuck = ~ok.any(axis=1)
    if stuck.any():
        chosen[stuck] = _toward_zero(
            x[stuck],
            lower_units[stuck],
            upper_units[stuck],
            unit[stuck],
            ratio[stuck],
            None if v_max is None else v_max[stuck],
        )
    return chosen


def _toward_zero(
    x: np.ndarray,
    lower_units: np.ndarray,
    upper_units: np.ndarray,
    unit: np.ndarray,
    ratio: np.ndarray,
    v_max: np.ndarray | None,
) -> np.ndarray:
    """Truncate toward zero into the limits, then step the faster wheel toward 0 until valid."""
    units = np.clip(np.trunc(x), lower_units[:, None], upper_units[:, None])
    if v_max is None:
        return units
    for _ in range(2 * 128):  # each pass moves one wheel one unit closer to zero
        bad = point_speed(units * unit[:, None], ratio) > v_max + _SPEED_TOL
        if not bad.any():
            break
        rows = np.flatnonzero(bad)
        wheel = np.argmax(np.abs(units[rows]), axis=1)
        units[rows, wheel] -= np.sign(units[rows, wheel])
    return units
