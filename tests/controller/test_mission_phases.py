"""Missions as data: phases, their end conditions, snapshots and operator commands."""

from __future__ import annotations

import numpy as np
import pytest

from nsblab.config import ConfigError, load_config
from nsblab.config.schema import Mission as MissionSpec
from nsblab.controller.mission import Mission

TARGET = np.array([0.80, 1.10])
POSES = np.column_stack([np.linspace(0.3, 1.3, 6), np.full(6, 0.4), np.zeros(6)])  # not entrapped


def lab_with(mission: dict):
    """The paper lab with this mission (on_move cleared: the escort's names another phase)."""
    return load_config("paper", overrides={"mission": {"phases": None, "on_move": None, **mission}})


def mission_of(*phases: dict, **fields) -> Mission:
    return Mission(lab_with({"phases": list(phases), **fields}))


def test_legacy_mission_compiles_to_the_paper_phases() -> None:
    legacy = MissionSpec().phase_list()
    built_in = load_config("paper").mission.phase_list()
    assert [p.model_dump(mode="json") for p in legacy] == [
        p.model_dump(mode="json") for p in built_in
    ]
    after = MissionSpec(start_moving="after", start_after_s=2.5).phase_list()[0].until
    assert after.to_data() == {"timeout_s": 2.5}
    assert MissionSpec(start_moving="immediately").phase_list()[0].until.kind == "always"


def test_conditions_for_s_any_all_timeout_operator() -> None:
    mission = mission_of(
        {"name": "a", "until": {"all": [{"timeout_s": 1.0}, {"errors_below": {"polygon": 0.1}}]}},
        {"name": "b", "until": {"errors_below": {"centroid": 0.05}, "for_s": 0.5}},
        {"name": "c", "until": {"any": ["operator", {"timeout_s": 5.0}]}, "then": "a"},
        {"name": "d", "until": "never"},
    )
    mission.start()
    low = {"polygon": 0.01, "centroid": 0.01}
    assert mission.update(0.0, POSES, TARGET, errors=low) == "a"  # clock starts now
    assert mission.update(0.9, POSES, TARGET, errors=low) == "a"
    assert mission.update(1.0, POSES, TARGET, errors={"polygon": 0.2}) == "a"  # all: both
    assert mission.update(1.1, POSES, TARGET, errors=low) == "b"  # errors of a stale phase…
    assert mission.update(1.2, POSES, TARGET, errors=low) == "b"  # …are not b's: held from 1.2
    assert mission.update(1.5, POSES, TARGET, errors={"centroid": 0.2}) == "b"  # broken: anew
    assert mission.update(1.6, POSES, TARGET, errors=low) == "b"
    assert mission.update(2.0, POSES, TARGET, errors=low) == "b"
    assert mission.update(2.1, POSES, TARGET, errors=low) == "c"  # held 0.5 s since 1.6
    assert mission.next_phase() == ""
    assert mission.update(2.2, POSES, TARGET) == "a"  # then: a, its clock anew
    assert mission.update(3.1, POSES, TARGET, errors=low) == "a"
    assert mission.events[-1] == (2.2, "phase a")


def test_a_phase_can_stop_the_mission_and_the_last_phase_stays() -> None:
    stopping = mission_of({"name": "go", "until": "always", "then": "stop"}, {"name": "x"})
    stopping.start()
    assert stopping.update(0.0, POSES, TARGET) == "stopped" and not stopping.drive
    staying = mission_of({"name": "only", "until": "always"})
    staying.start()
    assert staying.update(0.0, POSES, TARGET) == "only" and staying.drive
    assert staying.done_at is None  # entered by start, not by a condition


def test_next_refused_without_operator() -> None:
    mission = mission_of({"name": "wait", "until": {"timeout_s": 3.0}}, {"name": "end"})
    assert "no phase to end in waiting" in mission.next_phase()
    mission.start()
    refusal = mission.next_phase()
    assert refusal == "phase 'wait' does not end on the operator (until 3 s)"
    assert not mission.next_requested


def test_move_in_final_phase_goes_to_on_move() -> None:
    mission = mission_of(
        {"name": "gather", "until": "always"},
        {"name": "travel", "target": "route", "until": "arrived"},
        {"name": "rest"},
        waypoints=[{"x": 0.80, "y": 1.10}],  # where the target already is
        on_move="travel",
    )
    mission.start()
    assert mission.update(0.0, POSES, TARGET) == "rest"  # gather → travel (arrived) → rest
    assert mission.done_at == 0.0 and mission.target_started_at == 0.0
    mission.request_move([(0.5, 0.5)])
    assert mission.state == "travel" and mission.target_should_move
    assert mission.update(0.07, POSES, TARGET) == "travel"
    assert mission.update(10.0, POSES, np.array([0.5, 0.5])) == "rest"
    plain = mission_of({"name": "one"}, {"name": "two"})  # no on_move: only re-routed
    plain.start()
    plain.request_move([(0.5, 0.5)])
    assert plain.state == "one"


def test_a_phase_route_replaces_the_missions_and_sets_its_speed() -> None:
    mission = mission_of(
        {"name": "out", "target": {"waypoints": [{"x": 0.2, "y": 0.2}], "speed_m_s": 0.05}},
    )
    before = mission.route_version
    mission.start()
    assert mission.route_version > before and mission.speed_m_s == 0.05
    assert [w.tolist() for w in mission.waypoints] == [[0.2, 0.2]]


def test_snapshot_roundtrip_mid_phase() -> None:
    spec = (
        {"name": "a", "until": {"errors_below": {"polygon": 0.1}, "for_s": 2.0}},
        {"name": "b", "until": "operator"},
    )
    first = mission_of(*spec)
    first.start()
    first.update(0.0, POSES, TARGET, errors={"polygon": 0.01})
    first.update(1.0, POSES, TARGET, errors={"polygon": 0.01})
    snap = first.snapshot()
    assert snap["phase"] == 0 and snap["held_since"] == {"until": 0.0}
    second = mission_of(*spec)
    second.restore(snap)
    assert second.state == "a" and second.held_since == {"until": 0.0}
    assert second.update(1.9, POSES, TARGET, errors={"polygon": 0.01}) == "a"
    assert second.update(2.0, POSES, TARGET, errors={"polygon": 0.01}) == "b"  # held since 0
    other = mission_of({"name": "a"}, {"name": "c"})
    with pytest.raises(ValueError, match="mission changed since the snapshot"):
        other.restore(snap)
    assert other.state == "waiting"


def test_old_snapshot_restores() -> None:
    """A snapshot written before phases (no phase, held_since, fingerprint) still restores."""
    old = {
        "state": "escorting",
        "paused": False,
        "waypoints": [[0.76, 0.70]],
        "next_waypoint": 0,
        "t": 10.0,
        "started_at": 0.0,
        "entrapped_at": 5.0,
        "target_started_at": 5.0,
        "target_arrived_at": None,
        "done_at": None,
        "leg_t": 0.0,
        "leg_pending": False,
    }
    mission = Mission(load_config("paper"))
    mission.restore(old)
    assert mission.state == "escorting" and mission.phase_index == 1
    assert mission.target_should_move
    with pytest.raises(ValueError, match="unknown state 'flying'"):
        mission.restore({**old, "state": "flying"})


def test_bad_missions_are_refused_naming_the_field() -> None:
    cases = [
        ({"phases": [{"name": "a"}, {"name": "a"}]}, "phases[1].name: phase 'a' listed twice"),
        ({"phases": [{"name": "paused"}]}, "'paused' is one of the machine's own states"),
        ({"phases": [{"name": "a", "then": "b"}]}, "phases[0].then: no phase 'b'"),
        ({"phases": [{"name": "a"}], "on_move": "z"}, "on_move: no phase 'z'"),
        ({"phases": [{"name": "Bad name"}]}, "mission.phases[0].name"),
        (
            {"phases": [{"name": "a", "until": {"errors_below": {"poligon": 0.1}}}]},
            "mission.phases[0].until.errors_below.poligon: no task 'poligon' in this phase",
        ),
    ]
    for mission, message in cases:
        with pytest.raises(ConfigError) as caught:
            lab_with(mission)
        assert message in str(caught.value), (message, str(caught.value))
    with pytest.raises(ConfigError, match="start_moving: only for a mission without phases"):
        load_config("paper", overrides={"mission": {"start_moving": "immediately"}})


def test_until_and_progress_read_for_an_operator() -> None:
    mission = Mission(load_config("paper"))
    assert mission.until_text() == ""
    mission.start()
    mission.update(0.0, POSES, TARGET)
    assert mission.until_text() == "until entrapped, then escorting"
    assert mission.progress_text().startswith("entrapped ✗ (")
