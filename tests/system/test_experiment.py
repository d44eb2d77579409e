"""One script, three places: the examples through ``nsblab.Experiment``, offline and emulated."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import nsblab
from nsblab.config import load_config
from nsblab.errors import UserError
from nsblab.experiments import offline
from nsblab.experiments.metrics import pair_distances_min
from tests.support.examples import example

pytestmark = pytest.mark.slow  # real processes, image sheets or wall-clock waits

TIMINGS = {"controller_step_us", "config", "phases", "wall_time_s", "real_time_factor"}


def states(trace: dict) -> np.ndarray:
    return np.array([str(n) for n in trace["state_names"]])[trace["state"]]


def test_the_package_face_stays_light_and_exports_the_experiment() -> None:
    assert "Experiment" in nsblab.__all__
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = nsblab.nope  # type: ignore[attr-defined]


def test_escort_example_is_nsblab_sim(tmp_path: Path) -> None:
    """The escort mission file gives exactly the trace and metrics of ``nsblab sim``."""
    result = example("escort").main(out=tmp_path, figures=True)
    reference = offline.simulate(offline.prepare(load_config("paper")))
    assert set(result.trace) == set(reference.trace)
    for key, value in reference.trace.items():
        if key != "step_us":
            assert np.array_equal(result.trace[key], value), key
    for key, value in reference.summary.items():
        if key in result.summary and key not in TIMINGS:
            assert result.summary[key] == value, key
    assert [p["name"] for p in result.summary["phases"]] == ["entrapping", "escorting", "done"]
    assert result.summary["phases"][1]["ended_by"] == ["arrived", "entrapped"]
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["done_time_s"] == reference.summary["done_time_s"]
    assert len(list(tmp_path.glob("*.png"))) >= 6


def test_formation_change_reaches_the_wedge_while_moving() -> None:
    result = example("formation_change").main()
    trace, phases = result.trace, result.summary["phases"]
    assert [p["name"] for p in phases] == ["line", "wedge", "hold"]
    assert phases[0]["ended_by"] == ["formation < 0.01 for 1 s"]
    assert phases[1]["ended_by"] == ["arrived"]
    wedge = states(trace) == "wedge"
    travelled = np.linalg.norm(trace["target"][wedge][-1] - trace["target"][wedge][0])
    assert travelled >= 0.5
    formation = [str(n) for n in trace["task_names"]].index("formation")
    assert trace["errors"][-1, formation] < 0.02
    assert result.summary["min_robot_distance_m"] > 2 * 0.035  # no two bodies touched


def test_rendezvous_goes_around_the_obstacle() -> None:
    result = example("rendezvous_obstacle").main()
    trace, phases = result.trace, result.summary["phases"]
    assert [p["name"] for p in phases] == ["meet", "done"]
    assert phases[0]["ended_by"] == ["rendezvous < 0.32 for 1 s"]  # not the timeout
    rim = np.linalg.norm(trace["p"] - np.array([0.80, 0.75]), axis=-1) - 0.12
    assert rim.min() >= 0.10
    assert pair_distances_min(trace["p"]).min() >= 0.10
    assert (trace["p"][-1, :, 0] > 0.80 + 0.12).all()  # every robot got past the obstacle
    centroid = trace["p"][-1].mean(axis=0)
    assert np.hypot(*(centroid - [1.25, 0.75])) < 0.15
    # The done phase has no rendezvous: its column is NaN there, and the metric says so.
    rendezvous = [str(n) for n in trace["task_names"]].index("rendezvous")
    assert math.isnan(trace["errors"][-1, rendezvous])
    assert result.summary["final_errors"]["rendezvous"] is None


def test_a_mission_dict_replaces_the_lab_files_and_bad_input_names_the_field() -> None:
    experiment = nsblab.Experiment("paper")
    short = {"duration_s": 2.0, "phases": [{"name": "sit", "until": {"timeout_s": 1.0}}]}
    result = experiment.run(short)
    assert [p["name"] for p in result.summary["phases"]] == ["sit"]
    assert result.summary["phases"][0]["left_s"] is None  # the last phase stays
    assert result.trace["t"].shape == (29,)
    with pytest.raises(
        UserError, match=r"mission\.phases\[0\]\.until: timeout_s: must be a number > 0"
    ):
        experiment.run({"phases": [{"name": "sit", "until": {"timeout_s": -1}}]})
    with pytest.raises(UserError, match="unknown place 'moon'"):
        experiment.run(short, where="moon")  # type: ignore[arg-type]
