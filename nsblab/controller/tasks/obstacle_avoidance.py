"""Task 1, obstacle avoidance: keep every robot's point P at least d from its nearest obstacle.

Local and per robot (paper §IV-A). For robot i the obstacle o_i is the nearest, by clearance, of

* the target centre c (a point: the paper's safety region is a disc of radius d around it),
* the axle centres C_j of the other robots present (points: the body sits around C, not P),
* the static obstacles of ``arena.obstacles`` (discs: clearance is measured to their rim ρ_o).

    σ_i = ‖p_i − o_i‖ − ρ_o   (m),   σ_{i,d} = d,   active only while σ_i < d.

Each active robot contributes one row u_iᵀ = (p_i − o_i)ᵀ/‖p_i − o_i‖ in its own two columns (the
obstacle is treated as fixed over the step). Rows of different robots never share a column, so
J Jᵀ = diag(‖u_i‖²) and everything is O(l). Below ``threshold`` the direction is undefined and
the row is zero (the damped inverse then gives no command). The nearest search is brute force
over all pairs for small teams and a k-d tree above ``BRUTE_FORCE_MAX`` robots (O(l log l)).

Activation. With ``distance`` (the paper's literal rule) a row is active whenever σ_i < d; the
task then drives σ_i to d exponentially from below and, while active, removes every lower-priority
motion along u_i, so robots can stay pinned just inside d (with the firmware's 8 mm/s speed steps
they stop there for good). With ``set_based`` (default; an inequality task σ_i ≥ d after Moe,
Antonelli et al. 2016) a robot inside d is released whenever the lower-priority tasks, composed
without it, already open its distance at least at the task's own rate:
u_iᵀ v_rest,i ≥ Λ (d − σ_i); otherwise the row is active as above.
"""

from __future__ import annotations

import numpy as np

from nsblab.config.tasks import ObstacleAvoidanceParams
from nsblab.controller.tasks.base import Formation, Task, TaskContext, TaskStep, robot_columns

BRUTE_FORCE_MAX = 200  # above this a k-d tree is faster than all pairs


def nearest_obstacles(
    formation: Formation, brute_force: bool | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each robot: its nearest obstacle's position (l, 2), rim radius (l,), clearance (l,)."""
    p = formation.points
    n = p.shape[0]
    best = np.empty((n, 2))
    best[:] = formation.target
    rim = np.zeros(n)
    clearance = np.sqrt(((p - formation.target) ** 2).sum(axis=1))
    if n >= 2:
        brute = n <= BRUTE_FORCE_MAX if brute_force is None else brute_force
        other, gap = (_nearest_robot_brute if brute else _nearest_robot_tree)(p, formation.centres)
        closer = gap < clearance
        best[closer] = formation.centres[other[closer]]
        clearance = np.where(closer, gap, clearance)
    for x, y, radius in formation.obstacles:
        gap = np.sqrt((p[:, 0] - x) ** 2 + (p[:, 1] - y) ** 2) - radius
        closer = gap < clearance
        best[closer] = (x, y)
        rim[closer] = radius
        clearance = np.where(closer, gap, clearance)
    return best, rim, clearance


def _nearest_robot_brute(p: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # All pairs as ‖p‖² + ‖c‖² − 2 p·c (one matrix product); the gap is then recomputed exactly.
    d2 = (p * p).sum(axis=1)[:, None] + (centres * centres).sum(axis=1)[None, :] - 2 * p @ centres.T
    np.fill_diagonal(d2, np.inf)
    other = np.argmin(d2, axis=1)
    diff = p - centres[other]
    return other, np.sqrt((diff * diff).sum(axis=1))


def _nearest_robot_tree(p: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Large teams only: scipy.spatial costs a node ~0.3 s at start.
    from scipy.spatial import cKDTree

    # The two nearest centres to P_i include at least one that is not robot i's own C_i.
    dist, idx = cKDTree(centres).query(p, k=2)
    own_first = idx[:, 0] == np.arange(p.shape[0])
    other = np.where(own_first, idx[:, 1], idx[:, 0])
    return other, np.where(own_first, dist[:, 1], dist[:, 0])


class ObstacleAvoidanceTask(Task):
    """σ_i = distance from P_i to its nearest obstacle, held at ≥ d (one row per active robot)."""

    type_name = "obstacle_avoidance"
    Params = ObstacleAvoidanceParams
    error_unit = "m"
    title = "obstacle avoidance"

    def __init__(
        self,
        gain: float,
        safety_distance_m: float,
        damping: float,
        threshold: float = 1e-6,
        activation: str = "set_based",
        brute_force: bool | None = None,
    ) -> None:
        super().__init__(gain, damping)
        if activation not in ("set_based", "distance"):
            raise ValueError(f"unknown obstacle activation {activation!r}")
        self.safety_distance = float(safety_distance_m)
        self.threshold = float(threshold)
        self.set_based = activation == "set_based"
        self.brute_force = brute_force  # None: choose by team size

    @classmethod
    def from_params(
        cls, params: ObstacleAvoidanceParams, context: TaskContext
    ) -> ObstacleAvoidanceTask:
        task = cls(
            params.gain,
            params.safety_distance_m,
            context.damping,
            context.singular_threshold,
            params.activation,
            context.brute_force,
        )
        return task._configured(params, context)

    def linearize(self, formation: Formation) -> ObstacleStep:
        obstacle, rim, clearance = nearest_obstacles(formation, self.brute_force)
        active = np.flatnonzero(clearance < self.safety_distance)
        diff = formation.points[active] - obstacle[active]
        dist = np.sqrt((diff * diff).sum(axis=1))
        u = diff / np.maximum(dist, self.threshold)[:, None]
        u[dist <= self.threshold] = 0.0
        error = self.safety_distance - (dist - rim[active])
        return ObstacleStep(
            formation.size, active, u, error, self.gain, self.damping, self.set_based
        )


class ObstacleStep(TaskStep):
    def __init__(
        self,
        size: int,
        robots: np.ndarray,
        u: np.ndarray,
        error: np.ndarray,
        gain: float,
        damping: float,
        set_based: bool = False,
    ) -> None:
        super().__init__(size, error, gain, damping)
        self.robots = robots  # indices of the active robots, one row each
        self.u = u  # (m, 2) unit directions away from the obstacles
        self.set_based = set_based
        self.gram = (u * u).sum(axis=1) + damping**2  # diagonal of J Jᵀ + λ² I

    @property
    def conditional(self) -> bool:
        return self.set_based and self.rows > 0

    def _subset(self, keep: np.ndarray) -> ObstacleStep:
        return ObstacleStep(
            self.size, self.robots[keep], self.u[keep], self.error[keep], self.gain, self.damping
        )

    def released(self) -> ObstacleStep:
        return self._subset(np.zeros(self.rows, dtype=bool))

    def refine(self, rest: np.ndarray) -> ObstacleStep:
        """Keep robot i's row unless u_iᵀ rest_i ≥ Λ (d − σ_i) (rest already opens the gap)."""
        opening = (self.u * rest[self.robots]).sum(axis=1)
        return self._subset(opening < self.gain * self.error)

    def apply(self, v: np.ndarray) -> np.ndarray:
        return (self.u * v[self.robots]).sum(axis=1)

    def apply_transpose(self, y: np.ndarray) -> np.ndarray:
        out = np.zeros((self.size, 2))
        out[self.robots] = self.u * y[:, None]
        return out

    def solve_gram(self, y: np.ndarray) -> np.ndarray:
        return y / self.gram

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = np.repeat(np.arange(self.rows), 2)
        return rows, robot_columns(self.robots).ravel(), self.u.ravel()

    def robot_error(self) -> np.ndarray:
        """Per robot the violation d − σ_i of the safety distance (m), 0 where inactive."""
        out = np.zeros(self.size)
        out[self.robots] = self.error
        return out

    def error_norm(self) -> float:
        """The largest violation max_i (d − σ_i) (m), 0 when no robot is too close."""
        return float(self.error.max()) if self.rows else 0.0
