"""Task 2, distribution on a circumference: every robot at distance r from the target c.

    σ_i = ½ (p_i − c)ᵀ(p_i − c)   (m²),   σ_{i,d} = r²/2,   i = 1 … l,
    J = blockdiag((p_1 − c)ᵀ, …, (p_l − c)ᵀ)   (m),   J Jᵀ = diag(‖p_i − c‖²).

The target is treated as fixed over the step (no feed-forward, as in the paper). A robot exactly
on c has a zero row, which the damped inverse turns into a zero command.
"""

from __future__ import annotations

import numpy as np

from nsblab.config.tasks import CircumferenceParams
from nsblab.controller.tasks.base import Formation, Task, TaskContext, TaskStep, robot_columns


class CircumferenceTask(Task):
    """σ_i = ½‖p_i − c‖² driven to r²/2 (one row per robot)."""

    type_name = "circumference"
    Params = CircumferenceParams
    error_unit = "m²"
    title = "distribution on a circumference"

    def __init__(self, gain: float, radius_m: float, damping: float) -> None:
        super().__init__(gain, damping)
        self.radius = float(radius_m)

    @classmethod
    def from_params(cls, params: CircumferenceParams, context: TaskContext) -> CircumferenceTask:
        task = cls(params.gain, context.radius_m, context.damping)
        return task._configured(params, context)

    def linearize(self, formation: Formation) -> CircumferenceStep:
        diff = formation.points - formation.target
        sq = (diff * diff).sum(axis=1)
        error = 0.5 * self.radius**2 - 0.5 * sq
        return CircumferenceStep(formation.size, diff, sq, error, self.gain, self.damping)


class CircumferenceStep(TaskStep):
    def __init__(
        self,
        size: int,
        diff: np.ndarray,
        sq: np.ndarray,
        error: np.ndarray,
        gain: float,
        damping: float,
    ) -> None:
        super().__init__(size, error, gain, damping)
        self.diff = diff  # (l, 2) rows p_i − c of J
        self.gram = sq + damping**2  # diagonal of J Jᵀ + λ² I

    def apply(self, v: np.ndarray) -> np.ndarray:
        return (self.diff * v).sum(axis=1)

    def apply_transpose(self, y: np.ndarray) -> np.ndarray:
        return self.diff * y[:, None]

    def solve_gram(self, y: np.ndarray) -> np.ndarray:
        return y / self.gram

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = np.repeat(np.arange(self.size), 2)
        return rows, robot_columns(np.arange(self.size)).ravel(), self.diff.ravel()

    def robot_error(self) -> np.ndarray:
        """Per robot r²/2 − ½‖p_i − c‖² (m²)."""
        return self.error
