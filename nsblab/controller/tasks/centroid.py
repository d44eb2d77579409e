"""Task 3, centroid on the target: the mean of the control points follows the target.

    σ = (1/l) Σ_i p_i   (m),   σ_d = c,   σ̇_d = ċ (the target velocity, when ``feed_forward``),
    J = (1/l) [I₂ … I₂],   J Jᵀ = (1/l) I₂.

J has rank 2 whatever the formation, so the inverse is closed form:
J^# y = (1/l)/(1/l + λ²) · y for every robot, and N v = v − (1/l)/(1/l + λ²) · mean(v).
"""

from __future__ import annotations

import numpy as np

from nsblab.config.tasks import CentroidParams
from nsblab.controller.tasks.base import Formation, Task, TaskContext, TaskStep


class CentroidTask(Task):
    """σ = mean p_i driven to the target c, with ċ fed forward."""

    type_name = "centroid"
    Params = CentroidParams
    error_unit = "m"
    title = "centroid on the target"

    def __init__(self, gain: float, damping: float, feed_forward: bool = True) -> None:
        super().__init__(gain, damping)
        self.feed_forward = bool(feed_forward)

    @classmethod
    def from_params(cls, params: CentroidParams, context: TaskContext) -> CentroidTask:
        return cls(params.gain, context.damping, params.feed_forward)._configured(params, context)

    def linearize(self, formation: Formation) -> CentroidStep:
        error = formation.target - formation.points.sum(axis=0) / formation.size
        sigma_dot_d = formation.target_velocity if self.feed_forward else None
        return CentroidStep(formation.size, error, self.gain, self.damping, sigma_dot_d)


class CentroidStep(TaskStep):
    def apply(self, v: np.ndarray) -> np.ndarray:
        return v.sum(axis=0) / self.size

    def apply_transpose(self, y: np.ndarray) -> np.ndarray:
        out = np.empty((self.size, 2))
        out[:] = y / self.size
        return out

    def solve_gram(self, y: np.ndarray) -> np.ndarray:
        return y / (1.0 / self.size + self.damping**2)

    def project(self, v: np.ndarray) -> np.ndarray:
        shrink = (1.0 / self.size) / (1.0 / self.size + self.damping**2)
        return v - (shrink / self.size) * v.sum(axis=0)

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = self.size
        rows = np.tile([0, 1], n)
        return rows, np.arange(2 * n), np.full(2 * n, 1.0 / n)

    def robot_error(self) -> np.ndarray:
        """c − mean p_i (m), shape (2,)."""
        return self.error
