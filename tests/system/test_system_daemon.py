"""``nsblab run`` supervising the whole emulated lab: a node killed under it is restarted and
rejoins, and SIGTERM to the daemon leaves every emulated robot at speed 0."""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator

import pytest

from nsblab.system.lab import EmulatedLab
from tests.support.probe import SHORT_MISSION, Observer, child_pids, cmdline, kill, wait_until

pytestmark = pytest.mark.slow  # real processes or wall-clock waits


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmulatedLab]:
    lab = EmulatedLab(
        tmp_path_factory.mktemp("daemon-lab"), "paper", SHORT_MISSION, via_daemon=True
    )
    try:
        yield lab.start()
    finally:
        lab.stop()


@pytest.fixture(scope="module")
def seen(lab: EmulatedLab) -> Observer:
    return Observer(lab.bus)


def _daemon(lab: EmulatedLab):
    return lab.supervisor.children[0].process


def _node_pid(lab: EmulatedLab, kind: str) -> int | None:
    for pid in child_pids(_daemon(lab).pid):
        argv = cmdline(pid)
        if "node" in argv and kind in argv:
            return pid
    return None


def test_a_node_killed_under_the_daemon_is_restarted_and_rejoins(
    lab: EmulatedLab, seen: Observer
) -> None:
    old = _node_pid(lab, "controller")
    assert old is not None and "controller" in lab.alive
    kill(old)
    wait_until(lambda: "controller" not in lab.alive, 10, "the killed controller's token to go")
    wait_until(lambda: "controller" in lab.alive, 30, "the restarted controller's token")
    new = _node_pid(lab, "controller")
    assert new is not None and new != old
    since = time.time()
    wait_until(lambda: len(seen.commands_since(since)) >= 12, 10, "commands from the new one")
    assert lab.mission("start").state == "entrapping"  # and its queryable answers


def test_sigterm_to_the_daemon_leaves_every_robot_stopped(lab: EmulatedLab, seen: Observer) -> None:
    seen.wait_moving()
    stopping = time.time()
    daemon = _daemon(lab)
    daemon.send_signal(signal.SIGTERM)
    assert daemon.wait(30) == 0
    assert seen.any_moving(stopping - 0.5)  # it was driving when the signal came
    last = seen.truth_since(stopping)[-1]  # the emulator's final truth, after the drivers
    assert last.still(seen.ids, seen.ids), f"wheels at exit: {last.wheel_speeds}"
    assert all(seen.last_state(i).stopped == "driver shut down" for i in seen.ids)
    assert not lab.alive - {"hub"}  # every node gone from the bus
