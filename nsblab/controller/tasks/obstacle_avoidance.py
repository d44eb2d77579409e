"""Task 1, obstacle avoidance: keep every robot's point P at least d from the obstacles.

Local and per robot (paper §IV-A, σ_o = ‖p − p_o‖, σ_{o,d} = d). For robot i the obstacles are

* the target centre c (a point: the paper's safety region is a disc of radius d around it),
* the axle centres C_j of the other robots present (points: the body sits around C, not P),
* the static obstacles of ``arena.obstacles`` (discs: clearance is measured to their rim ρ_o).

    σ_i = ‖p_i − o‖ − ρ_o   (m),   σ_{i,d} = d,   a row only while σ_i < d.

``obstacles: nearest`` (default, the paper's single punctual obstacle) gives robot i one row, for
its nearest obstacle by clearance; ``obstacles: all`` one row for every obstacle within d, so a
robot squeezed between two neighbours is held off both. A row is u_iᵀ = (p_i − o)ᵀ/‖p_i − o‖ in
robot i's own two columns (the obstacle is treated as fixed over the step), so Jᵀ J is
block-diagonal in 2×2 blocks and the damped inverse is O(l) (``ObstacleStep.apply_pinv``).
Below ``threshold`` the direction is undefined and the row is zero. The search is brute force
over all pairs for small teams and a k-d tree above ``BRUTE_FORCE_MAX`` robots (O(l log l)).

Activation. With ``distance`` (the paper's literal rule) a row is active whenever σ_i < d; the
task then drives σ_i to d exponentially from below and, while active, removes every lower-priority
motion along u_i, so robots can stay pinned just inside d (with the firmware's 8 mm/s speed steps
they stop there for good). With ``set_based`` (default; an inequality task σ_i ≥ d after Moe,
Antonelli et al. 2016) a row is released whenever the lower-priority tasks, composed with the
rows kept, already open its distance at least at the task's own rate: u_iᵀ v_rest,i ≥ Λ (d − σ_i)
(``nsb.compose`` settles this to a fixed point); otherwise it is active as above.
"""

from __future__ import annotations

import numpy as np

from nsblab.config.tasks import ObstacleAvoidanceParams
from nsblab.controller.tasks.base import Formation, Task, TaskContext, TaskStep, robot_columns

BRUTE_FORCE_MAX = 200  # above this a k-d tree is faster than all pairs


def obstacles_within(
    formation: Formation, distance: float, brute_force: bool | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every (robot, obstacle) pair with clearance below ``distance``, robot by robot.

    Returns the pairs' robot rows (m,), obstacle positions (m, 2), rim radii (m,) and
    clearances (m,) (m), sorted by robot; per robot the target first, then the other robots'
    centres by index, then the static obstacles in lab order."""
    p = formation.points
    n = p.shape[0]
    robots, where, rims, gaps = [], [], [], []

    def add(rows: np.ndarray, at: np.ndarray, rim: np.ndarray, gap: np.ndarray) -> None:
        robots.append(rows)
        where.append(at)
        rims.append(rim)
        gaps.append(gap)

    to_target = np.sqrt(((p - formation.target) ** 2).sum(axis=1))
    near = np.flatnonzero(to_target < distance)
    add(near, np.tile(formation.target, (near.size, 1)), np.zeros(near.size), to_target[near])
    if n >= 2:
        brute = n <= BRUTE_FORCE_MAX if brute_force is None else brute_force
        i, j = (_robot_pairs_brute if brute else _robot_pairs_tree)(p, formation.centres, distance)
        gap = np.sqrt(((p[i] - formation.centres[j]) ** 2).sum(axis=1))
        add(i, formation.centres[j], np.zeros(i.size), gap)
    for x, y, radius in formation.obstacles:
        gap = np.sqrt((p[:, 0] - x) ** 2 + (p[:, 1] - y) ** 2) - radius
        near = np.flatnonzero(gap < distance)
        add(near, np.tile((x, y), (near.size, 1)), np.full(near.size, radius), gap[near])
    rows = np.concatenate(robots).astype(int)
    order = np.argsort(rows, kind="stable")
    return (
        rows[order],
        np.concatenate(where).reshape(-1, 2)[order],
        np.concatenate(rims)[order],
        np.concatenate(gaps)[order],
    )


def _nearest_of_each(
    robots: np.ndarray, obstacle: np.ndarray, rim: np.ndarray, clearance: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Of each robot's pairs the one of smallest clearance (the first listed on a tie)."""
    order = np.lexsort((clearance, robots))  # stable: ties keep the listing order
    first = order[np.r_[True, robots[order][1:] != robots[order][:-1]]] if order.size else order
    return robots[first], obstacle[first], rim[first], clearance[first]


def _robot_pairs_brute(
    p: np.ndarray, centres: np.ndarray, distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """(i, j), i ≠ j, with ‖P_i − C_j‖ < distance, from all pairs (one matrix product)."""
    d2 = (p * p).sum(axis=1)[:, None] + (centres * centres).sum(axis=1)[None, :] - 2 * p @ centres.T
    np.fill_diagonal(d2, np.inf)
    # A margin on the squared form's rounding; the caller recomputes the gap exactly.
    i, j = np.nonzero(d2 < (distance + 1e-9) ** 2)
    exact = np.sqrt(((p[i] - centres[j]) ** 2).sum(axis=1)) < distance
    return i[exact], j[exact]


def _robot_pairs_tree(
    p: np.ndarray, centres: np.ndarray, distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """The same pairs from a k-d tree of the centres (O(l log l) for spread-out teams)."""
    # Large teams only: scipy.spatial costs a node ~0.3 s at start.
    from scipy.spatial import cKDTree

    hits = cKDTree(centres).query_ball_point(p, distance)
    i = np.repeat(np.arange(p.shape[0]), [len(h) for h in hits])
    j = np.array([k for h in hits for k in sorted(h)], dtype=int)
    keep = i != j
    i, j = i[keep], j[keep]
    exact = np.sqrt(((p[i] - centres[j]) ** 2).sum(axis=1)) < distance
    return i[exact], j[exact]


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
        obstacles: str = "nearest",
    ) -> None:
        super().__init__(gain, damping)
        if activation not in ("set_based", "distance"):
            raise ValueError(f"unknown obstacle activation {activation!r}")
        if obstacles not in ("nearest", "all"):
            raise ValueError(f"unknown obstacles rule {obstacles!r}")
        self.nearest_only = obstacles == "nearest"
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
            params.obstacles,
        )
        return task._configured(params, context)

    def linearize(self, formation: Formation) -> ObstacleStep:
        robots, obstacle, rim, clearance = obstacles_within(
            formation, self.safety_distance, self.brute_force
        )
        if self.nearest_only:
            robots, obstacle, rim, clearance = _nearest_of_each(robots, obstacle, rim, clearance)
        diff = formation.points[robots] - obstacle
        dist = np.sqrt((diff * diff).sum(axis=1))
        u = diff / np.maximum(dist, self.threshold)[:, None]
        u[dist <= self.threshold] = 0.0
        error = self.safety_distance - clearance
        return ObstacleStep(
            formation.size, robots, u, error, self.gain, self.damping, self.set_based
        )


class ObstacleStep(TaskStep):
    """Rows u_iᵀ in robot i's columns; a robot may have several (one per obstacle within d).

    Jᵀ J is block-diagonal with robot i's 2×2 block U_iᵀ U_i (U_i: its rows), so the damped
    inverse is taken per robot by the push-through identity
    J^# y = Jᵀ (J Jᵀ + λ² I)⁻¹ y = (Jᵀ J + λ² I)⁻¹ Jᵀ y: one 2×2 solve per robot, O(m + l)."""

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
        self.robots = np.asarray(robots, dtype=int)  # the robot of each row
        self.u = u  # (m, 2) unit directions away from the obstacles
        self.set_based = set_based

    @property
    def conditional(self) -> bool:
        return self.set_based and self.rows > 0

    def subset(self, keep: np.ndarray) -> ObstacleStep:
        return ObstacleStep(
            self.size, self.robots[keep], self.u[keep], self.error[keep], self.gain, self.damping
        )

    def needed(self, rest: np.ndarray) -> np.ndarray:
        """A row of robot i is needed unless u_iᵀ rest_i ≥ Λ (d − σ) (rest opens that gap)."""
        opening = (self.u * rest[self.robots]).sum(axis=1)
        return opening < self.gain * self.error

    def apply(self, v: np.ndarray) -> np.ndarray:
        return (self.u * v[self.robots]).sum(axis=1)

    def apply_transpose(self, y: np.ndarray) -> np.ndarray:
        out = np.zeros((self.size, 2))
        np.add.at(out, self.robots, self.u * y[:, None])
        return out

    def apply_pinv(self, y: np.ndarray) -> np.ndarray:
        """J^# y robot by robot: u y/(‖u‖² + λ²) for a robot with one row, and
        (U_iᵀ U_i + λ² I)⁻¹ U_iᵀ y_i (a 2×2 solve) for one with several; 0 for the others."""
        counts = np.bincount(self.robots, minlength=self.size)
        single = counts[self.robots] == 1
        out = np.zeros((self.size, 2))
        u = self.u[single]
        out[self.robots[single]] = (
            u * (y[single] / ((u * u).sum(axis=1) + self.damping**2))[:, None]
        )
        crowded = np.flatnonzero(counts > 1)
        if crowded.size:
            many = ~single
            blocks = np.zeros((self.size, 2, 2))
            np.add.at(blocks, self.robots[many], self.u[many, :, None] * self.u[many, None, :])
            rhs = np.zeros((self.size, 2))
            np.add.at(rhs, self.robots[many], self.u[many] * y[many, None])
            normal = blocks[crowded] + self.damping**2 * np.eye(2)
            out[crowded] = np.linalg.solve(normal, rhs[crowded][:, :, None])[..., 0]
        return out

    def solve_gram(self, y: np.ndarray) -> np.ndarray:
        """(J Jᵀ + λ² I)⁻¹ y: block-diagonal by robot (rows of one robot couple); dense, for
        tests — the controller goes through ``apply_pinv``."""
        same = self.robots[:, None] == self.robots[None, :]
        gram = np.where(same, self.u @ self.u.T, 0.0) + self.damping**2 * np.eye(self.rows)
        return np.linalg.solve(gram, y)

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = np.repeat(np.arange(self.rows), 2)
        return rows, robot_columns(self.robots).ravel(), self.u.ravel()

    def robot_error(self) -> np.ndarray:
        """Per robot its largest violation d − σ of the safety distance (m), 0 where inactive."""
        out = np.zeros(self.size)
        np.maximum.at(out, self.robots, self.error)
        return out

    def error_norm(self) -> float:
        """The largest violation max (d − σ) over the rows (m), 0 when no robot is too close."""
        return float(self.error.max()) if self.rows else 0.0
