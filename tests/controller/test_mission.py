"""The escort mission state machine and its entrapment criterion, on hand-made formations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsblab.config import load_config
from nsblab.controller.mission import MachineState, Mission, entrapment, polygon_edges
from nsblab.khepera.kinematics import control_points

TARGET = np.array([0.80, 1.10])
DELTA = 0.0265


def ring_poses(
    centre: np.ndarray, radius: float, n: int = 6, *, on: str = "P", phase: float = 0.3
) -> np.ndarray:
    """Axle-centre poses whose control point P (or axle centre C) lies on a regular n-gon of the
    circle; headings are tangent for P, radial outward for C (so P is then off by Δ_P)."""
    phi = phase + 2 * np.pi * np.arange(n) / n
    ring = centre + radius * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    if on == "C":
        return np.column_stack([ring, phi])
    theta = phi + np.pi / 2
    c = ring - DELTA * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    return np.column_stack([c, theta])


def lab_with(**mission):
    """The paper lab; legacy start rules replace its phases by the escort they compile to."""
    if {"start_moving", "start_after_s"} & set(mission):
        mission = {"phases": None, **mission}
    return load_config("paper", overrides={"mission": mission} if mission else None)


def test_a_regular_hexagon_of_control_points_is_entrapped():
    poses = ring_poses(TARGET, 0.30)
    p = control_points(poses, np.full(6, DELTA))
    result = entrapment(p, TARGET, 0.30, 0.01)
    assert result.ok
    assert result.worst < 1e-12
    np.testing.assert_allclose(polygon_edges(p, TARGET), 0.30, atol=1e-12)  # 2 r sin(π/6) = r


@pytest.mark.parametrize(("shift", "ok"), [(0.005, True), (0.015, False)])
def test_one_robot_off_the_circle_by_more_than_the_tolerance_breaks_entrapment(shift, ok):
    p = control_points(ring_poses(TARGET, 0.30), np.full(6, DELTA))
    outward = (p[2] - TARGET) / np.linalg.norm(p[2] - TARGET)
    p[2] += shift * outward
    result = entrapment(p, TARGET, 0.30, 0.01)
    assert result.ok is ok
    assert result.radial_errors[2] == pytest.approx(shift)


def test_centroid_and_edges_count_even_when_every_robot_is_on_the_circle():
    # All six bunched on one side: each on the circle, but centroid and edges are wrong.
    phi = np.linspace(0, 1.0, 6)
    p = TARGET + 0.30 * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    result = entrapment(p, TARGET, 0.30, 0.01)
    assert result.radial_errors.max() < 1e-12
    assert result.centroid_error > 0.1
    assert not result.ok


def test_the_criterion_is_judged_on_P_not_on_the_axle_centre():
    mission = Mission(lab_with())
    mission.start()
    # Axle centres on the circle with radial headings: every P is Δ_P outside it.
    mission.update(0.0, ring_poses(TARGET, 0.30, on="C"), TARGET)
    assert not mission.entrapped
    assert mission.last.radial_errors == pytest.approx(np.full(6, DELTA))
    mission.update(0.07, ring_poses(TARGET, 0.30, on="P"), TARGET)
    assert mission.entrapped


def test_waiting_until_started_then_entrapping_escorting_done():
    mission = Mission(lab_with())
    assert mission.state == MachineState.WAITING and not mission.drive
    assert mission.update(0.0, ring_poses(TARGET, 0.30), TARGET) == MachineState.WAITING
    mission.start()
    assert mission.update(0.0, ring_poses(TARGET, 0.45), TARGET) == MachineState.ENTRAPPING
    assert mission.drive and not mission.target_should_move
    assert mission.update(1.0, ring_poses(TARGET, 0.30), TARGET) == MachineState.ESCORTING
    assert mission.entrapped_at == 1.0 and mission.target_started_at == 1.0
    assert mission.target_should_move
    goal = np.array([0.76, 0.70])
    # The target arrives while the team lags behind: arrival is recorded, done waits.
    assert mission.update(21.0, ring_poses(TARGET, 0.30), goal) == MachineState.ESCORTING
    assert mission.target_arrived_at == 21.0 and mission.done_at is None
    assert not mission.target_should_move
    assert mission.update(23.0, ring_poses(goal, 0.30), goal) == MachineState.DONE
    assert mission.done_at == 23.0
    assert mission.drive  # the team keeps holding the formation


def test_start_rule_immediately_and_after():
    now = Mission(lab_with(start_moving="immediately"))
    now.start()
    assert now.update(0.0, ring_poses(TARGET, 0.5), TARGET) == MachineState.ESCORTING
    later = Mission(lab_with(start_moving="after", start_after_s=1.0))
    later.start()
    assert later.update(2.0, ring_poses(TARGET, 0.5), TARGET) == MachineState.ENTRAPPING
    assert later.update(2.9, ring_poses(TARGET, 0.5), TARGET) == MachineState.ENTRAPPING
    assert later.update(3.0, ring_poses(TARGET, 0.5), TARGET) == MachineState.ESCORTING


def test_pause_freezes_and_resume_continues():
    mission = Mission(lab_with())
    mission.start()
    mission.update(0.0, ring_poses(TARGET, 0.5), TARGET)
    mission.pause()
    assert not mission.drive
    assert mission.update(1.0, ring_poses(TARGET, 0.30), TARGET) == MachineState.ENTRAPPING
    assert mission.entrapped_at == 1.0  # still measured while paused
    assert not mission.target_should_move
    mission.resume()
    assert mission.update(1.07, ring_poses(TARGET, 0.30), TARGET) == MachineState.ESCORTING


def test_stop_holds_the_robots_and_start_begins_anew():
    mission = Mission(lab_with())
    mission.start()
    mission.update(0.0, ring_poses(TARGET, 0.30), TARGET)
    mission.stop()
    assert mission.state == MachineState.STOPPED and not mission.drive
    assert not mission.target_should_move
    assert mission.update(1.0, ring_poses(TARGET, 0.30), TARGET) == MachineState.STOPPED
    mission.start()
    assert mission.entrapped_at is None
    assert mission.update(2.0, ring_poses(TARGET, 0.30), TARGET) == MachineState.ESCORTING
    assert mission.started_at == 2.0


def test_a_move_request_after_done_starts_a_new_leg():
    goal = np.array([0.76, 0.70])
    mission = Mission(lab_with())
    mission.start()
    mission.update(0.0, ring_poses(TARGET, 0.30), TARGET)
    assert mission.update(20.0, ring_poses(goal, 0.30), goal) == MachineState.DONE
    with pytest.raises(ValueError, match="waypoint"):
        mission.request_move([])
    mission.request_move([(0.5, 0.5)])
    assert mission.state == MachineState.ENTRAPPING and mission.done_at is None
    assert mission.update(20.07, ring_poses(goal, 0.30), goal) == MachineState.ESCORTING
    assert (
        mission.update(30.0, ring_poses(np.array([0.5, 0.5]), 0.30), np.array([0.5, 0.5]))
        == MachineState.DONE
    )
    assert mission.target_arrived_at == 30.0


def test_a_route_back_to_the_start_is_not_arrived_at_the_start():
    mission = Mission(lab_with(waypoints=[{"x": 0.8, "y": 0.7}, {"x": 0.8, "y": 1.1}]))
    mission.start()
    assert mission.update(0.0, ring_poses(TARGET, 0.30), TARGET) == MachineState.ESCORTING
    assert not mission.arrived
    mission.update(10.0, ring_poses(TARGET, 0.5), np.array([0.8, 0.7]))
    assert not mission.arrived
    assert mission.update(20.0, ring_poses(TARGET, 0.30), TARGET) == MachineState.DONE


def test_a_team_that_lost_a_robot_is_judged_on_the_robots_left():
    mission = Mission(lab_with())
    mission.start()
    five = ring_poses(TARGET, 0.30, n=5)
    mission.update(0.0, five, TARGET, robot_ids=[1, 2, 3, 5, 6])
    assert mission.entrapped
    edge = 2 * 0.30 * math.sin(math.pi / 5)
    assert mission.last.edge_errors.max() < 1e-12
    assert polygon_edges(control_points(five, np.full(5, DELTA)), TARGET) == pytest.approx(
        np.full(5, edge)
    )
