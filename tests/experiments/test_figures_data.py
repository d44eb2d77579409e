"""The paper's figures plot exactly the trace's data (checked on the artists) and save as PNG."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.patches import Circle

from nsblab.experiments import figures


def lines_by_label(ax):
    return {line.get_label(): line for line in ax.get_lines()}


def test_the_default_robot_is_robot_4_and_others_can_be_chosen(synthetic_trace, make_trace):
    assert figures.robot_index(synthetic_trace, None) == 3
    assert figures.robot_index(synthetic_trace, 6) == 5
    with pytest.raises(KeyError, match="robot 9"):
        figures.robot_index(synthetic_trace, 9)
    assert figures.robot_index(make_trace(robots=3), None) == 0  # no robot 4


def test_fig3_plots_the_commanded_speed_norm_and_v_max(synthetic_trace):
    fig = figures.fig_speed(synthetic_trace, 4)
    lines = lines_by_label(fig.axes[0])
    commanded = np.linalg.norm(synthetic_trace["p_velocity"][:, 3], axis=-1)
    np.testing.assert_array_equal(lines["‖v_d‖ commanded"].get_xdata(), synthetic_trace["t"])
    np.testing.assert_allclose(lines["‖v_d‖ commanded"].get_ydata(), commanded)
    np.testing.assert_allclose(lines["‖v_P‖ world"].get_ydata(), synthetic_trace["p_speed"][:, 3])
    assert set(lines["v_max"].get_ydata()) == {0.15}


def test_fig2_shows_unscaled_dotted_and_scaled_solid_per_task(synthetic_trace):
    fig = figures.fig_task_velocities(synthetic_trace, 2)
    raw = np.linalg.norm(synthetic_trace["task_velocities"][:, :, 1], axis=-1)
    assert len(fig.axes) == 4
    for k, ax in enumerate(fig.axes):
        lines = lines_by_label(ax)
        dotted, solid = lines["‖v̄_k‖ (unscaled)"], lines["‖ᾱ_k v̄_k‖ (scaled)"]
        assert dotted.get_linestyle() == ":" and solid.get_linestyle() == "-"
        np.testing.assert_allclose(dotted.get_ydata(), raw[:, k])
        np.testing.assert_allclose(solid.get_ydata(), synthetic_trace["alpha"][:, k] * raw[:, k])


def test_fig4_plots_applied_wheels_and_the_demand(synthetic_trace):
    fig = figures.fig_wheels(synthetic_trace)
    lines = lines_by_label(fig.axes[0])
    np.testing.assert_allclose(
        lines["left applied"].get_ydata(), synthetic_trace["wheel_applied"][:, 3, 0]
    )
    np.testing.assert_allclose(
        lines["right demand"].get_ydata(), synthetic_trace["wheel_demand"][:, 3, 1]
    )


def test_fig7_middle_column_is_alpha_and_fig9_the_errors(synthetic_trace):
    alpha_fig = figures.fig_alpha(synthetic_trace)
    axes = np.array(alpha_fig.axes).reshape(4, 3)
    for k in range(4):
        np.testing.assert_allclose(
            axes[k, 1].get_lines()[0].get_ydata(), synthetic_trace["alpha"][:, k]
        )
    error_fig = figures.fig_errors(synthetic_trace)
    for k, ax in enumerate(error_fig.axes):
        np.testing.assert_allclose(ax.get_lines()[0].get_ydata(), synthetic_trace["errors"][:, k])


def test_fig1_draws_every_robot_target_and_safety_circle_at_each_snapshot(synthetic_trace):
    indices = figures.snapshot_indices(synthetic_trace)
    entrapped_at = int(np.flatnonzero(synthetic_trace["entrapped"])[0])
    assert indices[0] == 0 and indices[-1] == len(synthetic_trace["t"]) - 1
    assert entrapped_at in indices
    fig = figures.fig_snapshots(synthetic_trace)
    circles = [p for p in fig.axes[0].patches if isinstance(p, Circle)]
    assert len(circles) == len(indices) * (6 + 2)
    safety = [c for c in circles if c.get_radius() == pytest.approx(0.2)]
    np.testing.assert_allclose(
        sorted(c.center[1] for c in safety), sorted(synthetic_trace["target"][indices, 1])
    )
    trajectory = lines_by_label(fig.axes[0])["robot 1"]
    np.testing.assert_allclose(trajectory.get_xdata(), synthetic_trace["p"][:, 0, 0])


def test_fig_compare_shows_each_run_side_by_side(synthetic_trace):
    tasks = [str(n) for n in synthetic_trace["task_names"]]

    def summary(entrapment, speed):
        return {
            "entrapment_time_s": entrapment,
            "max_command_speed_m_s": speed,
            "max_robot_speed_m_s": 0.14,
            "max_wheel_speed_m_s": 0.144,
            "rms_errors": dict.fromkeys(tasks, 0.01),
            "scaled_fraction": {k: i / 4 for i, k in enumerate(tasks)},
            "config": {"v_max_m_s": 0.15},
        }

    fig = figures.fig_compare([("none", summary(None, 0.3)), ("sequential", summary(5.7, 0.15))])
    entrapment_ax, speed_ax, _, scaled_ax = fig.axes
    heights = [bar.get_height() for bar in entrapment_ax.patches]
    assert np.isnan(heights[0]) and heights[1] == pytest.approx(5.7)
    assert "never" in [text.get_text() for text in entrapment_ax.texts]
    assert [bar.get_height() for bar in speed_ax.patches][:2] == [0.3, 0.15]
    assert [bar.get_height() for bar in scaled_ax.patches] == [
        0,
        0,
        0.25,
        0.25,
        0.5,
        0.5,
        0.75,
        0.75,
    ]
    assert [t.get_text() for t in scaled_ax.get_xticklabels()] == ["none", "sequential"]
