"""Task 4, polygon with equal edges: consecutive robots around the target at equal distances.

Robots are ordered by their polar angle around the target c, a_0, …, a_{l−1} (a stable sort, so
ties keep the config order); edge j joins a_j to a_{j+1} (indices mod l):

    σ_j = ‖p_{a_{j+1}} − p_{a_j}‖   (m),   σ_{j,d} = 2 r sin(π/l)   (the regular l-gon of radius r),
    row j of J: −u_jᵀ in robot a_j's columns, +u_jᵀ in a_{j+1}'s, u_j = (p_{a_{j+1}} − p_{a_j})/σ_j.

Consecutive rows share one robot, so J Jᵀ is cyclic tridiagonal: diagonal 2‖u_j‖², off-diagonal
−u_j·u_{j+1} (the corner couples edge l−1 with edge 0). With the damping it is positive
definite and ``solve_cyclic_spd`` solves it in O(l). For two robots both edges join the same pair
and J Jᵀ is a full 2×2; a single robot has no edge. Small teams invert the l×l Gram matrix
once per step instead (cheaper in Python than the banded solver's call overhead). An edge
shorter than ``threshold`` has an undefined direction and a zero row.
"""

from __future__ import annotations

import math

import numpy as np

from nsblab.config.tasks import PolygonParams
from nsblab.controller.pinv import solve_cyclic_spd
from nsblab.controller.tasks.base import Formation, Task, TaskContext, TaskStep, robot_columns

SMALL_TEAM = 12  # up to this many robots the l×l Gram is inverted once per step


def angular_order(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Robot indices sorted by polar angle around the centre (counter-clockwise from −π)."""
    d = points - centre
    return np.argsort(np.arctan2(d[:, 1], d[:, 0]), kind="stable")


class PolygonTask(Task):
    """σ_j = length of edge j of the angular polygon, driven to 2 r sin(π/l)."""

    type_name = "polygon"
    Params = PolygonParams
    error_unit = "m"
    title = "polygon with equal edges"

    def __init__(
        self, gain: float, radius_m: float, damping: float, threshold: float = 1e-6
    ) -> None:
        super().__init__(gain, damping)
        self.radius = float(radius_m)
        self.threshold = float(threshold)

    def edge_length(self, size: int) -> float:
        """Desired edge 2 r sin(π/l) (m) for a team of l = size robots."""
        return 2.0 * self.radius * math.sin(math.pi / size)

    @classmethod
    def from_params(cls, params: PolygonParams, context: TaskContext) -> PolygonTask:
        task = cls(params.gain, context.radius_m, context.damping, context.singular_threshold)
        return task._configured(params, context)

    def linearize(self, formation: Formation) -> PolygonStep:
        size = formation.size
        if size < 2:
            empty = np.zeros(0, dtype=int)
            return PolygonStep(size, empty, np.zeros((0, 2)), np.zeros(0), self.gain, self.damping)
        order = angular_order(formation.points, formation.target)
        ordered = formation.points[order]
        edge = np.concatenate((ordered[1:], ordered[:1])) - ordered
        length = np.sqrt((edge * edge).sum(axis=1))
        u = edge / np.maximum(length, self.threshold)[:, None]
        u[length <= self.threshold] = 0.0
        error = self.edge_length(size) - length
        return PolygonStep(size, order, u, error, self.gain, self.damping)


class PolygonStep(TaskStep):
    def __init__(
        self,
        size: int,
        order: np.ndarray,
        u: np.ndarray,
        error: np.ndarray,
        gain: float,
        damping: float,
    ) -> None:
        super().__init__(size, error, gain, damping)
        self.order = order  # a_0 … a_{l−1}
        self.u = u  # (l, 2) edge directions, in angular order
        if size >= 2:
            self.head = np.concatenate((order[1:], order[:1]))  # a_{j+1}
            self.diag = 2.0 * (u * u).sum(axis=1) + damping**2
            self.off = -(u * np.concatenate((u[1:], u[:1]))).sum(axis=1)
        self._inverse: np.ndarray | None = None  # G^{-1} of a small team, built on first use

    def apply(self, v: np.ndarray) -> np.ndarray:
        return (self.u * (v[self.head] - v[self.order])).sum(axis=1)

    def apply_transpose(self, y: np.ndarray) -> np.ndarray:
        w = self.u * y[:, None]
        out = np.empty((self.size, 2))
        out[self.order] = np.concatenate((w[-1:], w[:-1])) - w
        return out

    def solve_gram(self, y: np.ndarray) -> np.ndarray:
        if self.size > SMALL_TEAM:
            return solve_cyclic_spd(self.diag, self.off, y)
        if self._inverse is None:
            self._inverse = np.linalg.inv(self._dense_gram())
        return self._inverse @ y

    def _dense_gram(self) -> np.ndarray:
        """J Jᵀ + λ² I as a matrix (small teams; two robots share both edges)."""
        n = self.size
        gram = np.diag(self.diag)
        rows = np.arange(n)
        nxt = np.concatenate((rows[1:], rows[:1]))
        np.add.at(gram, (rows, nxt), self.off)
        np.add.at(gram, (nxt, rows), self.off)
        return gram

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = self.rows
        tail = robot_columns(self.order)
        head = np.roll(tail, -1, axis=0)
        rows = np.repeat(np.arange(m), 4)
        cols = np.concatenate((tail, head), axis=1).ravel()
        vals = np.concatenate((-self.u, self.u), axis=1).ravel()
        return rows, cols, vals

    def robot_error(self) -> np.ndarray:
        """Per robot the error 2 r sin(π/l) − σ of the edge from it to its successor (m)."""
        out = np.zeros(self.size)
        out[self.order] = self.error
        return out
