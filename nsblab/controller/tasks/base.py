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

A task written on the dense default path (``Task.value``/``jacobian``, see ``Task``) gets a
``MatrixStep``: J as an (m, 2l) array and the m×m Gram J Jᵀ + λ² I factorised by Cholesky once
per step, O(m² l + m³), fine up to about a hundred robots. Structured tasks override
``linearize`` with their own O(l) step; ``value``/``jacobian`` stay their specification.
"""

from __future__ import annotations

import sys
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from nsblab.config.tasks import TaskParams
from nsblab.errors import UserError


class TaskShapeError(UserError, ValueError):
    """A task's ``value``/``jacobian``/``desired``/… returned an array of the wrong shape; the
    message names the task's label and class, the method, what it returned and what fits."""


@dataclass(frozen=True)
class Formation:
    """The state a controller step evaluates the tasks at (SI units).

    points: (l, 2) control points P_i (m); centres: (l, 2) axle centres C_i (m);
    target: (2,) target position c (m); target_velocity: (2,) its velocity ċ (m/s);
    obstacles: (n_o, 3) static obstacles as rows (x, y, radius) (m);
    ids: (l,) the robots' ids in row order (None: 0 … l−1); headings: (l,) measured θ_i (rad,
    None: unknown).
    """

    points: np.ndarray
    centres: np.ndarray
    target: np.ndarray
    target_velocity: np.ndarray
    obstacles: np.ndarray
    ids: np.ndarray | None = None
    headings: np.ndarray | None = None

    def rows_of(self, robot_ids: Sequence[int] | None) -> np.ndarray:
        """Rows of the given robots that are present, in the given order (None: every row)."""
        if robot_ids is None:
            return np.arange(self.size)
        ids = np.arange(self.size) if self.ids is None else self.ids
        where = {int(i): k for k, i in enumerate(ids)}
        return np.array([where[i] for i in robot_ids if i in where], dtype=int)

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

    def needed(self, rest: np.ndarray) -> np.ndarray:
        """Which rows ``rest`` (l, 2), the lower-priority velocity, makes necessary (bool (m,));
        every row of a task without conditional rows."""
        return np.ones(self.rows, dtype=bool)

    def subset(self, keep: np.ndarray) -> TaskStep:
        """The task with only the rows ``keep`` (bool (m,)); a task without conditional rows is
        always whole."""
        return self

    def released(self) -> TaskStep:
        """The task without its conditional rows (first pass of ``nsb.compose``)."""
        return self.subset(np.zeros(self.rows, dtype=bool))

    def refine(self, rest: np.ndarray) -> TaskStep:
        """The task with the conditional rows that ``rest`` (l, 2), the lower-priority
        velocity composed without them, makes necessary."""
        return self.subset(self.needed(rest))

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


@dataclass(frozen=True)
class TaskContext:
    """What a task may know of its lab besides its own parameters (SI units)."""

    damping: float = 1e-3  # λ of the damped inverse
    singular_threshold: float = 1e-6
    radius_m: float = 0.30  # controller.radius_m
    arena: tuple[float, float] = (1.6, 1.5)  # width, height (m)
    robot_ids: tuple[int, ...] = ()  # the lab's robots, config order
    brute_force: bool | None = None  # the obstacle search (None: by team size)
    extra: dict[str, Any] = field(default_factory=dict)


class Task:
    """A configured task: parameters, gain Λ and the damping λ of its inverse.

    Write a task by giving, at a formation f (``Formation``, rows of p = [p_1; …; p_l]):

        value(f)         σ(p), shape (m,)
        jacobian(f)      J = ∂σ/∂p, shape (m, 2l), robot row i in columns 2i (x) and 2i+1 (y)
        desired(f)       σ_d, shape (m,) or a scalar (default 0)
        desired_rate(f)  σ̇_d, shape (m,), or None for 0 (default)
        error(f)         σ̃ = σ_d − σ (override to wrap angles)

    and ``Params`` (a ``TaskParams`` subclass) for its lab-file fields. The controller then
    uses J as a matrix (``MatrixStep``). A task with structure may instead override
    ``linearize`` and return its own ``TaskStep`` with O(l) products (the built-in tasks do);
    ``value``/``jacobian`` then stay the specification the fast path is tested against.
    ``inequality = True`` makes every row a lower bound σ ≥ σ_d, active only while violated and
    released set-based (as obstacle avoidance is).
    """

    name: str  # the label in telemetry and traces: the entry's name, else its type
    type_name: ClassVar[str] = ""  # a built-in's ``type:`` in the lab file
    Params: ClassVar[type[TaskParams]] = TaskParams
    inequality: ClassVar[bool] = False
    error_unit: ClassVar[str] = ""  # unit of ‖σ̃‖ (figures' y-label)
    title: ClassVar[str] = ""  # a short title for figures

    def __init__(self, gain: float, damping: float) -> None:
        self.gain = float(gain)
        self.damping = float(damping)
        self.name = type(self).type_name or type(self).__name__
        self.params: TaskParams | None = None
        self.context = TaskContext(damping=self.damping)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        dense = cls.value is not Task.value and cls.jacobian is not Task.jacobian
        if cls.linearize is Task.linearize and not dense:
            raise TypeError(f"{cls.__name__}: define value() and jacobian(), or linearize()")

    @classmethod
    def from_params(cls, params: TaskParams, context: TaskContext) -> Task:
        """The task of a lab-file entry; built-in tasks map it onto their constructor."""
        task = cls.__new__(cls)
        Task.__init__(task, params.gain, context.damping)
        task.params, task.context, task.name = params, context, params.label
        task.setup()
        return task

    def _configured(self, params: TaskParams, context: TaskContext) -> Task:
        """Self with the entry and context attached (for built-ins' ``from_params``)."""
        self.params, self.context, self.name = params, context, params.label
        return self

    def setup(self) -> None:
        """Called once by ``from_params``: precompute from ``self.params``/``self.context``."""

    def members(self, formation: Formation) -> np.ndarray:
        """Rows of the robots this task acts on (``robots:`` of a local task, else all)."""
        robots = None if self.params is None else self.params.robots
        return formation.rows_of(robots)

    # --- the dense default path ---------------------------------------------------------------

    def value(self, formation: Formation) -> np.ndarray:
        """σ at the formation, shape (m,)."""
        raise NotImplementedError(f"{type(self).__name__} defines linearize() only")

    def desired(self, formation: Formation) -> np.ndarray | float:
        """σ_d, shape (m,) or a scalar."""
        return 0.0

    def desired_rate(self, formation: Formation) -> np.ndarray | None:
        """σ̇_d, shape (m,), or None for 0."""
        return None

    def error(self, formation: Formation) -> np.ndarray:
        """σ̃ = σ_d − σ at the formation, shape (m,)."""
        if type(self).linearize is not Task.linearize:
            return self.linearize(formation).error
        return self._dense_error(formation)

    def _dense_error(self, formation: Formation) -> np.ndarray:
        if type(self).error is not Task.error:  # the task wraps its own error
            return self._vector("error()", self.error(formation))
        value = self._vector("value()", self.value(formation))
        desired = np.asarray(self.desired(formation), dtype=float)
        if desired.ndim and desired.shape != value.shape:
            self._wrong_shape("desired()", desired.shape, f"a scalar or {value.shape} as value()")
        return desired - value

    def _vector(self, method: str, result: Any) -> np.ndarray:
        """``result`` as σ-shaped (m,) floats, else a TaskShapeError."""
        out = np.asarray(result, dtype=float)
        if out.ndim != 1:
            self._wrong_shape(method, out.shape, "(m,): one entry per row of σ")
        return out

    def _wrong_shape(self, method: str, got: tuple[int, ...], expected: str) -> None:
        cls = type(self)
        module = sys.modules.get(cls.__module__)
        where = Path(getattr(module, "__file__", None) or cls.__module__).name
        raise TaskShapeError(
            f"task {self.name!r} (class {cls.__qualname__} in {where}): {method} returned "
            f"shape {got}, expected {expected}"
        )

    def jacobian(self, formation: Formation) -> np.ndarray:
        """J = ∂σ/∂p at the formation, shape (m, 2l)."""
        return self.linearize(formation).jacobian()

    def robot_errors(self, formation: Formation, error: np.ndarray) -> np.ndarray:
        """The error for telemetry, from σ̃ of every row (default: σ̃ itself)."""
        return error

    def linearize(self, formation: Formation) -> TaskStep:
        """The task at this formation; by default J as a matrix (``MatrixStep``)."""
        error = self._dense_error(formation)
        jac = np.asarray(self.jacobian(formation), dtype=float)
        rows, columns = error.size, 2 * formation.size
        if jac.shape != (rows, columns):
            self._wrong_shape(
                "jacobian()",
                jac.shape,
                f"({rows}, {columns}): a row per entry of σ (m = {rows}), two columns per robot "
                f"(2l = {columns} for {formation.size} robots)",
            )
        rate = self.desired_rate(formation)
        if rate is not None:
            rate = np.asarray(rate, dtype=float)
            if rate.shape != (rows,):
                self._wrong_shape("desired_rate()", rate.shape, f"({rows},) or None")
        if not self.inequality:
            step = MatrixStep(formation.size, error, jac, self.gain, self.damping, rate)
            step.telemetry = self.robot_errors(formation, error)
            return step
        # σ ≥ σ_d: a row is a candidate only while violated (σ̃ > 0), released set-based.
        active = error > 0
        step = MatrixStep(
            formation.size,
            error[active],
            jac[active],
            self.gain,
            self.damping,
            None if rate is None else rate[active],
            set_based=True,
        )
        step.telemetry = self.robot_errors(formation, np.maximum(error, 0.0))
        return step


class MemberPositionsTask(Task):
    """A task on the members' own positions, written on the dense default path:

        σ = (p_{a_1}; …; p_{a_μ}) ∈ R^{2μ} (m),   J = [0 … I₂ … 0] per member (its own columns),

    and per robot ‖σ̃_j‖ (m) in telemetry, 0 for the robots that are not members. Subclasses
    give ``desired`` (and ``desired_rate``, or ``error``) only.
    """

    error_unit = "m"

    def value(self, f: Formation) -> np.ndarray:
        return f.points[self.members(f)].reshape(-1)

    def jacobian(self, f: Formation) -> np.ndarray:
        rows = self.members(f)
        jac = np.zeros((2 * len(rows), 2 * f.size))
        jac[np.arange(2 * len(rows)), robot_columns(rows).ravel()] = 1.0
        return jac

    def robot_errors(self, f: Formation, error: np.ndarray) -> np.ndarray:
        out = np.zeros(f.size)
        out[self.members(f)] = np.hypot(*error.reshape(-1, 2).T)
        return out


class MatrixStep(TaskStep):
    """A task given by its Jacobian as a matrix: the default path of a written task.

    J^# y = Jᵀ (J Jᵀ + λ² I)^{-1} y, the m×m Gram factorised once per step (Cholesky). With
    ``set_based`` (an inequality task) row j is released when (J v_rest)_j ≥ Λ σ̃_j, the lower
    tasks already opening it at the task's own rate (the obstacle rule, made generic).
    """

    def __init__(
        self,
        size: int,
        error: np.ndarray,
        jac: np.ndarray,
        gain: float,
        damping: float,
        sigma_dot_d: np.ndarray | None = None,
        set_based: bool = False,
    ) -> None:
        super().__init__(size, error, gain, damping, sigma_dot_d)
        self.jac = jac
        self.set_based = set_based  # rows still to be settled by ``refine``
        self.bound = set_based  # the rows are lower bounds (kept by the subsets)
        self.telemetry: np.ndarray = error
        self._factor: Any = None

    @property
    def conditional(self) -> bool:
        return self.set_based and self.rows > 0

    def subset(self, keep: np.ndarray) -> MatrixStep:
        if not self.set_based:
            return self
        rate = None if self.sigma_dot_d is None else self.sigma_dot_d[keep]
        out = MatrixStep(self.size, self.error[keep], self.jac[keep], self.gain, self.damping, rate)
        out.telemetry, out.bound = self.telemetry, self.bound
        return out

    def needed(self, rest: np.ndarray) -> np.ndarray:
        return self.apply(rest) < self.gain * self.error

    def apply(self, v: np.ndarray) -> np.ndarray:
        return self.jac @ v.reshape(-1)

    def apply_transpose(self, y: np.ndarray) -> np.ndarray:
        return (self.jac.T @ y).reshape(self.size, 2)

    def solve_gram(self, y: np.ndarray) -> np.ndarray:
        # Imported here: the built-in tasks solve their own Gram, and a node starts ~0.15 s
        # sooner without scipy.linalg.
        from scipy.linalg import cho_factor, cho_solve

        if self._factor is None:
            gram = self.jac @ self.jac.T + self.damping**2 * np.eye(self.rows)
            self._factor = cho_factor(gram)
        return cho_solve(self._factor, y)

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows, cols = np.nonzero(self.jac)
        return rows, cols, self.jac[rows, cols]

    def jacobian(self) -> np.ndarray:
        return self.jac

    def robot_error(self) -> np.ndarray:
        return self.telemetry

    def error_norm(self) -> float:
        """‖σ̃‖; for an inequality task its largest violation (0 when none)."""
        if self.bound:
            return float(self.error.max()) if self.rows else 0.0
        return super().error_norm()


def robot_columns(robots: np.ndarray) -> np.ndarray:
    """Flattened columns (2i, 2i+1) of the given robots, shape (k, 2)."""
    return 2 * robots[:, None] + np.array([0, 1])
