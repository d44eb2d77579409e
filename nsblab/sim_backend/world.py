"""The simulated world: a team of unicycles, their encoders and IR sensors, and a moving target.

Each robot is a differential-drive unicycle whose pose is the wheel-axle centre C = (x, y) and
heading θ. Between two commands the wheel rim speeds (v_l, v_r) are constant, so the motion is an
exact circular arc:

    v = (v_l + v_r) / 2,   ω = (v_r − v_l) / (2 b),
    x⁺ = x + v/ω (sin(θ + ω dt) − sin θ),   y⁺ = y − v/ω (cos(θ + ω dt) − cos θ),   θ⁺ = θ + ω dt.

Commanded speeds are quantised to the firmware's speed unit and clamped to the robot's physical
limit ±``wheel_speed_physical_max_m_s`` (±127 units, ≈ 1 m/s), as the hardware does — not to the
controller's wheel limits, which are the driver's business: an unmanaged command drives here as
fast as a real robot would drive it.
The world is plain state with no clock of its own: callers advance it (``step``/``advance_to``),
which lets the offline simulation run faster than real time and the emulator run in real time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nsblab.config.schema import Lab, Pose, Robot
from nsblab.khepera import kinematics
from nsblab.khepera.units import MAX_SPEED_UNITS, speed_to_units, wrap_int32

# IR sensor directions (rad, robot frame), in the firmware's order: left 90°, left 45°,
# front-left 10°, front-right 10°, right 45°, right 90°, rear-right, rear-left.
IR_ANGLES = np.deg2rad([90.0, 45.0, 10.0, -10.0, -45.0, -90.0, -160.0, 160.0])
IR_CONE = math.radians(30.0)
IR_MAX = 1023
IR_BASELINE = 15.0


def ir_response(distance_m: np.ndarray) -> np.ndarray:
    """Mean IR reading at a distance (m) from the sensor: ~1000 at 1 cm, ~80 at 10 cm (1/d²)."""
    d0 = 0.0254
    k = 1000.0 * (0.01 + d0) ** 2
    return k / (np.maximum(distance_m, 0.0) + d0) ** 2


@dataclass
class Target:
    """The yellow disc: it stays put until started, then follows its waypoints at constant speed."""

    position: np.ndarray
    waypoints: list[np.ndarray]
    speed_m_s: float
    radius_m: float
    moving: bool = False
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))

    @property
    def arrived(self) -> bool:
        return not self.waypoints

    def step(self, dt: float) -> None:
        self.velocity = np.zeros(2)
        if not self.moving or dt <= 0:
            return
        travel = self.speed_m_s * dt
        start = self.position.copy()
        while travel > 0 and self.waypoints:
            offset = self.waypoints[0] - self.position
            gap = float(np.hypot(*offset))
            if gap <= travel:
                self.position = self.waypoints.pop(0).astype(float)
                travel -= gap
            else:
                self.position = self.position + offset / gap * travel
                travel = 0.0
        self.velocity = (self.position - start) / dt
        if not self.waypoints:
            self.moving = False


class World:
    """The true state of the emulated lab: robot poses, wheel speeds, encoders and the target."""

    def __init__(self, lab: Lab, poses: np.ndarray | None = None, seed: int | None = None) -> None:
        self.lab = lab
        self.robots: list[Robot] = list(lab.robots)
        self.ids = [r.id for r in self.robots]
        self.t = 0.0
        n = len(self.robots)
        self.poses = np.array(poses if poses is not None else start_poses(lab), dtype=float)
        if self.poses.shape != (n, 3):
            raise ValueError(f"poses must have shape ({n}, 3), got {self.poses.shape}")
        self.wheel_speeds = np.zeros((n, 2))  # applied rim speeds (m/s), left and right
        self.wheel_units = np.zeros((n, 2), dtype=int)
        self._encoder_pulses = np.zeros((n, 2))  # unwrapped, fractional
        self._encoder_offset = np.zeros((n, 2), dtype=np.int64)
        self._half_axle = np.array([r.half_axle_m for r in self.robots])
        self._delta_p = np.array([r.delta_p_m for r in self.robots])
        self._physical_max = np.array([r.wheel_speed_physical_max_m_s for r in self.robots])
        self._rng = np.random.default_rng(seed)
        mission = lab.mission
        self.target = Target(
            position=np.array([mission.target_start.x, mission.target_start.y], dtype=float),
            waypoints=[np.array([w.x, w.y], dtype=float) for w in mission.waypoints],
            speed_m_s=mission.target_speed_m_s,
            radius_m=lab.target.radius_m,
        )

    # --- indexing ---------------------------------------------------------------------------

    def index(self, robot_id: int) -> int:
        try:
            return self.ids.index(robot_id)
        except ValueError:
            raise KeyError(f"no robot with id {robot_id} in the world") from None

    # --- commands ---------------------------------------------------------------------------

    def set_wheel_units(self, i: int, left: int, right: int) -> None:
        """Apply a firmware speed command (pulses / 10 ms), clamped to the physical limit."""
        robot = self.robots[i]
        units = np.clip([left, right], -MAX_SPEED_UNITS, MAX_SPEED_UNITS)
        self.wheel_units[i] = units
        limit = self._physical_max[i]
        self.wheel_speeds[i] = np.clip(units * robot.speed_unit_m_s, -limit, limit)

    def set_wheel_rates(self, i: int, left_units: float, right_units: float) -> None:
        """Apply fractional speeds (pulses / 10 ms), as the firmware's position controller does.

        Clamped like ``set_wheel_units``; ``wheel_units`` records the nearest integers.
        """
        robot = self.robots[i]
        rates = np.clip([left_units, right_units], -MAX_SPEED_UNITS, MAX_SPEED_UNITS)
        self.wheel_units[i] = np.rint(rates).astype(int)
        limit = self._physical_max[i]
        self.wheel_speeds[i] = np.clip(rates * robot.speed_unit_m_s, -limit, limit)

    def set_wheel_speeds(self, i: int, left_m_s: float, right_m_s: float) -> None:
        """Apply rim speeds (m/s): quantised, then clamped to the physical limit (not the
        controller's: a speed beyond those is driven as a real robot would drive it)."""
        robot = self.robots[i]
        self.set_wheel_units(
            i,
            speed_to_units(left_m_s, robot, physical=True),
            speed_to_units(right_m_s, robot, physical=True),
        )

    def stop(self, i: int | None = None) -> None:
        targets = range(len(self.robots)) if i is None else [i]
        for j in targets:
            self.set_wheel_units(j, 0, 0)

    # --- time -------------------------------------------------------------------------------

    def step(self, dt: float) -> None:
        """Advance by dt seconds with the current wheel speeds held constant (exact arcs)."""
        if dt <= 0:
            return
        self.poses[:] = kinematics.advance_arcs(self.poses, self.wheel_speeds, self._half_axle, dt)
        per_pulse = np.array([r.encoder_m_per_pulse for r in self.robots])[:, None]
        self._encoder_pulses += self.wheel_speeds * dt / per_pulse
        self.target.step(dt)
        self.t += dt

    def advance_to(self, t: float) -> None:
        self.step(t - self.t)

    # --- what the robots and cameras would measure ------------------------------------------

    def control_points(self) -> np.ndarray:
        """Points P at Δ_P ahead of each axle centre, shape (l, 2)."""
        return kinematics.control_points(self.poses, self._delta_p)

    def control_point_speeds(self) -> np.ndarray:
        """‖v_P‖ of each robot from its applied wheel speeds (m/s), shape (l,)."""
        return kinematics.point_speed(self.wheel_speeds, self._half_axle / self._delta_p)

    def encoders(self, i: int) -> tuple[int, int]:
        """Position counters as the firmware reports them (signed 32-bit, wrapping)."""
        left, right = np.floor(self._encoder_pulses[i]).astype(np.int64) + self._encoder_offset[i]
        return wrap_int32(int(left)), wrap_int32(int(right))

    def encoder_positions(self, i: int) -> np.ndarray:
        """Unwrapped, fractional counter positions (pulses), left and right; ``encoders`` floors
        and wraps these."""
        return self._encoder_pulses[i] + self._encoder_offset[i]

    def set_encoders(self, i: int, left: int, right: int) -> None:
        self._encoder_offset[i] = np.array([left, right]) - np.floor(self._encoder_pulses[i])

    def proximity(self, i: int, noise_std: float = 0.0) -> list[int]:
        """Eight IR proximity readings (0..1023, larger is closer) from robots, walls and target."""
        robot = self.robots[i]
        x, y, theta = (float(v) for v in self.poses[i])
        circles = self._circles_around(i)
        readings = np.full(len(IR_ANGLES), IR_BASELINE)
        for k, angle in enumerate(IR_ANGLES):
            direction = theta + float(angle)
            ray = (math.cos(direction), math.sin(direction))
            sensor = (x + robot.body_radius_m * ray[0], y + robot.body_radius_m * ray[1])
            distance = self._nearest_along(sensor, ray, circles)
            if distance is not None:
                readings[k] += ir_response(np.array(distance))
        if noise_std > 0:
            readings += self._rng.normal(0.0, noise_std, readings.shape)
        return [int(v) for v in np.clip(np.rint(readings), 0, IR_MAX)]

    def _circles_around(self, i: int) -> list[tuple[float, float, float]]:
        """(x, y, radius) of every disc robot ``i`` can see: the others, the target, obstacles."""
        circles = [
            (float(self.poses[j, 0]), float(self.poses[j, 1]), self.robots[j].body_radius_m)
            for j in range(len(self.robots))
            if j != i
        ]
        target = self.target.position
        circles.append((float(target[0]), float(target[1]), self.target.radius_m))
        circles += [(o.x, o.y, o.radius_m) for o in self.lab.arena.obstacles]
        return circles

    def _nearest_along(
        self,
        sensor: tuple[float, float],
        ray: tuple[float, float],
        circles: list[tuple[float, float, float]],
    ) -> float | None:
        """Distance from a sensor to the nearest surface within its cone, or None.

        Plain floats, not numpy: eight rays by a handful of discs, a few hundred times a
        second, cost more in numpy's per-call overhead than in arithmetic.
        """
        best = math.inf
        for cx, cy, radius in circles:
            ox, oy = cx - sensor[0], cy - sensor[1]
            gap = math.hypot(ox, oy)
            if gap <= radius:
                return 0.0
            if math.acos(min(max((ox * ray[0] + oy * ray[1]) / gap, -1.0), 1.0)) <= IR_CONE:
                best = min(best, gap - radius)
        for wall_distance in self._wall_hits(sensor, ray):
            best = min(best, wall_distance)
        return best if best < 0.3 else None

    def _wall_hits(self, sensor: tuple[float, float], ray: tuple[float, float]) -> list[float]:
        width, height = self.lab.arena.width_m, self.lab.arena.height_m
        hits = []
        for axis, bound in ((0, 0.0), (0, width), (1, 0.0), (1, height)):
            if abs(ray[axis]) > 1e-9:
                s = (bound - sensor[axis]) / ray[axis]
                if s >= 0:
                    hits.append(s)  # ray is a unit vector, so s is the distance
        return hits

    # --- summaries for tests and metrics ----------------------------------------------------

    def min_robot_distance(self) -> float:
        """Smallest distance between two robots' axle centres (m); inf for one robot."""
        xy = self.poses[:, :2]
        if len(xy) < 2:
            return math.inf
        d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        return float(d.min())

    def min_target_distance(self) -> float:
        """Smallest distance from a robot's axle centre to the target centre (m)."""
        return float(np.hypot(*(self.poses[:, :2] - self.target.position).T).min())


wrap_angle = kinematics.wrap_angle  # one definition, beside the arcs that wrap θ


def start_poses(lab: Lab) -> np.ndarray:
    """The configured start poses; robots without one are spread on a row at the arena bottom."""
    poses = []
    for k, robot in enumerate(lab.robots):
        start = robot.start or Pose(x=0.2 + 0.15 * k, y=0.2, theta=math.pi / 2)
        poses.append([start.x, start.y, start.theta])
    return np.array(poses, dtype=float)


def random_start_poses(lab: Lab, seed: int, margin_m: float = 0.1) -> np.ndarray:
    """Random non-overlapping start poses inside the arena, clear of the target's disc."""
    rng = np.random.default_rng(seed)
    target = np.array([lab.mission.target_start.x, lab.mission.target_start.y])
    poses: list[list[float]] = []
    for robot in lab.robots:
        clearance = 2 * robot.body_radius_m + 0.01
        for _ in range(10_000):
            x = rng.uniform(margin_m, lab.arena.width_m - margin_m)
            y = rng.uniform(margin_m, lab.arena.height_m - margin_m)
            if np.hypot(x - target[0], y - target[1]) < lab.target.radius_m + robot.body_radius_m:
                continue
            if all(np.hypot(x - p[0], y - p[1]) >= clearance for p in poses):
                poses.append([x, y, rng.uniform(-np.pi, np.pi)])
                break
        else:
            raise ValueError(f"cannot place {len(lab.robots)} robots without overlap in the arena")
    return np.array(poses)


def overlapping_robots(lab: Lab, poses: np.ndarray) -> tuple[int, int] | None:
    """Ids of the first two robots whose bodies overlap at these poses, or None."""
    for a in range(len(poses)):
        for b in range(a + 1, len(poses)):
            reach = lab.robots[a].body_radius_m + lab.robots[b].body_radius_m
            if np.hypot(*(poses[a, :2] - poses[b, :2])) < reach:
                return lab.robots[a].id, lab.robots[b].id
    return None
