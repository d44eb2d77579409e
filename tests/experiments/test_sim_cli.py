"""`nsblab sim` options: --compare, --compare-delays, random teams, --delay/--compensation, and bad
input (exit 2)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from nsblab.cli import main
from nsblab.config import builtin_configs, load_config
from nsblab.experiments.compare import COMPARE_RUNS, run_label
from nsblab.experiments.offline import team_of
from nsblab.experiments.trace import load_trace
from nsblab.sim_backend.world import overlapping_robots, random_start_poses

CLAMP = 18 * 0.008  # the widest wheel speed inside ±0.15 m/s in 8 mm/s units
PHYSICAL = 127 * 0.008  # what the robot itself drives: the world's clamp


@pytest.fixture(scope="module")
def compare_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    assert main(["sim", "--compare", "--duration", "6", "--out", str(out)]) == 0
    summaries = {
        run_label(m, s): json.loads(
            (out / run_label(m, s).replace("/", "-") / "summary.json").read_text("utf-8")
        )
        for m, s in COMPARE_RUNS
    }
    return out, summaries


@pytest.mark.slow
def test_compare_writes_a_table_with_every_method_and_a_figure(compare_run):
    out, summaries = compare_run
    table = (out / "compare.md").read_text(encoding="utf-8").splitlines()
    rows = {line.split("|")[1].strip(): line for line in table if line.startswith("| ")}
    assert set(summaries) <= set(rows)
    for method in ("none", "uniform", "worst_case", "sequential", "sequential_norm"):
        assert any(label.split("/")[0] == method for label in rows), method
    for label, summary in summaries.items():
        assert summary["config"]["method"] == label.split("/")[0]
        cells = [c.strip() for c in rows[label].split("|")[1:-1]]
        assert cells[4] == f"{summary['max_command_speed_m_s']:.3f}"  # max ‖v_d‖ commanded
    assert (out / "compare.png").stat().st_size > 20_000


@pytest.mark.slow
def test_none_really_saturates_where_sequential_keeps_the_limits(compare_run):
    _, runs = compare_run
    raw, operational, actuator = (
        runs["none"],
        runs["sequential/operational"],
        runs["sequential/actuator"],
    )
    # Unmanaged: the sum asks for more than v_max and the world drives it as a real robot
    # would, up to the physical clamp (±127 units), far beyond v_max.
    assert raw["max_command_speed_m_s"] > 0.15 * 1.5
    assert raw["max_wheel_demand_m_s"] > 0.15
    assert raw["saturated_fraction"] > 0
    assert 0.15 < raw["max_wheel_speed_m_s"] <= PHYSICAL + 1e-9
    assert raw["max_robot_speed_m_s"] > 0.15 * 1.5
    # Managed: the commands respect the bound of their space, so nothing is clipped.
    assert operational["max_command_speed_m_s"] <= 0.15 + 1e-9
    assert actuator["max_wheel_demand_m_s"] <= 0.15 + 1e-9
    assert actuator["saturated_fraction"] == 0
    for label, summary in runs.items():  # every managed method keeps the world within v_max
        if label != "none":
            assert summary["max_robot_speed_m_s"] <= 0.15 + 1e-9, label
            assert summary["max_wheel_speed_m_s"] <= CLAMP + 1e-9, label


def test_compare_states_the_physical_limit_the_world_clamps_to(tmp_path):
    # the statement comes from the lab, not the motion: a short comparison says it as well
    assert main(["sim", "--compare", "--duration", "0.5", "--out", str(tmp_path)]) == 0
    runs = {"none": json.loads((tmp_path / "none" / "summary.json").read_text("utf-8"))}
    table = (tmp_path / "compare.md").read_text(encoding="utf-8")
    assert (
        "The world clamps wheels to the robot's physical limit ±1.016 m/s (127 units);"
        " controller limit ±0.15 m/s, v_max 0.15 m/s." in table
    )
    assert runs["none"]["config"]["wheel_speed_physical_max_m_s"] == pytest.approx(PHYSICAL)


def test_a_random_team_of_eight_runs_from_non_overlapping_poses(tmp_path):
    out = tmp_path / "random"
    argv = ["sim", "--robots", "8", "--seed", "3", "--duration", "5", "--no-figures", "--delay"]
    assert main([*argv, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    trace = load_trace(out / "trace.npz")
    team = team_of(load_config("paper"), 8)
    expected = random_start_poses(team, 3)
    assert overlapping_robots(team, expected) is None
    np.testing.assert_allclose(trace["poses"][0], expected)
    assert trace["poses"].shape[1:] == (8, 3)
    assert summary["config"]["robots"] == 8 and summary["config"]["seed"] == 3
    assert summary["config"]["delay_s"] == 0.07  # a bare --delay is one period
    # One period late: the first step applies nothing, the second what the first computed.
    assert not trace["wheel_applied"][0].any()
    np.testing.assert_array_equal(trace["wheel_applied"][1], trace["wheel_cmd"][0])
    moved = np.linalg.norm(trace["poses"][-1, :, :2] - trace["poses"][0, :, :2], axis=1)
    assert moved.max() > 0.1


def overlapping_config(tmp_path: Path) -> Path:
    data = yaml.safe_load(builtin_configs()["paper"].read_text(encoding="utf-8"))
    data["robots"][1]["start"] = {"x": 0.53, "y": 0.60, "theta": 0.0}
    path = tmp_path / "overlap.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def invalid_config(tmp_path: Path) -> Path:
    data = yaml.safe_load(builtin_configs()["paper"].read_text(encoding="utf-8"))
    data["controller"]["tasks"][2]["gain"] = 0
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def small_arena(tmp_path: Path) -> Path:
    data = yaml.safe_load(builtin_configs()["paper"].read_text(encoding="utf-8"))
    data["arena"] = {"width_m": 0.45, "height_m": 0.45}  # room for 9 bodies, not 12
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


BAD = [
    (
        ["--saturation", "bogus"],
        "unknown saturation method 'bogus'; valid: none, uniform, worst_case, sequential, "
        "sequential_norm",
    ),
    (["--space", "wheels"], "unknown saturation space 'wheels'; valid: operational, actuator"),
    (["--projection", "flat"], "unknown projection 'flat'; valid: nested, augmented"),
    (["--scenario", "chase"], "unknown scenario 'chase'; valid: paper-escort"),
    (["--config", "no/such/lab.yaml"], "no/such/lab.yaml: no such file"),
    (["--config", invalid_config], "lab.yaml: controller.tasks[2].gain: must be > 0"),
    (
        ["--config", overlapping_config],
        "robots 1 and 2 start overlapping: their centres are 0.030 m apart, less than the 0.070 m",
    ),
    (["--duration", "0"], "--duration must be a positive number of seconds"),
    (["--robots", "0"], "--robots must be at least 1"),
    (["--config", small_arena, "--robots", "12"], "cannot place 12 robots without overlap"),
    (["--robot", "9"], "--robot 9: no such robot in the team"),
    (["--delay", "1.5"], "--delay must be 0..1 s, got 1.5"),
    (["--delay", "-0.1"], "--delay must be 0..1 s, got -0.1"),
    (["--compare-delays", "0,abc"], "--compare-delays: 'abc' is not a number of seconds"),
    (["--compare-delays", "0,2"], "--compare-delays must be 0..1 s, got 2"),
    (["--compare-delays", "0", "--compare"], "use --compare or --compare-delays, not both"),
    (["--compare-delays", "0", "--delay"], "--compare-delays runs its own delays"),
]


def _case_id(args: list) -> str:
    """A case's first two arguments, a config maker by its name (ids must be stable)."""
    return " ".join(getattr(a, "__name__", str(a)) for a in args[:2])


@pytest.mark.parametrize(("args", "message"), BAD, ids=[_case_id(a) for a, _ in BAD])
def test_bad_input_is_one_line_naming_the_problem_and_exit_2(tmp_path, capsys, args, message):
    argv = [a(tmp_path) if callable(a) else a for a in args]
    code = main(["sim", *map(str, argv), "--out", str(tmp_path / "out")])
    captured = capsys.readouterr()
    assert code == 2
    assert captured.err.startswith("nsblab sim: error: ")
    assert message in captured.err
    assert captured.err.count("\n") == 1  # one line, no usage dump, no traceback
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_bad_input_through_the_real_command(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "nsblab", "sim", "--saturation", "clip", "--out", "x"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2
    assert done.stderr.splitlines() == [
        "nsblab sim: error: unknown saturation method 'clip'; valid: none, uniform, worst_case,"
        " sequential, sequential_norm"
    ]
    assert done.stdout == ""


@pytest.mark.slow
def test_sim_runs_a_mission_file_in_place_of_the_labs(tmp_path: Path, capsys) -> None:
    mission = Path(__file__).resolve().parents[2] / "examples/rendezvous_obstacle/mission.yaml"
    out = tmp_path / "run"
    assert main(["sim", "--mission", str(mission), "--duration", "2", "--out", str(out)]) == 0
    trace = load_trace(out / "trace.npz")
    assert list(trace["state_names"]) == ["waiting", "meet", "done", "stopped"]
    assert list(trace["task_names"]) == ["boundary", "obstacle_avoidance", "rendezvous"]
    assert main(["sim", "--mission", str(tmp_path / "nope.yaml"), "--out", str(out)]) == 2
    assert "nope.yaml: no such mission file" in capsys.readouterr().err


def test_delay_in_seconds_and_compensation_reach_the_run(tmp_path):
    out = tmp_path / "delayed"
    argv = ["sim", "--duration", "2", "--no-figures", "--delay", "0.14", "--compensation", "none"]
    assert main([*argv, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert (summary["config"]["delay_s"], summary["config"]["compensation"]) == (0.14, "none")
    trace = load_trace(out / "trace.npz")
    # Two periods late: nothing in force at the first two samples, the first command at the third.
    assert not trace["wheel_applied"][:2].any()
    np.testing.assert_array_equal(trace["wheel_applied"][2], trace["wheel_cmd"][0])


def test_compare_delays_writes_the_table(tmp_path, capsys):
    out = tmp_path / "delays"
    argv = ["sim", "--compare-delays", "0,0.14", "--duration", "3", "--out", str(out)]
    assert main(argv) == 0
    table = (out / "compare-delays.md").read_text(encoding="utf-8")
    assert table.strip() in capsys.readouterr().out
    rows = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line]
    assert [r.split(" | ")[:2] for r in rows[1:]] == [
        ["| 0", "-"],
        ["| 140", "none"],
        ["| 140", "predict"],
    ]
    assert "sign changes /wheel/s" in rows[0] and "max ‖v_P‖ (m/s)" in rows[0]
    assert "140 ms predict: entrapment within 5% of 0 ms" in table
    for name in ("delay-0ms", "delay-140ms-none", "delay-140ms-predict"):
        summary = json.loads((out / name / "summary.json").read_text(encoding="utf-8"))
        assert summary["config"]["delay_s"] == (0.14 if "140" in name else 0.0)
