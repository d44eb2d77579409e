"""A plain dense reference of the controller, for the tests and the benchmark only.

Every task's Jacobian is formed as a dense (m, 2l) matrix, its inverse by SVD
(``pinv.damped_pinv``), the projectors N = I − J^# J as 2l×2l matrices multiplied out left to
right (nested) or from the stacked Jacobian (augmented), the unicycle map as a block-diagonal
2l×2l matrix, and the nearest obstacles by brute force. It shares nothing with the structured
path but the task definitions (errors and Jacobian entries, checked against finite differences)
and the saturation rules, so agreement of the two validates the O(l) operators.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.linalg import block_diag

from nsblab.config.schema import Lab
from nsblab.controller import nsb
from nsblab.controller.controller import Controller, _Team
from nsblab.controller.pinv import damped_pinv
from nsblab.controller.tasks import Task, TaskStep, build_tasks
from nsblab.khepera.kinematics import wheel_matrices


def dense_compose(steps: Sequence[TaskStep], projection: str, damping: float) -> np.ndarray:
    """v̄_k (n_tasks, l, 2) with dense matrices: nested eq. (4) or augmented projectors."""
    size = steps[0].size
    n = 2 * size
    eye = np.eye(n)
    out = np.empty((len(steps), size, 2))
    product = eye  # N_1 N_2 … N_{k−1}
    stacked: list[np.ndarray] = []
    for k, step in enumerate(steps):
        jac = step.jacobian()
        inverse = damped_pinv(jac, damping)
        v = inverse @ step.reference() if jac.shape[0] else np.zeros(n)
        if projection == "nested":
            out[k] = (product @ v).reshape(size, 2)
            product = product @ (eye - inverse @ jac)
        else:
            if stacked:
                ja = np.vstack(stacked)
                v = (eye - damped_pinv(ja, damping) @ ja) @ v
            out[k] = v.reshape(size, 2)
            stacked.append(jac)
    return out


class DenseController(Controller):
    """The same controller with the dense reference composition and unicycle map."""

    def __init__(self, lab: Lab, **overrides: Any) -> None:
        super().__init__(lab, **overrides)

    def _build_tasks(self, lab: Lab, specs: Sequence[Any] | None = None) -> list[Task]:
        arena = (lab.arena.width_m, lab.arena.height_m)
        robot_ids = [r.id for r in lab.robots]
        return build_tasks(
            lab.controller, brute_force=True, arena=arena, specs=specs, robot_ids=robot_ids
        )

    def _compose(self, steps: list[TaskStep]) -> np.ndarray:
        return nsb.compose(steps, lambda s: dense_compose(s, self.projection, self.damping))

    def _wheels(self, v_p: np.ndarray, cos: np.ndarray, sin: np.ndarray, team: _Team) -> np.ndarray:
        matrix = block_diag(*wheel_matrices(cos, sin, team.ratio))
        flat = v_p.reshape(-1, matrix.shape[0])
        return (flat @ matrix.T).reshape(v_p.shape)
