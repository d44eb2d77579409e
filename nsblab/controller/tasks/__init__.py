"""The escort tasks of the paper (§IV-A), one module each, and the factory from the config."""

from __future__ import annotations

from nsblab.config.schema import Controller as ControllerConfig
from nsblab.controller.tasks.base import Formation, Task, TaskStep
from nsblab.controller.tasks.centroid import CentroidTask
from nsblab.controller.tasks.circumference import CircumferenceTask
from nsblab.controller.tasks.obstacle_avoidance import ObstacleAvoidanceTask
from nsblab.controller.tasks.polygon import PolygonTask

__all__ = [
    "CentroidTask",
    "CircumferenceTask",
    "Formation",
    "ObstacleAvoidanceTask",
    "PolygonTask",
    "Task",
    "TaskStep",
    "build_tasks",
]


def build_tasks(config: ControllerConfig, brute_force: bool | None = None) -> list[Task]:
    """The configured tasks in priority order (highest first).

    ``brute_force`` forces the obstacle task's neighbour search (None: by team size).
    """
    lam, eps, radius = config.damping, config.singular_threshold, config.radius_m
    tasks: list[Task] = []
    for spec in config.tasks:
        if spec.type == "obstacle_avoidance":
            tasks.append(
                ObstacleAvoidanceTask(
                    spec.gain, spec.safety_distance_m, lam, eps, spec.activation, brute_force
                )
            )
        elif spec.type == "circumference":
            tasks.append(CircumferenceTask(spec.gain, radius, lam))
        elif spec.type == "centroid":
            tasks.append(CentroidTask(spec.gain, lam, spec.feed_forward))
        else:
            tasks.append(PolygonTask(spec.gain, radius, lam, eps))
    return tasks
