"""NSB tasks: the escort tasks of the paper (§IV-A), more built-ins, and plug-ins by name.

``BUILTIN_TASKS`` maps a lab file's ``type:`` to its class; any other type is a plug-in,
``module:Class`` or ``path/file.py:Class`` (see docs/tasks.md). ``build_tasks`` turns validated
entries into configured tasks in priority order.
"""

from __future__ import annotations

from collections.abc import Sequence

from nsblab.config.schema import Controller as ControllerConfig
from nsblab.config.tasks import TaskParams, load_task_class
from nsblab.controller.tasks.base import Formation, MatrixStep, Task, TaskContext, TaskStep
from nsblab.controller.tasks.boundary import BoundaryTask
from nsblab.controller.tasks.centroid import CentroidTask
from nsblab.controller.tasks.circumference import CircumferenceTask
from nsblab.controller.tasks.flocking import FlockingTask
from nsblab.controller.tasks.formation import FormationTask
from nsblab.controller.tasks.go_to_point import GoToPointTask
from nsblab.controller.tasks.obstacle_avoidance import ObstacleAvoidanceTask
from nsblab.controller.tasks.polygon import PolygonTask
from nsblab.controller.tasks.rendezvous import RendezvousTask

__all__ = [
    "BUILTIN_TASKS",
    "BoundaryTask",
    "CentroidTask",
    "CircumferenceTask",
    "FlockingTask",
    "Formation",
    "FormationTask",
    "GoToPointTask",
    "MatrixStep",
    "ObstacleAvoidanceTask",
    "PolygonTask",
    "RendezvousTask",
    "Task",
    "TaskContext",
    "TaskStep",
    "build_tasks",
    "task_class",
]

BUILTIN_TASKS: dict[str, type[Task]] = {
    cls.type_name: cls
    for cls in (
        ObstacleAvoidanceTask,
        CircumferenceTask,
        CentroidTask,
        PolygonTask,
        GoToPointTask,
        BoundaryTask,
        FormationTask,
        RendezvousTask,
        FlockingTask,
    )
}


def task_class(type_name: str) -> type[Task]:
    """The class of a task type: a built-in, or a plug-in loaded from ``module:Class``."""
    cls = BUILTIN_TASKS.get(type_name) or load_task_class(type_name)
    if not (isinstance(cls, type) and issubclass(cls, Task)):
        raise TypeError(f"{type_name}: not a subclass of nsblab.controller.tasks.Task")
    return cls


def build_tasks(
    config: ControllerConfig,
    brute_force: bool | None = None,
    arena: tuple[float, float] = (1.6, 1.5),
    specs: Sequence[TaskParams] | None = None,
    robot_ids: Sequence[int] = (),
) -> list[Task]:
    """The tasks of ``specs`` (default: ``config.tasks``) in priority order, highest first;
    entries with ``priority: highest`` (the boundary's default) go first, in stable order.

    ``brute_force`` forces the obstacle task's neighbour search (None: by team size).
    """
    context = TaskContext(
        damping=config.damping,
        singular_threshold=config.singular_threshold,
        radius_m=config.radius_m,
        arena=arena,
        robot_ids=tuple(robot_ids),
        brute_force=brute_force,
    )
    entries = list(config.tasks if specs is None else specs)
    first = [s for s in entries if getattr(s, "priority", "listed") == "highest"]
    ordered = first + [s for s in entries if getattr(s, "priority", "listed") != "highest"]
    return [task_class(s.type).from_params(s, context) for s in ordered]
