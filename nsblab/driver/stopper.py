"""Stop robots through their links, from outside any driver: what a supervisor does at once when
a driver died without stopping its robots.

The Khepera firmware has no watchdog, so a driver killed with SIGKILL leaves its robots at their
last speed. The kernel closes the dead driver's ports with it, so the supervisor can open each
link itself and send ``D,0,0`` until the robot confirms it, all robots at once, well before the
driver is restarted. Nothing but the stop is sent: no version check, no odometry.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor

from nsblab.config.schema import Lab
from nsblab.driver.link import Link, LinkError
from nsblab.khepera import protocol

STOP_BUDGET_S = 0.25  # every robot of a dead driver at 0 well inside 0.3 s of its death
REPLY_WAIT_S = 0.05


def stop_robot(url: str, name: str, budget_s: float = STOP_BUDGET_S) -> bool:
    """Send ``D,0,0`` on ``url`` until a ``d`` reply confirms it or ``budget_s`` runs out."""
    deadline = time.monotonic() + budget_s
    request = protocol.encode_request("D", 0, 0)
    link = Link(url, name=name)
    try:
        while time.monotonic() < deadline:
            try:
                if not link.is_open:
                    link.open()
                    link.flush_input()
                link.write(request)
                if _confirmed(link, min(deadline, time.monotonic() + REPLY_WAIT_S)):
                    return True
            except LinkError:
                link.close()  # the port may still be held for a moment: try again
                time.sleep(0.01)
        return False
    finally:
        link.close()


def _confirmed(link: Link, deadline: float) -> bool:
    while (line := link.read_line(deadline)) is not None:
        try:
            protocol.parse_reply("D", line)
            return True
        except protocol.ProtocolError:
            continue  # a stale reply or a banner: keep reading until the deadline
    return False


def stop_robots(lab: Lab, robot_ids: Iterable[int]) -> dict[int, bool]:
    """Stop every robot of ``robot_ids`` concurrently; robot id → whether it confirmed."""
    robots = [lab.robot(i) for i in robot_ids]
    if not robots:
        return {}
    with ThreadPoolExecutor(len(robots), "stopper") as pool:
        done = {r.id: pool.submit(stop_robot, r.link, f"robot {r.id}") for r in robots}
        return {robot_id: future.result() for robot_id, future in done.items()}
