"""Task entries of a lab file: the built-in types and user plug-ins named ``module:Class``.

An entry is ``{type: <built-in name or module:Class>, name?: str, gain?: float, robots?: [ids],
...its own parameters}``. The built-in types have their parameter models here (config may not
import the controller); a plug-in's class declares ``Params``, a subclass of ``TaskParams``, and
is imported from its string: ``package.module:Class`` with importlib, ``path/file.py:Class``
from a file relative to the lab file's folder (``info.context["base_dir"]``), rewritten to an
absolute path because the nodes read a copy of the lab file in the run folder.

Validation runs in three steps so every error names the field the user wrote: ``type`` alone
(``controller.tasks[i].type``), then the entry against its model (``controller.tasks[i].gain``).
A lab file that names a plug-in runs that code: only load lab files you trust.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializeAsAny,
    ValidationInfo,
    WrapValidator,
    field_validator,
    model_validator,
)

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]


class TaskParams(BaseModel):
    """What every task entry may say; a task's ``Params`` subclasses it with its own fields."""

    model_config = ConfigDict(extra="forbid", frozen=False, validate_assignment=True)

    type: str
    name: str | None = Field(default=None, min_length=1, max_length=64)  # label in telemetry
    gain: PositiveFloat = 1.0
    robots: list[Annotated[int, Field(ge=0)]] | None = None  # a local task (eq. 7–8); None: all

    @property
    def label(self) -> str:
        """The task's name in telemetry and traces: ``name``, else the type."""
        return self.name or self.type

    @field_validator("robots")
    @classmethod
    def _robots_distinct(cls, robots: list[int] | None) -> list[int] | None:
        if robots is not None:
            if not robots:
                raise ValueError("must name at least one robot (omit it for all)")
            if len(set(robots)) != len(robots):
                raise ValueError(f"robot ids repeated in {robots}")
        return robots


class XY(BaseModel):
    model_config = ConfigDict(extra="forbid")
    x: float
    y: float


# --- the paper's escort tasks ------------------------------------------------------------------


class ObstacleAvoidanceParams(TaskParams):
    type: Literal["obstacle_avoidance"] = "obstacle_avoidance"
    gain: PositiveFloat = 1.0
    safety_distance_m: PositiveFloat = 0.20
    # distance: a robot's row is active whenever σ < d (the paper's literal rule, which can pin σ
    # just below d); set_based: and only while the lower-priority tasks alone would not open the
    # distance at the task's own rate Λ(d − σ) (inequality task, after Moe et al. 2016).
    activation: Literal["set_based", "distance"] = "set_based"
    # nearest: one row per robot, for its nearest obstacle (the paper's punctual obstacle);
    # all: one row for every obstacle within d (a crowd closing on one point stays apart).
    obstacles: Literal["nearest", "all"] = "nearest"


class CircumferenceParams(TaskParams):
    type: Literal["circumference"] = "circumference"
    gain: PositiveFloat = 0.5


class CentroidParams(TaskParams):
    type: Literal["centroid"] = "centroid"
    gain: PositiveFloat = 2.0
    feed_forward: bool = True


class PolygonParams(TaskParams):
    type: Literal["polygon"] = "polygon"
    gain: PositiveFloat = 3.0


# --- more tasks --------------------------------------------------------------------------------


class GoToPointParams(TaskParams):
    """``goal``: one point for every member, one point per member (``robots`` order), or the
    target (its velocity is fed forward)."""

    type: Literal["go_to_point"] = "go_to_point"
    goal: XY | list[XY] | Literal["target"] = "target"

    @model_validator(mode="after")
    def _one_goal_per_member(self) -> GoToPointParams:
        several = isinstance(self.goal, list) and len(self.goal) != 1
        if several and (self.robots is None or len(self.robots) != len(self.goal)):
            raise ValueError("goal: one point, or one per robot of robots (in that order)")
        return self


class BoundaryParams(TaskParams):
    """A region the control points keep inside or outside of: the arena, a circle, a polygon."""

    type: Literal["boundary"] = "boundary"
    shape: Literal["arena", "circle", "polygon"] = "arena"
    keep: Literal["inside", "outside"] = "inside"
    centre: XY | None = None
    radius_m: PositiveFloat | None = None
    vertices: list[XY] = []
    margin_m: NonNegativeFloat = 0.05
    activation: Literal["set_based", "distance"] = "set_based"
    priority: Literal["highest", "listed"] = "highest"

    @model_validator(mode="after")
    def _shape_has_its_geometry(self) -> BoundaryParams:
        if self.shape == "circle" and (self.centre is None or self.radius_m is None):
            raise ValueError("shape circle needs centre and radius_m")
        if self.shape == "polygon" and len(self.vertices) < 3:
            raise ValueError("shape polygon needs at least 3 vertices")
        return self


class FormationParams(TaskParams):
    """A rigid formation: offsets s_j (m) in ``robots`` order, or a shape with ``spacing_m``."""

    type: Literal["formation"] = "formation"
    offsets: list[XY] | None = None
    shape: Literal["line", "wedge", "circle"] | None = None
    spacing_m: PositiveFloat = 0.2
    leader: Annotated[int, Field(ge=0)] | None = None
    rotation_rad: float = 0.0
    frame: Literal["fixed", "motion"] = "fixed"

    @model_validator(mode="after")
    def _offsets_or_shape(self) -> FormationParams:
        if (self.offsets is None) == (self.shape is None):
            raise ValueError("give offsets or shape (one of them)")
        if self.offsets is not None and (
            self.robots is None or len(self.robots) != len(self.offsets)
        ):
            raise ValueError("offsets: one per robot of robots (in that order)")
        if self.leader is not None and self.robots is not None and self.leader not in self.robots:
            raise ValueError(f"leader: robot {self.leader} is not in robots {self.robots}")
        return self


class RendezvousParams(TaskParams):
    """Meet at the members' mean; ``at`` also drives the mean to a point or the target."""

    type: Literal["rendezvous"] = "rendezvous"
    at: XY | Literal["target"] | None = None


class FlockingParams(TaskParams):
    """Cohesion beyond ``cohesion_radius_m`` of the mean, alignment at ``speed_m_s``."""

    type: Literal["flocking"] = "flocking"
    speed_m_s: NonNegativeFloat = 0.05
    cohesion_radius_m: PositiveFloat = 0.25


BUILTIN_PARAMS: dict[str, type[TaskParams]] = {
    m.model_fields["type"].default: m
    for m in (
        ObstacleAvoidanceParams,
        CircumferenceParams,
        CentroidParams,
        PolygonParams,
        GoToPointParams,
        BoundaryParams,
        FormationParams,
        RendezvousParams,
        FlockingParams,
    )
}


# --- plug-ins ----------------------------------------------------------------------------------


def _known() -> str:
    return ", ".join(sorted(BUILTIN_PARAMS)) + " or module:Class"


def _module_from_file(spec: str, path: Path) -> Any:
    """The module of a task file, executed once per file (keyed by its absolute path).

    While it executes, its folder is first on ``sys.path``, so the file's own top-level
    imports find a module beside it (``import geometry``); the folder is taken off again after,
    so it does not shadow anything imported later. Imports inside functions run later, without
    it: import at the top of the file."""
    key = "nsblab_user_task_" + hashlib.sha1(str(path).encode()).hexdigest()[:12]
    module = sys.modules.get(key)
    if module is not None:
        return module
    file_spec = importlib.util.spec_from_file_location(key, path)
    if file_spec is None or file_spec.loader is None:
        raise ValueError(f"{spec!r}: cannot load {path}")
    module = importlib.util.module_from_spec(file_spec)
    sys.modules[key] = module
    folder = str(path.parent)
    sys.path.insert(0, folder)
    try:
        file_spec.loader.exec_module(module)
    except Exception as exc:
        del sys.modules[key]
        raise ValueError(f"cannot load {path}: {type(exc).__name__}: {exc}") from exc
    finally:
        with contextlib.suppress(ValueError):
            sys.path.remove(folder)
    return module


def plugin_path(spec: str, base_dir: Path | None = None) -> Path | None:
    """The absolute file of a ``path/file.py:Class`` spec (None for ``package.module:Class``)."""
    module_name = spec.partition(":")[0]
    if not module_name.endswith(".py"):
        return None
    path = Path(module_name)
    return (path if path.is_absolute() else (base_dir or Path.cwd()) / path).resolve()


def load_task_class(spec: str, base_dir: Path | None = None) -> type:
    """The class of ``package.module:Class`` or ``path/to/file.py:Class`` (from ``base_dir``)."""
    module_name, _, class_name = spec.partition(":")
    if not module_name or not class_name.isidentifier():
        raise ValueError(f"unknown task type {spec!r}; expected one of {_known()}")
    path = plugin_path(spec, base_dir)
    if path is not None:
        if not path.is_file():
            raise ValueError(f"no such task file {path} (for class {class_name})")
        module = _module_from_file(spec, path)
    else:
        try:
            module = importlib.import_module(module_name)
        except Exception as exc:
            raise ValueError(f"{spec!r}: cannot import {module_name}: {exc}") from exc
    where = str(path) if path is not None else module_name
    cls = getattr(module, class_name, None)
    if cls is None:
        raise ValueError(f"{where} has no {class_name}")
    params = getattr(cls, "Params", None)
    if not (isinstance(params, type) and issubclass(params, TaskParams)):
        raise ValueError(
            f"{where}:{class_name}: not a task class (it needs Params, a TaskParams subclass)"
        )
    return cls


def params_model(type_name: str, base_dir: Path | None = None) -> type[TaskParams]:
    """The parameter model of a task type (built-in or plug-in)."""
    if type_name in BUILTIN_PARAMS:
        return BUILTIN_PARAMS[type_name]
    if ":" not in type_name:
        raise ValueError(f"unknown task type {type_name!r}; expected one of {_known()}")
    return load_task_class(type_name, base_dir).Params


class _TypeOnly(BaseModel):
    """Validates ``type`` alone first, so a bad type is reported at ``tasks[i].type``."""

    model_config = ConfigDict(extra="ignore")
    type: str

    @field_validator("type")
    @classmethod
    def _known_type(cls, name: str, info: ValidationInfo) -> str:
        params_model(name, (info.context or {}).get("base_dir"))
        return name


def _resolve(value: Any, handler: Any, info: ValidationInfo) -> TaskParams:
    if isinstance(value, TaskParams):
        return value
    if not isinstance(value, dict):
        return handler(value)  # the base model's "must be a mapping" error
    base_dir = (info.context or {}).get("base_dir")
    name = _TypeOnly.model_validate(value, context=info.context).type
    if name in BUILTIN_PARAMS:
        return BUILTIN_PARAMS[name].model_validate(value, context=info.context)
    cls = load_task_class(name, base_dir)
    path = plugin_path(name, base_dir)
    if path is not None:
        value = {**value, "type": f"{path}:{name.partition(':')[2]}"}
    params = cls.Params.model_validate(value, context=info.context)
    if params.name is None:
        params.name = getattr(cls, "type_name", "") or name.partition(":")[2]
    return params


TaskConfig = Annotated[SerializeAsAny[TaskParams], WrapValidator(_resolve)]
