"""The NSB controller with saturation management: poses and target in, wheel speeds out.

One ``Controller.step`` (paper §II–IV):

1. control points P_i = C_i + Δ_P (cos θ_i, sin θ_i) of the robots present;
2. every task linearised at the formation, its velocity v_k = J_k^# (σ̇_d + Λ_k σ̃_k) (eq. (2));
3. composition into v̄_k, ``nested`` (eq. (4)) or ``augmented`` (``nsb``), the set-based
   obstacle rows settled first (``nsb.compose``);
4. saturation: ᾱ_k from the configured method in operational space (components v_P,x, v_P,y
   bounded by ±v_max, then β of eq. (11) for the box methods) or actuator space (the per-task
   wheel speeds of eq. (12) inside the per-wheel limits); ``sequential_norm`` bounds ‖v_P‖
   exactly, in actuator space together with the wheel box;
5. wheel rim speeds of the final v_P by eq. (12), quantised to the firmware's speed unit without
   leaving the wheel limits or, when saturation is managed in operational space (or with
   ``sequential_norm``), the v_max disc. Method ``none`` is rounded and clipped per wheel at
   the robot's physical limit (±127 units), as the firmware and motors do with an unmanaged
   command; on a live robot the driver then clamps it to the controller's wheel limits.

Everything per robot comes from arrays precomputed in ``__init__``, so the hot path touches no
configuration objects; its cost is linear in the team size (the obstacle search and the
polygon's angular sort are O(l log l)).

A mission of phases may give each phase its own task hierarchy: one task list is built per
distinct hierarchy, and ``step(..., phase=k)`` runs phase k's (``phase=None``: controller.tasks).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nsblab.config.schema import PROJECTIONS, Lab
from nsblab.controller import nsb
from nsblab.controller.saturation import (
    BOX_STRATEGIES,
    check_method,
    check_space,
    operational_beta,
    sequential_norm_scaling,
)
from nsblab.controller.tasks import Formation, Task, TaskStep, build_tasks
from nsblab.controller.unicycle import quantise_wheels
from nsblab.errors import UserError
from nsblab.khepera.kinematics import to_wheels
from nsblab.khepera.units import physical_limits_units, speed_limits_units

_TEAM_CACHE = 64  # per-robot parameter sets kept for the subsets of robots seen


@dataclass
class ControlOutput:
    """What one step commands and why (SI units; row i is robot ``robot_ids[i]``).

    wheel_speeds: (l, 2) rim speeds (left, right), m/s, multiples of the speed unit;
    p_velocity: (l, 2) the final v_P per robot before quantisation, m/s;
    task_velocities: (n_tasks, l, 2) v̄_k per robot, projected, before scaling, m/s;
    alpha: (n_tasks,) ᾱ_k (ones for ``none``); beta: eq. (11)'s β (1.0 when not used);
    errors: per task a scalar: ‖σ_d − σ‖ for circumference (m²), centroid and polygon (m),
    and for obstacle avoidance the largest violation max_i (d − σ_i) (m, 0 when clear);
    sigma_errors: per task the error vector: per robot (l,) for obstacle avoidance (violation,
    0 when inactive), circumference and polygon (the edge from that robot to its successor),
    (2,) for the centroid.
    """

    robot_ids: list[int]
    wheel_speeds: np.ndarray
    p_velocity: np.ndarray
    task_names: list[str]
    task_velocities: np.ndarray
    alpha: np.ndarray
    beta: float
    errors: dict[str, float]
    sigma_errors: dict[str, np.ndarray]


@dataclass(frozen=True)
class _Team:
    """Per-robot parameters of the robots present, in step order."""

    ids: list[int]
    id_array: np.ndarray  # the same ids as an array, for Formation.ids
    delta_p: np.ndarray  # Δ_P (m)
    ratio: np.ndarray  # b/Δ_P
    v_max: np.ndarray  # (m/s)
    wheel_lower: np.ndarray  # (2l,) rim-speed limits, left/right interleaved (m/s)
    wheel_upper: np.ndarray
    speed_bound: np.ndarray  # (2l,) v_max per component for the operational box
    unit: np.ndarray  # m/s per firmware speed unit
    lower_units: np.ndarray
    upper_units: np.ndarray


class Controller:
    """NSB controller of a lab's team; ``step`` maps measured poses to wheel commands.

    ``mission``: an object with ``phases``, each with ``tasks`` (a list of task entries, or
    None for controller.tasks); default ``lab.mission``. ``task_names`` is the union of the
    phases' task labels in order of first appearance; ``phase_task_names(k)`` is phase k's.
    """

    def __init__(
        self,
        lab: Lab,
        mission: Any = None,
        *,
        method: str | None = None,
        space: str | None = None,
        projection: str | None = None,
    ) -> None:
        cfg = lab.controller
        self.method = check_method(method if method is not None else cfg.saturation.method)
        self.space = check_space(space if space is not None else cfg.saturation.space)
        self.projection = projection if projection is not None else cfg.projection
        if self.projection not in PROJECTIONS:
            raise UserError(
                f"unknown projection {self.projection!r}; valid: {', '.join(PROJECTIONS)}"
            )
        if cfg.damping <= 0:
            raise UserError("controller.damping must be > 0 for the singularity-robust inverse")
        self.damping = cfg.damping
        self._build_hierarchies(lab, mission if mission is not None else lab.mission)
        self._obstacles = np.array(
            [[o.x, o.y, o.radius_m] for o in lab.arena.obstacles], dtype=float
        ).reshape(-1, 3)
        self._robots = {r.id: r for r in lab.robots}
        self._all_ids = tuple(r.id for r in lab.robots)
        self._teams: dict[tuple[int, ...], _Team] = {}
        # Bound ‖v_P‖ at quantisation wherever the method manages speeds in operational terms.
        self._bound_speed = self.method != "none" and (
            self.space == "operational" or self.method == "sequential_norm"
        )

    def _build_tasks(self, lab: Lab, specs: Sequence[Any] | None = None) -> list[Task]:
        arena = (lab.arena.width_m, lab.arena.height_m)
        robot_ids = [r.id for r in lab.robots]
        return build_tasks(lab.controller, arena=arena, specs=specs, robot_ids=robot_ids)

    # --- task hierarchies per phase ---------------------------------------------------------

    def _build_hierarchies(self, lab: Lab, mission: Any) -> None:
        """Hierarchy 0 is controller.tasks; each phase maps onto a distinct hierarchy."""
        self._hierarchies: list[list[Task]] = [self._build_tasks(lab)]
        keys: list[Any] = [None]
        self._phase_hierarchy: list[int] = []
        for phase in getattr(mission, "phases", None) or []:
            specs = getattr(phase, "tasks", None)
            key = None if specs is None else [s.model_dump() for s in specs]
            if key not in keys:
                keys.append(key)
                self._hierarchies.append(self._build_tasks(lab, specs))
            self._phase_hierarchy.append(keys.index(key))
        self.tasks = self._hierarchies[0]
        used = sorted(set(self._phase_hierarchy)) or [0]
        names = [t.name for k in used for t in self._hierarchies[k]]
        self.task_names = list(dict.fromkeys(names))

    @property
    def phase_count(self) -> int:
        """How many phases the mission has (0: no phases, one hierarchy)."""
        return len(self._phase_hierarchy)

    def tasks_of(self, phase: int | None) -> list[Task]:
        """Phase ``phase``'s tasks in priority order (None: controller.tasks)."""
        if phase is None:
            return self._hierarchies[0]
        if not 0 <= phase < len(self._phase_hierarchy):
            raise ValueError(f"no phase {phase}; the mission has {len(self._phase_hierarchy)}")
        return self._hierarchies[self._phase_hierarchy[phase]]

    def phase_task_names(self, phase: int | None) -> list[str]:
        """The task labels of one phase, in priority order (None: controller.tasks)."""
        return [t.name for t in self.tasks_of(phase)]

    # --- per-robot parameters ---------------------------------------------------------------

    def _team(self, robot_ids: Sequence[int] | None) -> _Team:
        key = self._all_ids if robot_ids is None else tuple(int(i) for i in robot_ids)
        team = self._teams.get(key)
        if team is None:
            if len(self._teams) >= _TEAM_CACHE:  # robots coming and going: keep it bounded
                self._teams.clear()
            team = self._teams[key] = self._make_team(key)
        return team

    def _make_team(self, ids: tuple[int, ...]) -> _Team:
        unknown = [i for i in ids if i not in self._robots]
        if unknown:
            raise ValueError(f"unknown robot ids {unknown}; the lab has {list(self._all_ids)}")
        if len(set(ids)) != len(ids):
            raise ValueError(f"robot ids repeated in {list(ids)}")
        robots = [self._robots[i] for i in ids]
        # Unmanaged, the command goes out as the sum asks, up to what the robot itself can do.
        limits = physical_limits_units if self.method == "none" else speed_limits_units
        units = np.array([limits(r) for r in robots], dtype=float).reshape(-1, 2)
        v_max = np.array([r.v_max_m_s for r in robots])
        return _Team(
            ids=list(ids),
            id_array=np.array(ids, dtype=int),
            delta_p=np.array([r.delta_p_m for r in robots]),
            ratio=np.array([r.half_axle_m / r.delta_p_m for r in robots]),
            v_max=v_max,
            wheel_lower=np.repeat([r.wheel_speed_min_m_s for r in robots], 2),
            wheel_upper=np.repeat([r.wheel_speed_max_m_s for r in robots], 2),
            speed_bound=np.repeat(v_max, 2),
            unit=np.array([r.speed_unit_m_s for r in robots]),
            lower_units=units[:, 0],
            upper_units=units[:, 1],
        )

    # --- the step ---------------------------------------------------------------------------

    def step(
        self,
        poses: np.ndarray,
        target: np.ndarray,
        target_velocity: np.ndarray | None = None,
        robot_ids: Sequence[int] | None = None,
        phase: int | None = None,
    ) -> ControlOutput:
        """One control period: poses (l, 3) of the axle centres (x, y, θ) in m and rad, target
        (2,) in m, its velocity (2,) in m/s (None: at rest), robot_ids of the rows (None: every
        robot of the lab in config order), the mission phase whose tasks run (None:
        controller.tasks)."""
        tasks = self.tasks_of(phase)
        team = self._team(robot_ids)
        formation, cos, sin = self._formation(team, poses, target, target_velocity)
        if not team.ids:
            return self._empty_output(tasks)
        steps = [task.linearize(formation) for task in tasks]
        v_bar = self._compose(steps)
        alpha, beta, v_final = self._saturate(v_bar, cos, sin, team)
        wheels = self._wheels(v_final, cos, sin, team)
        quantised = quantise_wheels(
            wheels,
            team.unit,
            team.lower_units,
            team.upper_units,
            team.ratio,
            team.v_max if self._bound_speed else None,
        )
        return ControlOutput(
            robot_ids=team.ids,
            wheel_speeds=quantised,
            p_velocity=v_final,
            task_names=[t.name for t in tasks],
            task_velocities=v_bar,
            alpha=alpha,
            beta=beta,
            errors={t.name: s.error_norm() for t, s in zip(tasks, steps, strict=True)},
            sigma_errors={t.name: s.robot_error() for t, s in zip(tasks, steps, strict=True)},
        )

    def task_errors(
        self,
        poses: np.ndarray,
        target: np.ndarray,
        target_velocity: np.ndarray | None = None,
        robot_ids: Sequence[int] | None = None,
        phase: int | None = None,
    ) -> dict[str, float]:
        """Per task of the phase the scalar error of ``step`` for this state, without composing
        a command (what telemetry reports for the measured state when the step ran on a
        predicted one)."""
        tasks = self.tasks_of(phase)
        team = self._team(robot_ids)
        formation, _, _ = self._formation(team, poses, target, target_velocity)
        if not team.ids:
            return {t.name: 0.0 for t in tasks}
        return {t.name: t.linearize(formation).error_norm() for t in tasks}

    def _formation(
        self,
        team: _Team,
        poses: np.ndarray,
        target: np.ndarray,
        target_velocity: np.ndarray | None,
    ) -> tuple[Formation, np.ndarray, np.ndarray]:
        """The checked state as the tasks see it, and cos θ, sin θ of the headings."""
        poses = np.asarray(poses, dtype=float)
        size = len(team.ids)
        if poses.shape != (size, 3):
            raise ValueError(
                f"poses must have shape ({size}, 3) for robots {team.ids}, got {poses.shape}"
            )
        target = np.asarray(target, dtype=float).reshape(2)
        velocity = (
            np.zeros(2)
            if target_velocity is None
            else np.asarray(target_velocity, dtype=float).reshape(2)
        )
        if not (
            np.isfinite(poses).all() and np.isfinite(target).all() and np.isfinite(velocity).all()
        ):
            raise ValueError("poses, target and target velocity must be finite")
        cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        centres = poses[:, :2]
        points = np.empty((size, 2))
        points[:, 0] = centres[:, 0] + team.delta_p * cos
        points[:, 1] = centres[:, 1] + team.delta_p * sin
        formation = Formation(
            points, centres, target, velocity, self._obstacles, team.id_array, poses[:, 2]
        )
        return formation, cos, sin

    def _compose(self, steps: list[TaskStep]) -> np.ndarray:
        """v̄_k for every task, (n_tasks, l, 2)."""
        if self.projection == "nested":
            return nsb.compose_nested(steps)
        return nsb.compose(steps, lambda s: nsb.augmented(s, self.damping))

    def _wheels(self, v_p: np.ndarray, cos: np.ndarray, sin: np.ndarray, team: _Team) -> np.ndarray:
        return to_wheels(v_p, cos, sin, team.ratio)

    def _saturate(
        self, v_bar: np.ndarray, cos: np.ndarray, sin: np.ndarray, team: _Team
    ) -> tuple[np.ndarray, float, np.ndarray]:
        """ᾱ, β and the final v_P (l, 2) for the configured method and space."""
        n_tasks, size = v_bar.shape[:2]
        if self.space == "operational":
            if self.method == "sequential_norm":
                alpha = sequential_norm_scaling(v_bar, team.v_max)
            else:
                q = v_bar.reshape(n_tasks, 2 * size)
                alpha = BOX_STRATEGIES[self.method](q, -team.speed_bound, team.speed_bound)
            v_final = (alpha @ v_bar.reshape(n_tasks, 2 * size)).reshape(size, 2)
            beta = 1.0
            if self.method in ("uniform", "worst_case", "sequential"):
                beta = operational_beta(v_final, team.v_max)
                v_final = beta * v_final
            return alpha, beta, v_final
        q = self._wheels(v_bar, cos, sin, team).reshape(n_tasks, 2 * size)
        if self.method == "sequential_norm":
            alpha = sequential_norm_scaling(
                v_bar, team.v_max, q, team.wheel_lower, team.wheel_upper
            )
        else:
            alpha = BOX_STRATEGIES[self.method](q, team.wheel_lower, team.wheel_upper)
        return alpha, 1.0, (alpha @ v_bar.reshape(n_tasks, 2 * size)).reshape(size, 2)

    def _empty_output(self, tasks: list[Task]) -> ControlOutput:
        n = len(tasks)
        names = [t.name for t in tasks]
        return ControlOutput(
            robot_ids=[],
            wheel_speeds=np.zeros((0, 2)),
            p_velocity=np.zeros((0, 2)),
            task_names=names,
            task_velocities=np.zeros((n, 0, 2)),
            alpha=np.ones(n),
            beta=1.0,
            errors={t.name: 0.0 for t in tasks},
            sigma_errors={t.name: np.zeros(2 if t.type_name == "centroid" else 0) for t in tasks},
        )
