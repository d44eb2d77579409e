"""Loading lab files: the built-in configs, and clear one-line errors naming file and field."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from nsblab.config import ConfigError, builtin_configs, load_config

PAPER = yaml.safe_load(builtin_configs()["paper"].read_text(encoding="utf-8"))


def write_lab(tmp_path: Path, data: object, name: str = "lab.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def paper_with(change) -> dict:
    data = yaml.safe_load(yaml.safe_dump(PAPER))  # a deep copy
    change(data)
    return data


@pytest.mark.parametrize("name", sorted(builtin_configs()))
def test_every_builtin_config_loads(name):
    lab = load_config(name)
    assert lab.robots and lab.period_s > 0
    assert load_config(builtin_configs()[name]) == lab  # by name or by path, the same lab


def test_the_paper_config_has_the_paper_parameters():
    lab = load_config("paper")
    assert [r.id for r in lab.robots] == [1, 2, 3, 4, 5, 6]
    robot = lab.robots[0]
    assert (robot.wheel_radius_m, robot.half_axle_m, robot.v_max_m_s) == (0.008, 0.0265, 0.15)
    assert robot.delta_p_m / robot.half_axle_m == 1.0
    gains = {t.type: t.gain for t in lab.controller.tasks}
    assert gains == {
        "obstacle_avoidance": 1.0,
        "circumference": 0.5,
        "centroid": 2.0,
        "polygon": 3.0,
    }
    assert lab.controller.tasks[0].safety_distance_m == 0.20
    assert (lab.mission.target_start.x, lab.mission.target_start.y) == (0.80, 1.10)
    assert [(w.x, w.y) for w in lab.mission.waypoints] == [(0.76, 0.70)]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda d: d["controller"]["tasks"][2].update(gain=-1.0),
            "lab.yaml: controller.tasks[2].gain: must be > 0",
        ),
        (
            lambda d: d["controller"]["tasks"][0].update(safety_distance_m=0),
            "lab.yaml: controller.tasks[0].safety_distance_m: must be > 0",
        ),
        (
            lambda d: d["robots"][3].update(colour="red"),
            "lab.yaml: robots[3].colour: unknown field",
        ),
        (lambda d: d.update(period=0.07), "lab.yaml: period: unknown field"),
        (
            lambda d: d["controller"]["saturation"].update(method="clip"),
            "lab.yaml: controller.saturation.method: must be one of",
        ),
        (
            lambda d: d["controller"]["tasks"].append({"type": "no_such_task"}),
            "lab.yaml: controller.tasks[4].type: unknown task type 'no_such_task'",
        ),
        (lambda d: d["robots"][0].pop("link"), "lab.yaml: robots[0].link: required field"),
        (lambda d: d["robots"][1].update(id=1), "robots[].id must be unique, repeated: [1]"),
        (
            lambda d: d["robot_defaults"].update(wheel_speed_min_m_s=0.05),
            "wheel_speed_min_m_s < 0 < wheel_speed_max_m_s must hold",
        ),
        (
            lambda d: d["robots"][2].update(wheel_speed_physical_max_m_s=0.1),
            "lab.yaml: robots[2]: wheel_speed_physical_max_m_s (0.1 m/s) must be >= the"
            " controller's wheel limits",
        ),
        (
            lambda d: d["robot_defaults"].update(wheel_speed_physical_max_m_s=2.0),
            "lab.yaml: robots[0]: wheel_speed_physical_max_m_s (2 m/s) exceeds what the firmware"
            " drives: 127 units × speed_unit_m_s = 1.016 m/s",
        ),
        (
            lambda d: d["mission"].update(entrapment_tolerance_m=-0.01),
            "lab.yaml: mission.entrapment_tolerance_m: must be > 0",
        ),
    ],
)
def test_an_invalid_value_names_file_field_and_reason(tmp_path, change, message):
    path = write_lab(tmp_path, paper_with(change))
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    text = str(caught.value)
    assert message in text
    assert text.startswith("lab.yaml: ")
    assert "\n" not in text


def test_bad_yaml_names_the_file_and_line(tmp_path):
    path = tmp_path / "lab.yaml"
    path.write_text("lab: paper\nrobots: [\n  {id: 1\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"^lab\.yaml: not valid YAML \(line \d+\)"):
        load_config(path)


def test_a_top_level_that_is_not_a_mapping_is_refused(tmp_path):
    path = write_lab(tmp_path, ["robots"])
    with pytest.raises(ConfigError, match="the top level must be a mapping"):
        load_config(path)


def test_a_missing_file_is_named_with_the_builtin_choices(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError) as caught:
        load_config(missing)
    assert str(missing) in str(caught.value)
    assert "no such file" in str(caught.value) and "paper" in str(caught.value)


def test_an_unreadable_path_says_it_cannot_be_read(tmp_path):
    folder = tmp_path / "lab.yaml"
    folder.mkdir()
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(folder)


def test_robot_defaults_fill_every_robot_and_a_robot_overrides_them(tmp_path):
    data = paper_with(lambda d: d["robots"][4].update(v_max_m_s=0.10, wheel_speed_max_m_s=0.12))
    data["robot_defaults"]["encoder_m_per_pulse"] = 0.0001
    lab = load_config(write_lab(tmp_path, data))
    assert [r.encoder_m_per_pulse for r in lab.robots] == [0.0001] * 6
    assert lab.robots[4].v_max_m_s == 0.10 and lab.robots[4].wheel_speed_max_m_s == 0.12
    assert all(r.v_max_m_s == 0.15 for i, r in enumerate(lab.robots) if i != 4)
    assert lab.robot_defaults["encoder_m_per_pulse"] == 0.0001


def test_an_error_inside_robot_defaults_is_reported_on_the_robot(tmp_path):
    data = paper_with(lambda d: d["robot_defaults"].update(wheel_radius_m=0))
    with pytest.raises(ConfigError, match=r"lab\.yaml: robots\[0\]\.wheel_radius_m: must be > 0"):
        load_config(write_lab(tmp_path, data))


def test_the_physical_wheel_limit_defaults_to_127_speed_units(tmp_path):
    """The robot's own limit (what the world clamps to) follows its speed unit unless given."""
    assert load_config("paper").robots[0].wheel_speed_physical_max_m_s == pytest.approx(1.016)

    def coarser_units(d: dict) -> None:
        del d["robot_defaults"]["wheel_speed_physical_max_m_s"]
        d["robot_defaults"]["speed_unit_m_s"] = 0.01
        d["robots"][1]["wheel_speed_physical_max_m_s"] = 0.5

    lab = load_config(write_lab(tmp_path, paper_with(coarser_units)))
    physical = [r.wheel_speed_physical_max_m_s for r in lab.robots]
    assert physical == pytest.approx([1.27, 0.5, 1.27, 1.27, 1.27, 1.27])
    assert [r.physical_max_units for r in lab.robots[:2]] == [127, 50]
    assert all(r.wheel_speed_max_m_s == 0.15 for r in lab.robots)  # the controller's: unchanged


def test_latency_and_delay_defaults(tmp_path):
    data = paper_with(lambda d: d.pop("controller"))
    data["cameras"][0].pop("latency_s", None)
    lab = load_config(write_lab(tmp_path, data))
    assert lab.controller.actuation_delay_s == 0.14
    assert lab.controller.compensation == "predict"
    assert all(c.latency_s == 0.0 for c in lab.cameras)


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda d: (
                d["cameras"][0].update(latency_s=0.06)
                or d["controller"].update(actuation_delay_s=0.10)
            ),
            "controller.actuation_delay_s 0.10 s is shorter than camera left's latency 0.06 s"
            " + one period 0.07 s: every command would be late",
        ),
        (
            lambda d: d["controller"].update(actuation_delay_s=1.5),
            "lab.yaml: controller.actuation_delay_s: must be <= 1",
        ),
        (
            lambda d: d["controller"].update(compensation="smith"),
            "lab.yaml: controller.compensation: must be one of",
        ),
        (
            lambda d: d["cameras"][1].update(latency_s=0.6),
            "lab.yaml: cameras[1].latency_s: must be <= 0.5",
        ),
    ],
)
def test_actuation_delay_shorter_than_camera_latency_is_refused(tmp_path, change, message):
    path = write_lab(tmp_path, paper_with(change))
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert message in str(caught.value)
    assert "\n" not in str(caught.value)


def test_zero_delay_needs_no_camera_margin(tmp_path):
    data = paper_with(lambda d: d["cameras"][0].update(latency_s=0.3))
    data["controller"]["actuation_delay_s"] = 0.0
    assert load_config(write_lab(tmp_path, data)).controller.actuation_delay_s == 0.0
