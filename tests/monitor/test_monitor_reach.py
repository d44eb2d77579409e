"""``nsblab monitor --once`` / ``--json`` as processes: a lab claimed on this machine is reached
with ``--config`` alone, and a lab where no node answers is one line and exit 1.

The running lab is a claimed hub (a router session on a loopback port, as ``nsblab run`` makes
for a lab file without endpoints) and one node's session connected to it.
"""

from __future__ import annotations

import json
import os
import pty
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from nsblab.bus import Bus
from nsblab.bus.address import claim, release
from nsblab.config import load_config, resolve_config_path
from nsblab.system.lab import free_port

pytestmark = pytest.mark.slow  # real processes or wall-clock waits


def monitor(config: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-P", "-m", "nsblab", "monitor", "--config", str(config), *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


def write_lab(folder: Path, **zenoh: Any) -> Path:
    data = yaml.safe_load(resolve_config_path("paper").read_text())
    data["lab"] = f"m{uuid.uuid4().hex[:10]}"
    data["zenoh"] = zenoh
    path = folder / f"{data['lab']}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def claimed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The lab file (no endpoints) of a claimed lab whose hub and node 'vision' are up."""
    path = write_lab(tmp_path_factory.mktemp("claimed"))
    lab = load_config(path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = Bus(lab, "hub", mode="router", listen=[endpoint], replace_endpoints=True)
    address = claim(lab.lab, endpoint, "test hub", str(path))
    listen = ["tcp/127.0.0.1:0"]
    node = Bus(lab, "vision", connect=[endpoint], listen=listen, replace_endpoints=True)
    yield path
    release(address)
    node.close()
    hub.close()


def test_once_json_reaches_the_claimed_lab_with_no_flag(claimed: Path) -> None:
    done = monitor(claimed, "--once", "--json")
    assert done.returncode == 0, done.stderr
    snapshot = json.loads(done.stdout)
    assert snapshot["header"]["lab"] == load_config(claimed).lab
    assert {"hub", "vision"} <= set(snapshot["header"]["nodes"])


def test_json_lines_reach_the_claimed_lab(claimed: Path) -> None:
    done = monitor(claimed, "--json", "--duration", "1")
    assert done.returncode == 0, done.stderr
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    assert lines and all("vision" in line["header"]["nodes"] for line in lines)


@pytest.mark.parametrize("mode", [["--once"], ["--once", "--json"], ["--json"]], ids=" ".join)
def test_endpoints_nobody_serves_are_one_line_and_exit_1(tmp_path: Path, mode) -> None:
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    path = write_lab(tmp_path, connect=[nowhere])
    done = monitor(path, *mode)
    assert done.returncode == 1
    assert done.stdout == ""
    (line,) = done.stderr.strip().splitlines()
    assert f"no node of lab {load_config(path).lab!r} answered" in line and nowhere in line


def test_interactive_monitor_of_a_lab_not_running_fails_before_the_app(tmp_path: Path) -> None:
    path = write_lab(tmp_path)
    primary, secondary = pty.openpty()  # a terminal: the app would start if the lab were up
    try:
        done = subprocess.run(
            [sys.executable, "-P", "-m", "nsblab", "monitor", "--config", str(path)],
            stdout=secondary,
            stderr=subprocess.PIPE,
            text=True,
            timeout=60,
        )
    finally:
        os.close(secondary)
        os.close(primary)
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()
    assert f"lab {load_config(path).lab!r} is not running on this machine" in line
