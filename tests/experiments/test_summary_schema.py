"""Issue 20 items 5 and 6, as a user meets them: a lab file on the paper lab and a two-phase
mission beside it in a folder of their own, run from another folder with ``nsblab sim`` and
through ``nsblab.Experiment``; the summaries have the keys docs/summary.md lists, in every
place, and the terminal's words are the mission's own."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

import nsblab
from nsblab.cli import main
from nsblab.config import load_config
from nsblab.experiments.metrics import SUMMARY_KEYS, mission_seconds, run_config, run_summary
from nsblab.system.demo import print_summary

DOCS = Path(__file__).resolve().parents[2] / "docs"

MISSION = {
    "target_start": {"x": 0.80, "y": 1.10},
    "duration_s": 14,
    "phases": [
        {"name": "gather", "target": "still", "until": "entrapped"},
        {
            "name": "meet",
            "tasks": [
                {"type": "obstacle_avoidance", "safety_distance_m": 0.20},
                {"type": "rendezvous", "gain": 0.5},
            ],
            "until": {"timeout_s": 3},
        },
        {"name": "rest", "until": "never"},
    ],
}


@pytest.fixture
def user_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """mission.yaml in a folder of its own; the commands run from another folder."""
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "mission.yaml").write_text(yaml.safe_dump(MISSION), encoding="utf-8")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    return folder


def sim(capsys: pytest.CaptureFixture, out: Path, *extra: str) -> tuple[dict, str]:
    capsys.readouterr()
    assert main(["sim", "--out", str(out), "--no-figures", *extra]) == 0
    return json.loads((out / "summary.json").read_text(encoding="utf-8")), capsys.readouterr().out


def test_sim_and_the_api_write_the_same_keys(user_folder: Path, capsys, tmp_path: Path) -> None:
    mission = user_folder / "mission.yaml"
    cli, _ = sim(capsys, tmp_path / "cli", "--mission", str(mission))
    api = nsblab.Experiment("paper").run(mission, out=tmp_path / "api")
    written = json.loads((tmp_path / "api" / "summary.json").read_text(encoding="utf-8"))
    assert list(cli) == list(api.summary) == list(written) == list(SUMMARY_KEYS)
    assert list(cli["config"]) == list(api.summary["config"])
    assert [p["name"] for p in cli["phases"]] == ["gather", "meet", "rest"]
    assert cli["phases"] == api.summary["phases"]
    assert cli["phases"][1]["ended_by"] == ["3 s"]
    assert {"t": 8.61, "event": "phase meet"} in [
        {"t": round(e["t"], 2), "event": e["event"]} for e in cli["mission_events"] if e["t"]
    ]
    assert cli["config"]["mission"] == api.summary["config"]["mission"] == "mission"
    assert cli["simulated_s"] == pytest.approx(14.0)
    with np.load(tmp_path / "cli" / "trace.npz") as trace:
        assert set(trace.files) <= documented_keys()


def documented_keys() -> set[str]:
    """The keys docs/summary.md's tables describe (their first column)."""
    page = (DOCS / "summary.md").read_text(encoding="utf-8")
    return set(re.findall(r"^\| `([a-z_.]+)`", page, flags=re.M))


def test_every_key_is_documented() -> None:
    documented = documented_keys()
    lab = load_config("paper")
    config = run_config(lab, "offline")
    keys = set(SUMMARY_KEYS) | {f"config.{k}" for k in config}
    assert keys <= documented, sorted(keys - documented)
    assert "summary.md" in (DOCS / "simulation.md").read_text(encoding="utf-8")
    assert "docs/summary.md" in (DOCS.parent / "README.md").read_text(encoding="utf-8")


def test_simulated_seconds_are_the_runs_span_not_its_rows() -> None:
    """A live trace misses cycles: 3 rows over 45 s are 45.07 s of mission, not 3 T."""
    trace = {"t": np.array([0.0, 1.0, 45.0]), "period": np.array(0.07)}
    assert mission_seconds(trace) == pytest.approx(45.07)


def test_a_run_without_cycles_still_has_every_key() -> None:
    lab = load_config("paper")
    summary = run_summary(None, lab, run_config(lab, "emulated"), loop={"poses_received": 0})
    assert list(summary) == list(SUMMARY_KEYS)
    assert summary["phases"] == [] and summary["notes"]


def test_sim_on_another_mission_speaks_of_its_phases(user_folder: Path, capsys, tmp_path):
    _, text = sim(capsys, tmp_path / "out", "--mission", str(user_folder / "mission.yaml"))
    assert text.startswith("mission: 6 robots")
    assert re.search(r"phase gather +0\.00 s → \d+\.\d\d s, ended by entrapped", text)
    assert re.search(r"phase meet +\d+\.\d\d s → \d+\.\d\d s, ended by 3 s", text)
    assert re.search(r"phase rest +from \d+\.\d\d s to the end", text)
    for escort_word in ("paper", "entrapment", "target arrived"):
        assert escort_word not in text


def test_sim_on_the_paper_escort_compares_with_the_paper(capsys, tmp_path: Path) -> None:
    summary, text = sim(capsys, tmp_path / "out", "--duration", "12")
    assert text.startswith("paper-escort: 6 robots")
    assert summary["config"]["paper_mission"] is True
    assert re.search(r"entrapment +\d+\.\d\d s \(paper: 5\.65 s\)", text)
    assert "phase escorting" in text and "phase done         never entered" not in text


def test_the_demos_last_lines_fit_the_mission(capsys) -> None:
    lab = load_config("paper", overrides={"mission": {**MISSION, "on_move": None}})
    summary = run_summary(None, lab, run_config(lab, "emulated"), loop={})
    summary["phases"] = [{"name": "gather", "entered_s": 0.0, "left_s": 7.5, "ended_by": ["x"]}]
    print_summary(summary, Path("run"))
    text = capsys.readouterr().out
    assert "phase gather 0.00 s → 7.50 s, ended by x" in re.sub(" +", " ", text)
    assert "phase rest never entered" in re.sub(" +", " ", text)
    assert "entrapment" not in text and "paper" not in text
