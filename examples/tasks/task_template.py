"""A task template: two robots hold a given distance, as if tethered.

    σ = ‖p_a − p_b‖ (m), the distance between the control points of robots a and b
        (``robots: [a, b]`` in the lab file);
    σ_d = ``length_m`` (m), σ̇_d = 0;
    J = ∂σ/∂p, shape (1, 2l): uᵀ in robot a's columns, −uᵀ in robot b's, with
        u = (p_a − p_b)/‖p_a − p_b‖ (unitless), zeros elsewhere.

Name it in a lab file as ``type: task_template.py:Tether`` (the path is relative to the lab
file) or, installed in a package, ``type: mypkg.tasks:Tether``.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field, field_validator

from nsblab.config.tasks import TaskParams
from nsblab.controller.tasks import Formation, Task


class Tether(Task):
    title = "tether between two robots"  # figure titles
    error_unit = "m"  # the unit of σ̃ in figures

    class Params(TaskParams):
        length_m: float = Field(default=0.3, gt=0)  # the distance to hold (m)

        @field_validator("robots")
        @classmethod
        def _two_robots(cls, robots: list[int] | None) -> list[int] | None:
            if robots is None or len(robots) != 2:
                raise ValueError("a tether needs exactly two robots, e.g. robots: [1, 2]")
            return robots

    def _link(self, f: Formation) -> tuple[np.ndarray, np.ndarray]:
        """The rows of a and b present (none unless both are seen) and p_a − p_b (m)."""
        rows = self.members(f)
        if len(rows) < 2:
            return rows[:0], np.zeros(2)
        return rows, f.points[rows[0]] - f.points[rows[1]]

    def value(self, f: Formation) -> np.ndarray:
        rows, d = self._link(f)
        return np.array([np.hypot(*d)]) if len(rows) else np.zeros(0)

    def desired(self, f: Formation) -> float:
        return self.params.length_m

    def jacobian(self, f: Formation) -> np.ndarray:
        rows, d = self._link(f)
        jac = np.zeros((1 if len(rows) else 0, 2 * f.size))
        if len(rows):
            u = d / max(np.hypot(*d), 1e-9)  # any direction when the points coincide
            a, b = rows
            jac[0, 2 * a : 2 * a + 2] = u
            jac[0, 2 * b : 2 * b + 2] = -u
        return jac
