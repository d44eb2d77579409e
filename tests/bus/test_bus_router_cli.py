"""``nsblab router`` and ``nsblab estop`` as real processes: clients meet through the router,
the e-stop reaches a driver's subscriber, SIGTERM ends the router cleanly."""

from __future__ import annotations

import queue
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from nsblab.bus import Bus, BusError, EStop, PoseSet, open_session
from nsblab.config import Lab, resolve_config_path

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

NOW = 1_700_000_000.0


def nsblab(*args: str, **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-P", "-m", "nsblab", *args],
        capture_output=True,
        text=True,
        timeout=60,
        **kw,
    )


def write_lab(folder: Path, lab: str, **zenoh: Any) -> Path:
    data = yaml.safe_load(resolve_config_path("paper").read_text())
    data["lab"] = lab
    data["zenoh"] = zenoh
    path = folder / f"{lab}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


class Router:
    """A running ``nsblab router`` whose output lines are collected by a thread."""

    def __init__(self, config: Path, *listen: str) -> None:
        args = [a for ep in listen for a in ("--listen", ep)]
        self.process = subprocess.Popen(
            [sys.executable, "-P", "-m", "nsblab", "router", "--config", str(config), *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.put(line.rstrip("\n"))

    def wait_line(self, wanted: str, timeout: float = 30.0) -> list[str]:
        """Lines up to and including the first equal to ``wanted``."""
        while wanted not in self.output:
            try:
                self.output.append(self.lines.get(timeout=timeout))
            except queue.Empty:
                raise AssertionError(f"no {wanted!r} from the router: {self.output}") from None
        return self.output

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            raise


@pytest.fixture
def router(tmp_path: Path, make_lab: Callable[..., Lab]) -> Iterator[tuple[Router, Lab, Path]]:
    """``nsblab router`` on a port the OS picks; the lab file as client nodes would read it."""
    name = make_lab().lab
    started = Router(write_lab(tmp_path, name), "tcp/127.0.0.1:0")
    try:
        lines = started.wait_line("ready")
        endpoints = [line.split()[1] for line in lines if line.startswith("listening ")]
        assert len(endpoints) == 1 and endpoints[0].startswith("tcp/127.0.0.1:"), lines
        client_file = write_lab(tmp_path, name, mode="client", connect=endpoints)
        client_lab = make_lab(mode="client", connect=endpoints)  # same lab name
        yield started, client_lab, client_file
    finally:
        started.stop()


def test_two_clients_exchange_messages_through_the_router(
    router: tuple[Router, Lab, Path], open_bus: Callable[..., Bus], wait_for
) -> None:
    _, lab, _ = router
    vision = open_bus(lab, "vision")
    controller = open_bus(lab, "controller")
    poses: list[int] = []
    controller.subscribe(controller.keys.poses, PoseSet, lambda m, k: poses.append(m.seq))
    alive: set[str] = set()
    controller.watch_alive(lambda node, up: alive.add(node) if up else alive.discard(node))
    publisher = vision.publisher(vision.keys.poses, PoseSet)
    assert publisher.wait_matching(5.0)
    for seq in range(3):
        publisher.put(PoseSet(seq=seq, stamp=NOW, robots=[]))
    assert wait_for(lambda: poses == [0, 1, 2])
    assert wait_for(lambda: alive == {"vision", "controller"})
    vision.close()
    assert wait_for(lambda: alive == {"controller"})


def test_estop_and_reset_reach_the_drivers(
    router: tuple[Router, Lab, Path], open_bus: Callable[..., Bus], wait_for
) -> None:
    _, lab, config = router
    driver = open_bus(lab, "driver")
    stops: list[EStop] = []
    driver.subscribe(driver.keys.estop, EStop, lambda m, k: stops.append(m))
    done = nsblab("estop", "--config", str(config), "--by", "tester", "--reason", "drill")
    assert done.returncode == 0, done.stderr
    assert f"e-stop engaged on {driver.keys.estop}" in done.stdout
    assert wait_for(lambda: len(stops) == 5)  # repeated against a lossy link
    assert all(s.engaged and s.by == "tester" and s.reason == "drill" for s in stops)
    reset = nsblab("estop", "--config", str(config), "--reset")
    assert reset.returncode == 0, reset.stderr
    assert wait_for(lambda: len(stops) == 10)
    assert not any(s.engaged for s in stops[5:])


def test_estop_says_so_when_no_driver_listens(router: tuple[Router, Lab, Path]) -> None:
    _, _, config = router
    done = nsblab("estop", "--config", str(config))
    assert done.returncode == 1
    assert "no subscriber of" in done.stderr and "control/estop" in done.stderr


def test_router_stops_on_sigterm(router: tuple[Router, Lab, Path]) -> None:
    started, lab, _ = router
    assert started.stop() == 0
    assert started.wait_line("stopped")[-1] == "stopped"
    with pytest.raises(BusError, match="Unable to connect"):
        open_session(lab.zenoh)


def test_bad_lab_file_is_one_line_and_exit_2(tmp_path: Path) -> None:
    config = write_lab(tmp_path, "broken", mode="client")  # a client without a router
    done = nsblab("estop", "--config", str(config))
    assert done.returncode == 2
    assert done.stderr.strip() == (
        "nsblab estop: error: zenoh.connect: a client needs a router to connect to (or scouting)"
    )
    busy = write_lab(tmp_path, "busy")
    done = nsblab("router", "--config", str(busy), "--listen", "nonsense")
    assert done.returncode == 2
    assert done.stderr.startswith("nsblab router: error: zenoh: invalid configuration")
