"""`nsblab sim` on the paper's escort case: entrapment, escort to (0.76, 0.70), speed and distance
limits measured on the simulated world, and a summary that agrees with the trace."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from matplotlib.image import imread

from nsblab.cli import main
from nsblab.config import load_config
from nsblab.controller.mission import STATE_NAMES, entrapment
from nsblab.experiments import figures
from nsblab.experiments.trace import load_trace
from nsblab.khepera.kinematics import control_points

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

DESTINATION = np.array([0.76, 0.70])
DIAMETER = 0.07  # one Khepera body


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert main(["sim", "--scenario", "paper-escort", "--duration", "40", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    return out, summary, load_trace(out / "trace.npz")


def test_the_team_entraps_the_target_and_escorts_it_to_its_destination(paper_run):
    _, summary, trace = paper_run
    assert summary["entrapment_time_s"] is not None
    assert summary["destination_reached_time_s"] > summary["entrapment_time_s"]
    assert summary["done_time_s"] >= summary["destination_reached_time_s"]
    assert np.linalg.norm(trace["target"][-1] - DESTINATION) < 0.01
    # At the end the control points are entrapped around the destination, checked from scratch.
    lab = load_config("paper")
    p = control_points(trace["poses"][-1], np.array([r.delta_p_m for r in lab.robots]))
    final = entrapment(p, trace["target"][-1], lab.controller.radius_m, 0.01)
    assert final.ok, final
    assert STATE_NAMES[trace["state"][-1]] == "done"


def test_no_robot_is_ever_faster_than_v_max_on_the_world(paper_run):
    _, summary, trace = paper_run
    # ‖v_P‖ from the applied rim speeds: with Δ_P = b, ‖v_P‖² = (v_l² + v_r²) / 2.
    speeds = np.sqrt((trace["wheel_applied"] ** 2).sum(axis=-1) / 2)
    np.testing.assert_allclose(speeds, trace["p_speed"], atol=1e-12)
    assert speeds.max() <= 0.15 + 1e-9
    assert summary["max_robot_speed_m_s"] == pytest.approx(speeds.max())
    assert summary["max_robot_speed_m_s"] > 0.1  # the robots do drive near their limit
    assert summary["max_wheel_speed_m_s"] == pytest.approx(np.abs(trace["wheel_applied"]).max())
    assert summary["max_wheel_speed_m_s"] <= 0.15


def test_no_two_robots_come_closer_than_one_body_diameter(paper_run):
    _, summary, trace = paper_run
    centres = trace["poses"][:, :, :2]
    closest = min(
        float(np.linalg.norm(centres[:, a] - centres[:, b], axis=-1).min())
        for a in range(6)
        for b in range(a + 1, 6)
    )
    assert closest >= DIAMETER
    assert summary["min_robot_distance_m"] == pytest.approx(closest)


def test_summary_fields_are_present_and_agree_with_the_trace(paper_run):
    _, summary, trace = paper_run
    tasks = ["obstacle_avoidance", "circumference", "centroid", "polygon"]
    assert [str(n) for n in trace["task_names"]] == tasks
    for key in ("final_errors", "rms_errors", "alpha_mean", "scaled_fraction"):
        assert list(summary[key]) == tasks
    assert summary["steps"] == len(trace["t"]) == math.ceil(40 / 0.07)
    first = int(np.flatnonzero(trace["entrapped"])[0])
    assert summary["entrapment_time_s"] == pytest.approx(trace["t"][first])
    rms = np.sqrt(np.mean(trace["errors"][:, 1] ** 2))
    assert summary["rms_errors"]["circumference"] == pytest.approx(rms)
    assert summary["alpha_mean"]["polygon"] == pytest.approx(trace["alpha"][:, 3].mean())
    assert summary["final_errors"]["centroid"] == pytest.approx(trace["errors"][-1, 2])
    distance = np.linalg.norm(trace["poses"][:, :, :2] - trace["target"][:, None], axis=-1)
    assert summary["min_target_distance_m"] == pytest.approx(distance.min())
    assert 0 < summary["controller_step_us"]["median"] <= summary["controller_step_us"]["p99"]
    expected = {
        "scenario": "paper-escort",
        "method": "sequential",
        "space": "operational",
        "projection": "nested",
        "robots": 6,
        "seed": None,
        "delay_s": 0.0,
    }
    assert {key: summary["config"][key] for key in expected} == expected
    # Operational space: the commanded ‖v_d‖ of every robot respects v_max.
    assert summary["max_command_speed_m_s"] <= 0.15 + 1e-9


def test_the_paper_figures_are_written_and_plot_the_trace(paper_run):
    out, _, trace = paper_run
    for name in figures.FIGURES:
        image = imread(out / name)
        assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 600, name
        assert image[..., :3].std() > 0.05, name  # not a blank canvas
    fig = figures.fig_speed(trace)  # robot 4
    line = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}["‖v_d‖ commanded"]
    np.testing.assert_allclose(line.get_ydata(), np.linalg.norm(trace["p_velocity"][:, 3], axis=-1))
