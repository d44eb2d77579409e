"""What every NSB task provides: its error, its Jacobian and fast products with them.

A task is a map σ = f(p) of the stacked control points p = [p_1; …; p_l] ∈ R^{2l} (m). Velocities
are handled as (l, 2) arrays (row i is robot i's v_P in m/s), so the flattened index of robot i's
x and y is 2i and 2i+1. A ``Task`` is configured once; ``linearize`` evaluates it at one
formation and returns a ``TaskStep`` whose products cost O(l):

    apply(v)            J v                       (m,)
    apply_transpose(y)  J^T y                     (l, 2)
    solve_gram(y)       (J J^T + λ² I)^{-1} y     (m,)
    apply_pinv(y)       J^# y = J^T (J J^T + λ² I)^{-1} y
    project(v)          N v = v − J^# (J v)       the null-space projector as an operator
    velocity()          v_k = J^# (σ̇_d + Λ σ̃)    eq. (2)

An inequality task (obstacle avoidance) is ``conditional``: ``released`` drops the rows that may
not be needed and ``refine`` keeps those the lower-priority velocity makes necessary.

``entries()`` lists J's non-zeros; ``jacobian()`` (dense, for tests and the dense reference) and
the augmented projector's sparse stack are built from them.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np


@dataclass(frozen=True)
class Formation:
    """The state a controller step evaluates the tasks at (SI units).

    points: (l, 2) control points P_i (m); centres: (l, 2) axle centres C_i (m);
    target: (2,) target position c (m); target_velocity: (2,) its velocity ċ (m/s);
    obstacles: (n_o, 3) static obstacles as rows (x, y, radius) (m).
    """

    points: np.ndarray
    centres: np.ndarray
    target: np.ndarray
    target_velocity: np.ndarray
    obstacles: np.ndarray

    @property
    def size(self) -> int:
        return self.points.shape[0]


class TaskStep(ABC):
    """One task linearised at one formation: error σ̃ = σ_d − σ and products with J."""

    def __init__(
        self,
        size: int,
        error: np.ndarray,
        gain: float,
        damping: float,
        sigma_dot_d: np.ndarray | None = None,
    ) -> None:
        self.size = size  # l, the number of robots
        self.error = error  # σ̃ = σ_d − σ, shape (m,)
        self.gain = gain  # Λ = gain · I
        self.damping = damping  # λ of the damped inverse
        self.sigma_dot_d = sigma_dot_d  # feed-forward σ̇_d, shape (m,), or None for 0
        self._velocity: np.ndarray | None = None  # v_k, computed once per step

    @property
    def rows(self) -> int:
        return self.error.shape[0]

    @property
    def conditional(self) -> bool:
        """Whether some rows hold only while the lower-priority tasks need them (``refine``)."""
        return False

    def released(self) -> TaskStep:
        """The task without its conditional rows (first pass of ``nsb.compose``)."""
        return self

    def refine(self, rest: np.ndarray) -> TaskStep:
        """The task with the conditional rows that ``rest`` (l, 2), the lower-priority
        velocity composed without them, makes necessary."""
        return self

    @abstractmethod
    def apply(self, v: np.ndarray) -> np.ndarray:
        """J v for v of shape (l, 2); returns (m,)."""

    @abstractmethod
    def apply_transpose(self, y: np.ndarray) -> np.ndarray:
        """J^T y for y of shape (m,); returns (l, 2)."""

    @abstractmethod
    def solve_gram(self, y: np.ndarray) -> np.ndarray:
        """(J J^T + λ² I)^{-1} y for y of shape (m,)."""

    @abstractmethod
    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Non-zeros of J as (row, column, value) arrays, columns in the flattened 2l layout."""

    @abstractmethod
    def robot_error(self) -> np.ndarray:
        """The error for telemetry, indexed per robot where the task is per robot."""

    def error_norm(self) -> float:
        """‖σ_d − σ‖ (units of σ)."""
        return float(np.sqrt(self.error @ self.error))

    def apply_pinv(self, y: np.ndarray) -> np.ndarray:
        return self.apply_transpose(self.solve_gram(y))

    def project(self, v: np.ndarray) -> np.ndarray:
        """N v = (I − J^# J) v: what of v this task leaves alone."""
        if self.rows == 0:
            return v
        return v - self.apply_pinv(self.apply(v))

    def reference(self) -> np.ndarray:
        """σ̇_d + Λ σ̃, the right-hand side of eq. (2)."""
        rhs = self.gain * self.error
        return rhs if self.sigma_dot_d is None else rhs + self.sigma_dot_d

    def velocity(self) -> np.ndarray:
        """v_k = J^# (σ̇_d + Λ σ̃), eq. (2), shape (l, 2) in m/s (do not modify it)."""
        if self._velocity is None:
            if self.rows == 0:
                self._velocity = np.zeros((self.size, 2))
            else:
                self._velocity = self.apply_pinv(self.reference())
        return self._velocity

    def jacobian(self) -> np.ndarray:
        """Dense J, shape (m, 2l) (for tests and the dense reference only)."""
        rows, cols, vals = self.entries()
        dense = np.zeros((self.rows, 2 * self.size))
        np.add.at(dense, (rows, cols), vals)
        return dense


class Task(ABC):
    """A configured task (gain and parameters); ``linearize`` evaluates it at a formation."""

    name: ClassVar[str]

    def __init__(self, gain: float, damping: float) -> None:
        self.gain = float(gain)
        self.damping = float(damping)

    @abstractmethod
    def linearize(self, formation: Formation) -> TaskStep:
        """The task at this formation: error, Jacobian products and telemetry."""

    def error(self, formation: Formation) -> np.ndarray:
        """σ_d − σ at the formation, shape (m,)."""
        return self.linearize(formation).error

    def jacobian(self, formation: Formation) -> np.ndarray:
        """Dense ∂σ/∂p at the formation, shape (m, 2l)."""
        return self.linearize(formation).jacobian()


def robot_columns(robots: np.ndarray) -> np.ndarray:
    """Flattened columns (2i, 2i+1) of the given robots, shape (k, 2)."""
    return 2 * robots[:, None] + np.array([0, 1])
