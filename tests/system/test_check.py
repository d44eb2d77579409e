"""``nsblab check`` against the emulated lab's hardware (the emulator node alone: its ptys and
virtual cameras), healthy and with one fault injected at a time — each must turn exactly its own
line red — plus the probes on their own (links on real ptys, Zenoh endpoints on loopback).

One emulated lab serves the module; every live test runs ``nsblab check --json`` as a process,
as a user would, and puts the staging back in a ``finally``.
"""

from __future__ import annotations

import datetime
import json
import os
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from nsblab.bus.messages import SimFault, SimScene
from nsblab.config import load_config
from nsblab.errors import UserError
from nsblab.system import check
from nsblab.system.lab import EmulatedLab, free_port
from nsblab.system.supervisor import nsblab_command
from nsblab.system.virtual import calibrate_virtual
from nsblab.vision.localizer import Localization, LocatedRobot
from tests.support.probe import wait_until

CHECK_BUDGET_S = 15.0  # the bound on one check


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmulatedLab]:
    """The emulator alone (the lab's hardware), its cameras' calibration files beside lab.yaml."""
    run = tmp_path_factory.mktemp("check-lab")
    emulated = EmulatedLab(
        run,
        "paper",
        nodes=("emulator",),
        node_args={"emulator": ["--frames", "raw"]},  # no JPEG cost: the cameras keep their rate
        claim=False,
    )
    write_calibrations(emulated.lab_path)
    with emulated:
        links = [Path(r.link) for r in emulated.lab.robots]
        wait_until(lambda: all(link.exists() for link in links), 30, "the emulator's links")
        yield emulated


def write_calibrations(lab_path: Path) -> None:
    """Each virtual camera's fit saved as ``<camera>.yaml``, named in the lab file."""
    data = yaml.safe_load(lab_path.read_text(encoding="utf-8"))
    for camera, calibration in calibrate_virtual(load_config(lab_path)).items():
        calibration.save(lab_path.parent / f"{camera}.yaml")
    for camera in data["cameras"]:
        camera["calibration"] = f"{camera['id']}.yaml"
    lab_path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")


def run_check(lab_path: Path, *extra: str) -> tuple[subprocess.CompletedProcess, float]:
    started = time.perf_counter()
    done = subprocess.run(
        nsblab_command("check", "--config", str(lab_path), "--json", *extra),
        capture_output=True,
        text=True,
        timeout=60,
    )
    return done, time.perf_counter() - started


def report(lab_path: Path) -> dict[str, Any]:
    done, _ = run_check(lab_path)
    assert done.stdout.count("\n") == 1, done.stdout + done.stderr
    return json.loads(done.stdout)


def not_ok(result: dict[str, Any]) -> dict[str, str]:
    return {line["item"]: line["status"] for line in result["lines"] if line["status"] != "ok"}


def line(result: dict[str, Any], item: str) -> dict[str, str]:
    return next(entry for entry in result["lines"] if entry["item"] == item)


def stage(lab: EmulatedLab, **scene: Any) -> None:
    """What a person does to the hardware: cover a marker, cap a lens, unplug a camera."""
    assert lab.bus.wait_queryable(lab.bus.keys.sim_scene, 5.0), "the emulator serves no sim/scene"
    lab.bus.request(lab.bus.keys.sim_scene, SimScene(by="test", **scene), SimScene)


def fault(lab: EmulatedLab, **fields: Any) -> None:
    assert lab.bus.wait_queryable(lab.bus.keys.sim_fault, 5.0), "the emulator serves no sim/fault"
    lab.bus.request(lab.bus.keys.sim_fault, SimFault(by="test", **fields), SimFault)


@pytest.fixture(scope="module")
def healthy(lab: EmulatedLab) -> tuple[subprocess.CompletedProcess, float]:
    return run_check(lab.lab_path)


# --- live: the emulated lab -----------------------------------------------------------------


@pytest.mark.slow
def test_healthy_lab_all_green_exit_0_under_15_s(lab: EmulatedLab, healthy) -> None:
    done, seconds = healthy
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads(done.stdout)
    assert not_ok(result) == {}
    items = [entry["item"] for entry in result["lines"]]
    robots = [r.id for r in lab.lab.robots]
    assert items == [
        "zenoh session",
        f"zenoh {lab.endpoint}",
        "zenoh tcp/127.0.0.1:0",
        *(f"link robot {r}" for r in robots),
        "camera left",
        "camera right",
        "calibration left",
        "calibration right",
        *(f"marker robot {r}" for r in robots),
        "target",
        "e-stop",
    ]
    assert "acknowledged by robot(s) 1, 2, 3, 4, 5, 6" in line(result, "e-stop")["detail"]
    assert seconds < CHECK_BUDGET_S


@pytest.mark.slow
def test_json_is_one_object_with_every_line(healthy) -> None:
    done, _ = healthy
    assert done.stdout.count("\n") == 1 and done.stdout.startswith("{")
    result = json.loads(done.stdout)
    assert set(result) == {"lab", "ok", "exit", "seconds", "lines"}
    assert result["ok"] is True and result["exit"] == 0
    assert all(set(entry) == {"item", "status", "detail"} for entry in result["lines"])


@pytest.mark.slow
def test_dead_link_turns_only_its_line_red(lab: EmulatedLab) -> None:
    fault(lab, robot=3, disconnect_for_s=60)
    try:
        result = report(lab.lab_path)
    finally:
        fault(lab, robot=3, reconnect=True)
    assert not_ok(result) == {"link robot 3": "FAIL"}
    assert "no valid 'b' reply" in line(result, "link robot 3")["detail"]
    estop = line(result, "e-stop")["detail"]
    assert "robot(s) 1, 2, 4, 5, 6" in estop and "robot(s) 3 skipped" in estop
    assert result["exit"] == 1


@pytest.mark.slow
def test_dark_camera_turns_only_its_line_red(lab: EmulatedLab) -> None:
    stage(lab, dark=["left"])
    try:
        result = report(lab.lab_path)
    finally:
        stage(lab)
    assert not_ok(result) == {"camera left": "FAIL"}, result
    assert line(result, "camera left")["detail"].startswith("dark: mean grey")
    assert all(
        "seen by right" in line(result, f"marker robot {r.id}")["detail"] for r in lab.lab.robots
    )


@pytest.mark.slow
def test_silent_camera_names_it(lab: EmulatedLab) -> None:
    stage(lab, silent=["right"])
    try:
        result = report(lab.lab_path)
    finally:
        stage(lab)
    assert not_ok(result) == {"camera right": "FAIL"}
    assert "no frame in 3.0 s on sim/camera/right" in line(result, "camera right")["detail"]


@pytest.mark.slow
def test_covered_marker_turns_only_its_line_red(lab: EmulatedLab) -> None:
    stage(lab, covered=[2])
    try:
        result = report(lab.lab_path)
    finally:
        stage(lab)
    assert not_ok(result) == {"marker robot 2": "FAIL"}
    assert line(result, "marker robot 2")["detail"].startswith("not seen by left, right")


@pytest.mark.slow
def test_stale_calibration_turns_only_its_line_red(lab: EmulatedLab) -> None:
    path = lab.run_dir / "left.yaml"
    fresh = path.read_text(encoding="utf-8")
    data = yaml.safe_load(fresh)
    old = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(days=400)
    data["created"] = old.isoformat(timespec="seconds")
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    try:
        result = report(lab.lab_path)
    finally:
        path.write_text(fresh, encoding="utf-8")
    assert not_ok(result) == {"calibration left": "FAIL"}, result
    assert "stale: calibrated 400 days ago (max 180)" in line(result, "calibration left")["detail"]
    assert all(
        "seen by right" in line(result, f"marker robot {r.id}")["detail"] for r in lab.lab.robots
    )


@pytest.mark.slow
def test_router_down_fails_the_zenoh_lines_and_skips_what_needs_it(lab: EmulatedLab) -> None:
    """A client lab whose router is down: the links and the e-stop are still judged (on a
    session of the check alone), the virtual cameras cannot be, and say so."""
    data = yaml.safe_load(lab.lab_path.read_text(encoding="utf-8"))
    router = f"tcp/127.0.0.1:{free_port()}"
    data["zenoh"] = {"mode": "client", "connect": [router], "listen": []}
    client_lab = lab.run_dir / "client-lab.yaml"
    client_lab.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    result = report(client_lab)
    statuses = not_ok(result)
    assert {k: v for k, v in statuses.items() if v == "FAIL"} == {
        "zenoh session": "FAIL",
        f"zenoh {router}": "FAIL",
    }
    assert set(statuses) == {"zenoh session", f"zenoh {router}", "camera left", "camera right"} | {
        f"marker robot {r.id}" for r in lab.lab.robots
    } | {"target"}
    assert line(result, "e-stop")["status"] == "ok"


@pytest.mark.slow
def test_check_refuses_a_running_lab(lab: EmulatedLab) -> None:
    token = lab.bus.session.liveliness().declare_token(lab.bus.keys.alive("driver"))
    try:
        done, _ = run_check(lab.lab_path)
    finally:
        token.undeclare()
    assert done.returncode == 2
    assert done.stdout == ""
    assert done.stderr.count("\n") == 1, done.stderr
    assert "lab paper is running (driver alive)" in done.stderr


# --- the probes on their own ----------------------------------------------------------------


def test_unreachable_zenoh_endpoint_red() -> None:
    port = free_port()  # nothing listens there once the probe socket is closed
    result = check.endpoint_line(f"tcp/127.0.0.1:{port}", connect=True)
    assert result.status == "FAIL" and "connection refused" in result.detail


def test_listen_endpoint_in_use_red() -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        result = check.endpoint_line(f"tcp/127.0.0.1:{port}", connect=False)
    assert result.status == "FAIL" and "in use by another process" in result.detail
    assert check.endpoint_line(f"tcp/127.0.0.1:{port}", connect=False).status == "ok"


@pytest.fixture
def silent_pty() -> Iterator[str]:
    """A pseudo-terminal nobody answers on: a robot that is paired but off."""
    controller, device = os.openpty()
    try:
        yield os.ttyname(device)
    finally:
        os.close(device)
        os.close(controller)


def robot_on(link: str):
    lab = load_config("paper")
    return lab.robots[0].model_copy(update={"link": link})


def test_silent_link_is_red_naming_the_url(
    silent_pty: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(check, "LINK_TIMEOUT_S", 0.1)  # nothing will come: no need to wait long
    result = check.link_line(robot_on(silent_pty))
    assert result.status == "FAIL"
    assert silent_pty in result.detail and "no valid 'b' reply to B in 3 tries" in result.detail


def test_missing_device_says_rfcomm(tmp_path: Path) -> None:
    result = check.link_line(robot_on(str(tmp_path / "rfcomm0")))
    assert result.status == "FAIL" and "rfcomm bind" in result.detail


def test_probe_past_the_deadline_is_pending_not_hung(
    silent_pty: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(check, "LINK_DEADLINE_S", 0.3)  # the silent robot takes 3 × 0.3 s
    lab = load_config("paper").model_copy(update={"robots": [robot_on(silent_pty)]})
    started = time.monotonic()
    (result,) = check.LinkProbes(lab).lines()
    assert time.monotonic() - started < 0.6
    assert result.status == "FAIL" and "Bluetooth connect still pending" in result.detail


def test_missing_camera_device_says_which_and_why(tmp_path: Path) -> None:
    lab = load_config("paper")
    camera = lab.cameras[0].model_copy(update={"source": "/dev/video99", "calibration": None})
    lines = check.check_cameras(
        lab.model_copy(update={"cameras": [camera]}), tmp_path, None, 0.1, markers=True
    )  # a short watch: a missing device delivers nothing however long it is watched
    by_item = {x.item: x for x in lines}
    assert by_item["camera left"].status == "FAIL"
    assert "/dev/video99: no such device" in by_item["camera left"].detail
    assert by_item["calibration left"].detail.startswith("no calibration file")
    assert by_item["marker robot 1"].status == "skip" and by_item["target"].status == "skip"


def test_calibration_over_its_limits_names_each_problem(tmp_path: Path) -> None:
    lab = load_config("paper")
    camera = lab.cameras[0]
    # only the camera under test is fitted (a fit costs about a second of CPU)
    calibration = calibrate_virtual(lab.model_copy(update={"cameras": [camera]}))[camera.id]
    assert check.calibration_problems(camera, calibration) == []
    calibration.rms_px, calibration.outliers = 1.8, [27]
    calibration.markers_used = calibration.markers_used[:5]
    assert check.calibration_problems(camera.model_copy(update={"width": 640}), calibration) == [
        "fitted at 1280×960, camera is 640×960",
        "rms 1.80 px > 1",
        "5 reference markers used (at least 8)",
        "outliers: re-measure ref 27",
    ]


def test_marker_outside_the_arena_or_seen_apart_is_red() -> None:
    lab = load_config("paper")
    robot = lab.robots[0]

    def judged(x: float, apart_m: float, warnings: list[str] = ()) -> check.Line:
        seen = LocatedRobot(robot.id, x, 0.6, 0.0, ["left", "right"], 1.0, apart_m)
        located = Localization(0.0, [seen] if x >= 0 else [], None, [], {}, list(warnings), {})
        return check.marker_line(lab, robot, located, ["left", "right"], [])

    assert judged(0.5, 0.002).status == "ok"
    assert judged(1.72, 0.002).detail == "at (1.72, 0.60) m: outside the 1.6 × 1.5 m arena"
    assert judged(0.5, 0.023).detail.startswith("left and right disagree by 23 mm")
    apart = "robot 1: cameras left and right see marker 1 80 mm apart: two markers with one id; "
    assert judged(-1, 0, [apart + "robot not located"]).detail.startswith("cameras left and right")


def test_only_adds_what_a_section_judges_on() -> None:
    assert check.expand_sections(["estop"]) == {"estop", "links"}
    assert check.expand_sections(["markers"]) == {"markers", "cameras"}
    with pytest.raises(UserError, match="unknown section"):
        check.expand_sections(["lights"])


def test_table_colours_only_on_a_terminal() -> None:
    lines = [check.ok("camera left", "14.3 fps"), check.fail("link robot 3", "no answer")]
    assert "\033[" not in check.render(lines, color=False)
    coloured = check.render(lines, color=True)
    assert "\033[32mok" in coloured and "\033[31mFAIL" in coloured
    assert check.exit_code(lines) == 1 and check.exit_code(lines[:1]) == 0
