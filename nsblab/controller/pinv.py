"""Singularity-robust pseudo-inverse: damped least squares (Chiaverini 1997, Nakamura 1987).

Every task velocity of the NSB is v = J^# y with the damped least-squares inverse

    J^# = J^T (J J^T + λ² I)^{-1} = V diag(s_i / (s_i² + λ²)) U^T      (J = U diag(s_i) V^T).

Far from singularities (s_i ≫ λ) this is the Moore–Penrose inverse; at a singular formation the
gain of a direction is s/(s² + λ²) ≤ 1/(2λ), so a degenerate formation (collinear or coincident
robots, a robot on the circle's centre) never yields a NaN nor a velocity larger than
‖y‖/(2λ); the saturation stage then scales it to the actuator limits. λ (``controller.damping``)
is in the units of J's singular values (m for the distance tasks, dimensionless for the
centroid); its default 1e-3 damps a direction only once it is ~1000× weaker than a healthy one.

The structured tasks never form J^# : they solve (J J^T + λ² I) x = y with the structure of their
Gram matrix (diagonal, 2×2, or cyclic tridiagonal for the polygon, solved here in O(m)).
"""

from __future__ import annotations

import numpy as np


def damped_pinv(jacobian: np.ndarray, damping: float) -> np.ndarray:
    """Dense damped least-squares inverse J^# = V diag(s/(s² + λ²)) U^T, shape (n, m).

    With λ = 0 it is the Moore–Penrose inverse with singular values below 1e-12·s_max dropped.
    """
    m, n = jacobian.shape
    if m == 0:
        return np.zeros((n, 0))
    u, s, vt = np.linalg.svd(jacobian, full_matrices=False)
    if damping > 0:
        gain = s / (s * s + damping * damping)
    else:
        keep = s > 1e-12 * (s[0] if s.size else 0.0)
        gain = np.divide(1.0, s, out=np.zeros_like(s), where=keep)
    return (vt.T * gain) @ u.T


def gain_bound(damping: float) -> float:
    """The largest gain s/(s² + λ²) of the damped inverse over all s ≥ 0: 1/(2λ)."""
    return np.inf if damping <= 0 else 1.0 / (2.0 * damping)


def solve_cyclic_spd(diag: np.ndarray, off: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve G x = rhs for a symmetric positive-definite cyclic tridiagonal G in O(n), n ≥ 3.

    G[j, j] = diag[j], G[j, j+1] = G[j+1, j] = off[j] for j < n−1 and the corners
    G[0, n−1] = G[n−1, 0] = off[n−1]. With w = d₀ e₀ − off[n−1] e_{n−1},

        B = G + w wᵀ / d₀

    is tridiagonal (the corners cancel) and positive definite, so a banded Cholesky solves it;
    Sherman–Morrison removes the rank-one term: G^{-1} y = x + z (wᵀx) / (d₀ − wᵀz) with
    x = B^{-1} y, z = B^{-1} w. Both right-hand sides share one factorisation.
    """
    from scipy.linalg import solveh_banded  # large teams only: scipy.linalg costs ~0.15 s

    n = diag.shape[0]
    d0 = diag[0]
    corner = off[n - 1]
    bands = np.empty((2, n))
    bands[0, 0] = 0.0
    bands[0, 1:] = off[: n - 1]
    bands[1] = diag
    bands[1, 0] += d0
    bands[1, n - 1] += corner * corner / d0
    w = np.zeros(n)
    w[0] = d0
    w[n - 1] = -corner
    both = solveh_banded(bands, np.column_stack((rhs, w)), check_finite=False)
    x, z = both[:, 0], both[:, 1]
    return x + z * ((w @ x) / (d0 - w @ z))
