"""The built-in tasks beyond the escort: Jacobians against finite differences, the structured
fast paths against the dense default path, local tasks, and the closed-form inverses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import TypeAdapter

from nsblab.config.tasks import TaskConfig
from nsblab.controller.pinv import damped_pinv
from nsblab.controller.tasks import BUILTIN_TASKS, Formation, TaskContext, build_tasks
from nsblab.controller.tasks.testing import check_fast_path, check_jacobian

ENTRY = TypeAdapter(TaskConfig)
CONTEXT = TaskContext(damping=1e-3, arena=(1.6, 1.5), robot_ids=tuple(range(1, 12)))
HEXAGON = [
    {"x": 0.8 + 0.2 * math.cos(k * math.pi / 3), "y": 0.75 + 0.2 * math.sin(k * math.pi / 3)}
    for k in range(6)
]


def task(entry: dict, size: int | None = None):
    params = ENTRY.validate_python(entry)
    context = CONTEXT if size is None else TaskContext(robot_ids=tuple(range(1, size + 1)))
    return BUILTIN_TASKS[params.type].from_params(params, context)


def formation(rng: np.random.Generator, size: int, spread: float = 0.5) -> Formation:
    points = np.array([0.8, 0.75]) + rng.uniform(-spread, spread, (size, 2))
    return Formation(
        points=points,
        centres=points - 0.02,
        target=np.array([0.8, 0.75]),
        target_velocity=np.array([0.01, -0.02]),
        obstacles=np.zeros((0, 3)),
        ids=np.arange(1, size + 1),
        headings=rng.uniform(-math.pi, math.pi, size),
    )


ENTRIES = {
    "go_to_point": {"type": "go_to_point", "goal": {"x": 1.0, "y": 1.2}},
    "go_to_point_target": {"type": "go_to_point", "goal": "target"},
    "boundary_arena": {"type": "boundary", "margin_m": 0.3},
    "boundary_circle_out": {
        "type": "boundary",
        "shape": "circle",
        "keep": "outside",
        "centre": {"x": 0.8, "y": 0.75},
        "radius_m": 0.2,
        "margin_m": 0.5,
    },
    "boundary_circle_in": {
        "type": "boundary",
        "shape": "circle",
        "centre": {"x": 0.8, "y": 0.75},
        "radius_m": 0.4,
        "margin_m": 0.5,
    },
    "boundary_hexagon_out": {
        "type": "boundary",
        "shape": "polygon",
        "keep": "outside",
        "vertices": HEXAGON,
        "margin_m": 0.6,
    },
    "formation_line": {"type": "formation", "shape": "line", "spacing_m": 0.2},
    "formation_wedge": {"type": "formation", "shape": "wedge", "rotation_rad": 0.7},
    "formation_circle_motion": {"type": "formation", "shape": "circle", "frame": "motion"},
    "rendezvous": {"type": "rendezvous"},
    "rendezvous_at": {"type": "rendezvous", "at": {"x": 0.5, "y": 0.5}},
    "rendezvous_target": {"type": "rendezvous", "at": "target"},
    "flocking": {"type": "flocking", "cohesion_radius_m": 0.1},
}
STRUCTURED = [k for k in ENTRIES if k.split("_")[0] in ("boundary", "formation", "rendezvous")]


@pytest.mark.parametrize("name", sorted(ENTRIES))
@pytest.mark.parametrize("size", [1, 2, 5, 11])
def test_jacobian_matches_finite_differences(name: str, size: int) -> None:
    t = task(ENTRIES[name], size)
    f = formation(np.random.default_rng(size), size)
    assert np.asarray(t.jacobian(f)).shape == (t.value(f).shape[0], 2 * size)
    check_jacobian(t, f)


@pytest.mark.parametrize("size", [2, 5, 11])
def test_formation_with_a_leader_holds_the_leader_fixed(size: int) -> None:
    t = task({"type": "formation", "shape": "wedge", "leader": 2}, size)
    f = formation(np.random.default_rng(size), size)
    leader_row = 1
    check_jacobian(t, f, fixed=[leader_row])
    assert not t.jacobian(f)[:, 2 * leader_row : 2 * leader_row + 2].any()


@pytest.mark.parametrize("name", STRUCTURED)
@pytest.mark.parametrize("size", [1, 3, 8])
def test_structured_matches_dense(name: str, size: int) -> None:
    t = task(ENTRIES[name], size)
    check_fast_path(t, formation(np.random.default_rng(10 + size), size))


@pytest.mark.parametrize(
    "entry",
    [
        {"type": "go_to_point", "robots": [2, 4], "goal": [{"x": 1, "y": 1}, {"x": 0, "y": 0}]},
        {"type": "formation", "robots": [1, 3, 5], "shape": "line"},
        {"type": "rendezvous", "robots": [2, 3, 6], "at": "target"},
        {"type": "flocking", "robots": [1, 6], "cohesion_radius_m": 0.05},
        {"type": "boundary", "robots": [3], "margin_m": 0.4},
    ],
)
def test_local_task_leaves_other_robots_alone(entry: dict) -> None:
    t = task(entry, 6)
    f = formation(np.random.default_rng(3), 6)
    v = t.linearize(f).velocity()
    others = [i for i in range(6) if i + 1 not in entry["robots"]]
    assert np.abs(v).max() > 1e-6
    np.testing.assert_array_equal(v[others], 0.0)


def test_a_local_task_with_a_member_missing_follows_the_present_ones() -> None:
    t = task(
        {"type": "go_to_point", "robots": [2, 5], "goal": [{"x": 1, "y": 1}, {"x": 0, "y": 0}]}
    )
    f = formation(np.random.default_rng(4), 4)  # robots 1…4: robot 5 is not seen
    np.testing.assert_allclose(t.desired(f), [1, 1])
    assert t.jacobian(f).shape == (2, 8)


@pytest.mark.parametrize("at", [None, {"x": 0.4, "y": 0.9}])
def test_rendezvous_pinv_closed_form(at) -> None:
    t = task({"type": "rendezvous", "robots": [1, 2, 4, 5], **({} if at is None else {"at": at})})
    f = formation(np.random.default_rng(5), 6)
    step = t.linearize(f)
    y = np.random.default_rng(6).normal(size=step.rows)
    dense = damped_pinv(step.jacobian(), 1e-3) @ y
    # the SVD's ~1e-16 singular values of the rank-deficient J leave ~1e-10 in its inverse
    np.testing.assert_allclose(step.apply_pinv(y).reshape(-1), dense, atol=1e-9)


def test_boundary_inside_outside_and_arena() -> None:
    inside = task({"type": "boundary", "margin_m": 0.1})
    ring = task(
        {
            "type": "boundary",
            "shape": "circle",
            "keep": "outside",
            "centre": {"x": 0.8, "y": 0.75},
            "radius_m": 0.2,
        }
    )
    hexagon_in = task({"type": "boundary", "shape": "polygon", "vertices": HEXAGON})
    f = Formation(
        points=np.array([[0.05, 0.75], [0.8, 0.85], [1.55, 1.45], [0.8, 1.4]]),
        centres=np.zeros((4, 2)),
        target=np.zeros(2),
        target_velocity=np.zeros(2),
        obstacles=np.zeros((0, 3)),
    )
    np.testing.assert_allclose(inside.value(f), [0.05, 0.65, 0.05, 0.1])
    np.testing.assert_allclose(ring.value(f)[:2], [0.55, -0.1])
    assert hexagon_in.value(f)[1] > 0 > hexagon_in.value(f)[0]
    # only the rows closer than the margin are active, each pushing its robot inwards
    step = inside.linearize(f)
    assert step.robots.tolist() == [0, 2]
    assert step.velocity()[0, 0] > 0 and step.velocity()[2].sum() < 0


def test_boundary_goes_first_unless_listed(paper_lab) -> None:
    entries = TypeAdapter(list[TaskConfig]).validate_python(
        [
            {"type": "centroid"},
            {"type": "boundary"},
            {"type": "boundary", "name": "pen", "priority": "listed", "margin_m": 0.0},
        ]
    )
    names = [t.name for t in build_tasks(paper_lab.controller, specs=entries)]
    assert names == ["boundary", "centroid", "pen"]


def test_flocking_aligns_with_the_mean_heading() -> None:
    t = task({"type": "flocking", "speed_m_s": 0.05, "cohesion_radius_m": 5.0})
    f = formation(np.random.default_rng(7), 5)
    f = Formation(
        f.points,
        f.centres,
        f.target,
        f.target_velocity,
        f.obstacles,
        f.ids,
        np.array([0.1, 0.2, 0.0, -0.1, 0.3]),
    )
    v = t.linearize(f).velocity()
    heading = math.atan2(*t.heading(f)[::-1])
    assert heading == pytest.approx(math.atan2(np.sin(f.headings).sum(), np.cos(f.headings).sum()))
    np.testing.assert_allclose(np.hypot(*v.T), 0.05 / (1 + 1e-6), rtol=1e-9)
