"""Kinematics of a Khepera II's control point (paper §IV-B, eq. (12)), shared by the controller
and the emulated world.

A robot's pose is its axle centre C = (x, y) and heading θ; the NSB steers the point
P = C + Δ_P (cos θ, sin θ). With rim speeds v_l, v_r (m/s), half axle b and forward/lateral
components of v_P in the robot frame, (f, s) = R(θ)ᵀ v_P, eq. (12) times the wheel radius is

    v_l = f − (b/Δ_P) s,    v_r = f + (b/Δ_P) s,

and its inverse f = (v_l + v_r)/2, s = (Δ_P/b)(v_r − v_l)/2, v_P = R(θ) (f, s); so
‖v_P‖² = f² + s² (with Δ_P = b, ‖v_P‖² = (v_l² + v_r²)/2).

With the rim speeds held for dt the axle centre runs an exact arc: v = (v_l + v_r)/2,
ω = (v_r − v_l)/(2b), Δθ = ω dt and

    Δx = (v/ω)(sin(θ + Δθ) − sin θ),    Δy = −(v/ω)(cos(θ + Δθ) − cos θ),

a straight segment (v cos θ, v sin θ) dt when |Δθ| < 1e-12. The emulated world and the
controller's prediction both move robots with ``advance_arcs``.
"""

from __future__ import annotations

import numpy as np


def control_points(poses: np.ndarray, delta_p: np.ndarray) -> np.ndarray:
    """P_i = C_i + Δ_P,i (cos θ_i, sin θ_i), shape (l, 2) (m)."""
    theta = poses[:, 2]
    return poses[:, :2] + delta_p[:, None] * np.column_stack((np.cos(theta), np.sin(theta)))


def to_wheels(v_p: np.ndarray, cos: np.ndarray, sin: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """Eq. (12): rim speeds (left, right) from v_P, shape (..., l, 2) → (..., l, 2) (m/s).

    cos, sin: (l,) of the headings; ratio: (l,) b/Δ_P.
    """
    forward = cos * v_p[..., 0] + sin * v_p[..., 1]
    lateral = ratio * (cos * v_p[..., 1] - sin * v_p[..., 0])
    return np.stack((forward - lateral, forward + lateral), axis=-1)


def from_wheels(
    wheels: np.ndarray, cos: np.ndarray, sin: np.ndarray, ratio: np.ndarray
) -> np.ndarray:
    """The inverse of eq. (12): v_P from rim speeds (left, right), shape (..., l, 2) (m/s)."""
    forward = 0.5 * (wheels[..., 0] + wheels[..., 1])
    lateral = 0.5 * (wheels[..., 1] - wheels[..., 0]) / ratio
    return np.stack((cos * forward - sin * lateral, sin * forward + cos * lateral), axis=-1)


def point_speed(wheels: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """‖v_P‖ from rim speeds (..., l, 2) (m/s); it does not depend on the heading."""
    forward = 0.5 * (wheels[..., 0] + wheels[..., 1])
    lateral = 0.5 * (wheels[..., 1] - wheels[..., 0]) / ratio
    return np.sqrt(forward * forward + lateral * lateral)


def wheel_matrices(cos: np.ndarray, sin: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """Per robot the 2×2 matrix of eq. (12) (rim speeds per m/s of v_P), shape (l, 2, 2)."""
    rot_t = np.stack((np.stack((cos, sin), -1), np.stack((-sin, cos), -1)), axis=-2)
    mix = np.stack(
        (np.stack((np.ones_like(ratio), -ratio), -1), np.stack((np.ones_like(ratio), ratio), -1)),
        axis=-2,
    )
    return mix @ rot_t


def wrap_angle(theta: np.ndarray | float) -> np.ndarray | float:
    """An angle (rad) wrapped into [−π, π)."""
    return (np.asarray(theta) + np.pi) % (2 * np.pi) - np.pi


def advance_arcs(
    poses: np.ndarray, wheels: np.ndarray, half_axle: np.ndarray, dt: float
) -> np.ndarray:
    """Poses (l, 3) after dt seconds at constant rim speeds (l, 2) (m/s) on exact arcs; θ wrapped.

    half_axle: (l,) b (m). The input is not changed.
    """
    vl, vr = wheels[:, 0], wheels[:, 1]
    v = 0.5 * (vl + vr)
    omega = (vr - vl) / (2.0 * half_axle)
    theta = poses[:, 2]
    dtheta = omega * dt
    straight = np.abs(dtheta) < 1e-12
    safe_omega = np.where(straight, 1.0, omega)
    arc_x = v / safe_omega * (np.sin(theta + dtheta) - np.sin(theta))
    arc_y = -v / safe_omega * (np.cos(theta + dtheta) - np.cos(theta))
    out = np.array(poses, dtype=float)
    out[:, 0] += np.where(straight, v * np.cos(theta) * dt, arc_x)
    out[:, 1] += np.where(straight, v * np.sin(theta) * dt, arc_y)
    out[:, 2] = wrap_angle(theta + dtheta)
    return out
