"""Every way a lab is stopped, crashed or operated, and how long until its robots are stopped.

Each fault is injected into the emulated lab while the robots drive, and judged on the emulator's
true world (``sim/truth``, a sample every 20 ms): the time from the fault to the first sample with
every wheel at 0 (the robot unplugged, for a link loss), and on the process table: after how long
no ``nsblab`` process of the lab is left, for the faults that end the lab. One round is:

- one ``nsblab run`` in a pseudo-terminal of its own, on a lab file without Zenoh endpoints
  (``DaemonLab``, observed by a listening peer meshed with every node): an e-stop published on
  ``control/estop`` (what the monitor sends) and its reset, ``nsblab estop`` typed in another
  shell, ``kill -9`` of the driver, of the controller (and when the restarted one answers a
  mission ``state`` query, with what), of the vision node, the vision node frozen (SIGSTOP, then
  SIGCONT: the pose sets it then sends are stale), a robot's radio link cut for 1 s (``sim/fault``)
  and, last, its terminal closed (SIGHUP);
- a second ``nsblab run``, killed with ``kill -9``;
- ``nsblab demo`` stopped with ``kill`` (SIGTERM), and another with ``kill -9``.

The paths that cannot be injected into the emulated lab (a robot leaving the arena, the host
losing power) are listed with the reason. Goals (issue 9): a killed driver's robots at 0 within
0.3 s; nodes orphaned by a killed daemon or demo stop their robots and exit within 1 s. The
machine is shared and has two cores: the times are pessimistic.

    OMP_NUM_THREADS=1 flock /tmp/nsblab-live.lock python bench/safety.py --doc docs/safety.md
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import platform
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.support.probe

from nsblab.bus.address import lookup
from nsblab.bus.connection import BusError
from nsblab.bus.messages import EStop, MissionCommand, MissionState, SimFault
from nsblab.bus.session import Bus
from nsblab.config import load_config
from nsblab.controller.node import STALE_POSES_S
from nsblab.system.supervisor import nsblab_command
from tests.support.probe import (
    LISTEN_ANY,
    DaemonLab,
    Observer,
    cmdline,
    lab_processes,
    wait_until,
)

NODES = "emulator,vision,controller,driver"
GOALS = ({"x": 0.80, "y": 0.95}, {"x": 0.80, "y": 1.10})  # the target sent back and forth
STILL_WAIT_S = 5.0  # a fault whose robots are not at 0 by then is reported as such
GONE_WAIT_S = 5.0
FROZEN_S = 1.5  # how long the vision node stays stopped
UNPLUGGED_S = 1.0  # how long the radio link is cut
MARKERS = ("<!-- bench/safety.py table -->", "<!-- end -->")


@dataclass
class Row:
    """One path of the table; measured rows collect one figure per round."""

    key: str
    path: str
    stops: str
    goal_s: float | None = None  # for the time to every wheel at 0
    exit_goal_s: float | None = None  # for the time until no process is left
    still_s: list[float | None] = field(default_factory=list)  # None: not at 0 in time
    gone_s: list[float | None] = field(default_factory=list)  # None: processes still there
    runs_on: list[str] = field(default_factory=list)  # what the lab did, when it runs on
    notes: list[str] = field(default_factory=list)
    reason: str = ""  # why it is not measured in emulation


def static_rows() -> list[Row]:
    return [
        Row(
            "geofence",
            "a robot leaves the arena (geofence)",
            "the controller sends it zeros and leaves it out of the team "
            "(`arena.leave_margin_m`, `nsblab/controller/node.py`)",
            reason="the emulator has no fault that puts a robot outside the arena; the "
            "zeros answer the very pose set that shows it outside (tests/controller/"
            "test_controller_node.py::test_a_robot_seen_outside_the_arena_is_held…)",
        ),
        Row(
            "power",
            "power loss of the host",
            "nothing on the host: a Khepera II has no watchdog and keeps its last speed. "
            "Mitigations: a UPS for the host, the radio's range inside a closed arena, "
            "a hand on each robot's power switch",
            reason="nothing on the host is left to stop a robot",
        ),
    ]


# --- observing -----------------------------------------------------------------------------


def mission(bus: Bus, action: str, **fields: object) -> MissionState:
    command = MissionCommand(action=action, by="bench-safety", **fields)
    return bus.request(bus.keys.mission, command, MissionState, timeout_s=5.0)


def moving_now(seen: Observer) -> bool:
    recent = seen.truth_since(time.time() - 0.1)
    return bool(recent) and any(recent[-1].moving(r, seen.ids) for r in seen.ids)


def drive(bus: Bus, seen: Observer, goal: list[int]) -> None:
    """Get the team driving: start, resume or send the target on to the other goal."""
    state = mission(bus, "state").state
    if state in ("waiting", "stopped"):
        mission(bus, "start")
    elif state == "paused":
        mission(bus, "resume")
    elif state == "done":
        goal[0] ^= 1
        mission(bus, "move_target", target=GOALS[goal[0]])
    wait_until(lambda: moving_now(seen), 30, "the team driving")


def still_after(seen: Observer, since: float, robots: list[int] | None = None) -> float | None:
    """Seconds from ``since`` to the first true-world sample with ``robots`` (all) at 0."""
    robots = robots or seen.ids

    def sample() -> object:
        return next((t for t in seen.truth_since(since) if t.still(robots, seen.ids)), None)

    try:
        return wait_until(sample, STILL_WAIT_S, "every wheel at 0").stamp - since
    except TimeoutError:
        return None


def gone_after(marker: str, since: float) -> float | None:
    """Seconds from ``since`` until no ``nsblab`` process of the lab ``marker`` is left."""
    try:
        wait_until(lambda: not lab_processes(marker), GONE_WAIT_S, "no process of the lab")
    except TimeoutError:
        return None
    return time.time() - since


def end_leftovers(marker: str) -> list[str]:
    """Kill (by pid) whatever this bench's lab left running; names what that was."""
    left = []
    for pid in lab_processes(marker):
        argv = cmdline(pid)
        what = argv[argv.index("node") + 1] if "node" in argv[:-1] else "nsblab"
        left.append(f"{what} (pid {pid})")
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    return left


def restarted_after(daemon: DaemonLab, kind: str, old: int, since: float) -> float:
    """Seconds from ``since`` until the daemon has restarted the node ``kind`` (``old`` died)."""
    wait_until(lambda: daemon.node_pid(kind) not in (None, old), 30, f"a restarted {kind}")
    return time.time() - since


# --- one DaemonLab: faults the lab survives ---------------------------------------------------


class Round:
    """The faults of one round against one ``nsblab run``, in order."""

    def __init__(self, daemon: DaemonLab, rows: dict[str, Row]) -> None:
        self.daemon = daemon
        self.bus = daemon.bus
        self.seen = daemon.seen
        self.rows = rows
        self.goal = [0]
        self.estop = self.bus.publisher(self.bus.keys.estop, EStop)

    def drive(self) -> None:
        drive(self.bus, self.seen, self.goal)

    def publish_estop(self, engaged: bool) -> float:
        stamp = time.time()
        self.estop.put(EStop(engaged=engaged, by="bench-safety", stamp=stamp))
        return stamp

    def estop_published(self) -> None:
        row = self.rows["estop"]
        self.drive()
        pressed = self.publish_estop(True)
        row.still_s.append(still_after(self.seen, pressed))
        time.sleep(0.5)
        held = self.seen.truth_since(time.time() - 0.5)
        phases = {t.mission for t in self.seen.telemetry_since(time.time() - 0.5)}
        reported = mission(self.bus, "state").state
        latched = bool(held) and all(t.still(self.seen.ids, self.seen.ids) for t in held)
        reset = self.publish_estop(False)
        wait_until(lambda: self.seen.any_moving(reset), 30, "the team driving after the reset")
        row.runs_on.append("none stopped; driving again after the reset")
        row.notes.append(
            f"held at 0 for 0.5 s: {'yes' if latched else 'NO'}; telemetry read "
            f"{', '.join(sorted(phases)) or 'nothing'}, the mission '{reported}'; driving "
            f"{time.time() - reset:.2f} s "
            "after the reset"
        )

    def estop_command(self) -> None:
        row = self.rows["estop-cli"]
        self.drive()
        typed = time.time()
        result = self.daemon.nsblab("estop")
        took = time.time() - typed
        row.still_s.append(still_after(self.seen, typed))
        row.runs_on.append("none stopped")
        said = (result.stderr.strip().splitlines() or [""])[-1] if result.returncode else ""
        row.notes.append(
            f"exit {result.returncode} after {took:.2f} s (Python start-up and session "
            f"included){f': {said}' if said else ''}"
        )
        reset = self.publish_estop(False)
        wait_until(lambda: self.seen.any_moving(reset), 30, "the team driving after the reset")

    def kill_node(self, kind: str) -> tuple[float, int]:
        self.drive()
        pid = self.daemon.node_pid(kind)
        if pid is None:
            raise RuntimeError(f"no {kind} node under the daemon")
        killed = time.time()
        os.kill(pid, signal.SIGKILL)
        return killed, pid

    def kill_driver(self) -> None:
        row = self.rows["driver"]
        killed, pid = self.kill_node("driver")
        row.still_s.append(still_after(self.seen, killed))
        restarted = restarted_after(self.daemon, "driver", pid, killed)
        row.runs_on.append(f"driver restarted after {restarted:.1f} s")
        wait_until(self.daemon.links_up, 30, "every link up again")

    def kill_controller(self) -> None:
        row = self.rows["controller"]
        before = mission(self.bus, "state")
        killed, pid = self.kill_node("controller")
        row.still_s.append(still_after(self.seen, killed))
        restarted = restarted_after(self.daemon, "controller", pid, killed)
        after = wait_until(self.answer, 30, "the restarted controller's answer")
        row.runs_on.append(f"controller restarted after {restarted:.1f} s")
        row.notes.append(
            f"before: {before.state} ({before.elapsed_s:.1f} s in); the restarted controller "
            f"answered 'state' {time.time() - killed:.1f} s after the kill: {after.state} "
            f"({after.elapsed_s:.1f} s in)"
        )

    def answer(self) -> MissionState | None:
        try:
            return mission(self.bus, "state")
        except BusError:
            return None

    def kill_vision(self) -> None:
        row = self.rows["vision"]
        killed, pid = self.kill_node("vision")
        row.still_s.append(still_after(self.seen, killed))
        restarted = restarted_after(self.daemon, "vision", pid, killed)
        row.runs_on.append(f"vision restarted after {restarted:.1f} s")

    def freeze_vision(self) -> None:
        row = self.rows["frozen"]
        self.drive()
        pid = self.daemon.node_pid("vision")
        if pid is None:
            raise RuntimeError("no vision node under the daemon")
        frozen = time.time()
        os.kill(pid, signal.SIGSTOP)
        try:
            row.still_s.append(still_after(self.seen, frozen))
            time.sleep(max(0.0, frozen + FROZEN_S - time.time()))
        finally:
            woken = time.time()
            os.kill(pid, signal.SIGCONT)
        wait_until(lambda: self.seen.any_moving(woken), 30, "the team driving after SIGCONT")
        stale = [
            c for c in self.seen.commands_since(woken) if c.stamp - c.capture_stamp > STALE_POSES_S
        ]
        driving = [c for c in stale if (c.left, c.right) != (0.0, 0.0)]
        row.runs_on.append("none stopped")
        row.notes.append(
            f"after SIGCONT: {len({c.seq for c in stale})} stale pose sets answered, "
            f"{len(driving)} of their {len(stale)} commands not zero; driving again "
            f"{time.time() - woken:.2f} s after SIGCONT"
        )

    def cut_link(self) -> None:
        lost = self.seen.ids[-1]
        self.drive()
        wait_until(lambda: self.seen.any_moving(time.time() - 0.05, [lost]), 30, f"{lost} moving")
        cut = time.time()
        fault = SimFault(robot=lost, disconnect_for_s=UNPLUGGED_S, by="bench-safety")
        self.bus.request(self.bus.keys.sim_fault, fault, SimFault, timeout_s=5.0)
        still = still_after(self.seen, cut, [lost])
        self.rows["link"].still_s.append(still)
        self.rows["link-back"].still_s.append(None if still is None else still - UNPLUGGED_S)
        others = [i for i in self.seen.ids if i != lost]
        carried_on = self.seen.any_moving(cut + 0.3, others)
        wait_until(self.daemon.links_up, 30, f"robot {lost}'s link up again")
        for key in ("link", "link-back"):
            self.rows[key].runs_on.append("none stopped")
        self.rows["link"].notes.append(
            f"robot {lost} unplugged {UNPLUGGED_S:.0f} s; the other five drove on: "
            f"{'yes' if carried_on else 'NO'}; link up again {time.time() - cut:.1f} s "
            "after the cut"
        )

    def close_terminal(self) -> None:
        row = self.rows["terminal"]
        self.drive()
        closed = time.time()
        self.daemon.terminal.close()
        code = self.daemon.terminal.process.wait(30)
        row.still_s.append(still_after(self.seen, closed))
        row.gone_s.append(gone_after(str(self.daemon.run_dir), closed))
        row.notes.append(f"`nsblab run` exit {code} after {time.time() - closed:.1f} s")


# --- faults that end the lab ---------------------------------------------------------------


def kill_daemon(rows: dict[str, Row], folder: Path) -> None:
    row = rows["daemon"]
    daemon = DaemonLab.start(folder, NODES)
    marker = str(folder)
    try:
        drive(daemon.bus, daemon.seen, [0])
        killed = time.time()
        os.kill(daemon.terminal.process.pid, signal.SIGKILL)
        daemon.terminal.process.wait(5)
        row.still_s.append(still_after(daemon.seen, killed))
        row.gone_s.append(gone_after(marker, killed))
    finally:
        left = end_leftovers(marker)
        if left:
            row.notes.append(f"left after {GONE_WAIT_S:.0f} s (killed by the bench): {left}")
        daemon.terminal.close()
        daemon.bus.close()


def demo_observer() -> tuple[Bus, Observer]:
    """A listening peer of the demo's hub, found through its claim of the lab."""
    lab = load_config("paper")
    claim = wait_until(lambda: lookup(lab.lab), 60, "the demo's claim of its lab")
    bus = Bus(lab, "observer", announce=False, connect=[claim.endpoint], listen=[LISTEN_ANY])
    return bus, Observer(bus)


def stop_demo(rows: dict[str, Row], key: str, sig: int, folder: Path) -> None:
    row = rows[key]
    argv = nsblab_command("demo", "--out", str(folder), "--duration", "60")
    demo = subprocess.Popen(
        argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    bus: Bus | None = None
    try:
        bus, seen = demo_observer()
        seen.wait_moving(60)
        stopped = time.time()
        demo.send_signal(sig)
        code = demo.wait(30)
        row.still_s.append(still_after(seen, stopped))
        row.gone_s.append(gone_after(str(folder), stopped))
        row.notes.append(f"`nsblab demo` exit {code} after {time.time() - stopped:.2f} s")
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait(5)
        left = end_leftovers(str(folder))
        if left:
            row.notes.append(f"left after {GONE_WAIT_S:.0f} s (killed by the bench): {left}")
        if bus is not None:
            bus.close()


# --- the table -----------------------------------------------------------------------------


def measured_rows() -> list[Row]:
    timeout = "the drivers' command timeout (3 periods, 0.21 s) stops every robot"
    orphaned = (
        "each orphaned node sees its supervisor gone (parent-death watch); the drivers stop "
        "their robots, every node exits"
    )
    return [
        Row(
            "estop",
            "e-stop from the monitor (`control/estop`, from the publish)",
            "every driver writes `D,0,0` at once and holds it until the reset; the controller "
            "sends zeros too (latched)",
        ),
        Row(
            "estop-cli",
            "`nsblab estop` against `nsblab run` of a lab file without endpoints (from typing it)",
            "the same message; the command finds the lab by its name alone",
        ),
        Row(
            "driver",
            "`kill -9` of the driver node",
            "the daemon stops the dead driver's robots through their links, at once",
            0.3,
        ),
        Row("controller", "`kill -9` of the controller mid-mission", timeout),
        Row("vision", "`kill -9` of the vision node", f"no poses → no commands → {timeout}"),
        Row(
            "frozen",
            f"vision node frozen (SIGSTOP {FROZEN_S:g} s, then SIGCONT)",
            f"no poses → {timeout}; the stale pose sets after SIGCONT are answered with zeros",
        ),
        Row(
            "link",
            f"a robot's radio link lost for {UNPLUGGED_S:g} s (from the disconnect)",
            "nothing while unplugged (no firmware watchdog: it keeps its speed); the driver's "
            "pending `D,0,0` lands when the link is back; the team carries on without it",
        ),
        Row(
            "link-back",
            "… the same, from the link's return",
            "the driver's client reopens the port until a stop is confirmed",
        ),
        Row(
            "terminal",
            "closing the terminal running `nsblab run` (SIGHUP)",
            "the daemon stops the drivers first (each writes `D,0,0`), then the others",
        ),
        Row("daemon", "`kill -9` of the daemon", orphaned, 1.0, 1.0),
        Row(
            "demo",
            "`kill` (SIGTERM) of `nsblab demo`",
            "as closing the terminal: the drivers first",
        ),
        Row("demo-9", "`kill -9` of `nsblab demo`", orphaned, 1.0, 1.0),
    ]


def seconds(values: list[float | None], goal_s: float | None = None) -> str:
    data = [max(0.0, v) for v in values if v is not None]
    text = (
        f"{data[0]:.2f} s"
        if len(data) == 1
        else f"median {statistics.median(data):.2f} s, max {max(data):.2f} s"
    )
    if goal_s is not None:
        text += f" (goal ≤ {goal_s:g} s{'' if max(data) <= goal_s else ': **missed**'})"
    return text


def still_cell(row: Row) -> str:
    if row.reason:
        return f"not measured ({row.reason})"
    if not row.still_s:
        return "not run"
    missed = row.still_s.count(None)
    if missed:
        return f"**not at 0 within {STILL_WAIT_S:g} s** in {missed} of {len(row.still_s)}"
    return seconds(row.still_s, row.goal_s)


def processes_cell(row: Row) -> str:
    if row.gone_s:
        missed = row.gone_s.count(None)
        if missed:
            return f"**some left after {GONE_WAIT_S:g} s** in {missed} of {len(row.gone_s)}"
        return "none after " + seconds(row.gone_s, row.exit_goal_s)
    if row.runs_on:
        return "; ".join(dict.fromkeys(row.runs_on))
    return "—"


def table(rows: list[Row], rounds: int) -> str:
    lines = [
        "| path | what stops the robot | time to all wheels at 0 | processes left |",
        "|---|---|---|---|",
    ]
    lines += [f"| {r.path} | {r.stops} | {still_cell(r)} | {processes_cell(r)} |" for r in rows]
    notes = [(r, note) for r in rows for note in r.notes]
    if notes:
        lines += ["", "Seen along the way:", ""]
        per_round = rounds > 1
        for row, note in notes:
            lines.append(f"- {row.path}: {note}" if not per_round else f"- {row.path} — {note}")
    return "\n".join(lines)


def stamp(rounds: int, wall_s: float, load: tuple[float, float, float]) -> str:
    model = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ),
        platform.machine(),
    )
    when = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"],
        capture_output=True,
        text=True,
        check=False,
        cwd=Path(__file__).parent,
    ).stdout.strip()
    return (
        f"Measured {when} on {platform.node()} ({os.cpu_count()} cores, {model}; load "
        f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the start), {rounds} round"
        f"{'s' if rounds > 1 else ''} in {wall_s:.0f} s, with `bench/safety.py"
        f"{f' --repeat {rounds}' if rounds > 1 else ''}` at commit {commit or 'unknown'}. "
        "The machine is shared with other "
        "work: the times are pessimistic."
    )


TABLE = re.compile(re.escape(MARKERS[0]) + ".*?" + re.escape(MARKERS[1]), re.S)


def check_doc(path: Path) -> None:
    """Fail before the run, not after it, when ``path`` has nowhere to put the table."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SystemExit(f"bench/safety.py: --doc {path}: {exc.strerror}") from exc
    if not TABLE.search(text):
        raise SystemExit(
            f"bench/safety.py: --doc {path}: no '{MARKERS[0]}' … '{MARKERS[1]}' markers"
        )


def rewrite_doc(path: Path, block: str) -> None:
    """Replace what lies between the marker comments of ``path`` with ``block``."""
    text = path.read_text(encoding="utf-8")
    new = TABLE.sub(lambda _: f"{MARKERS[0]}\n{block}\n{MARKERS[1]}", text, count=1)
    path.write_text(new, encoding="utf-8")


# --- a round -------------------------------------------------------------------------------


def attempt(row: Row, fault: Callable[[], None]) -> None:
    """Run one fault; a fault that goes wrong is reported in its row and the round goes on."""
    try:
        fault()
    except (TimeoutError, BusError, RuntimeError, subprocess.TimeoutExpired) as exc:
        row.notes.append(f"**failed**: {exc}")
        print(f"bench/safety.py: {row.key} failed: {exc}", file=sys.stderr)


def run_round(rows: dict[str, Row], folder: Path) -> None:
    lab_dir = folder / "run"
    lab_dir.mkdir()
    daemon = DaemonLab.start(lab_dir, NODES)
    try:
        one = Round(daemon, rows)
        faults = {
            "estop": one.estop_published,
            "estop-cli": one.estop_command,
            "driver": one.kill_driver,
            "controller": one.kill_controller,
            "vision": one.kill_vision,
            "frozen": one.freeze_vision,
            "link": one.cut_link,
            "terminal": one.close_terminal,
        }
        for key, fault in faults.items():
            print(f"  {key}", file=sys.stderr)
            attempt(rows[key], fault)
    finally:
        daemon.close()
        end_leftovers(str(lab_dir))
    (folder / "daemon").mkdir()
    for key, fault in {
        "daemon": lambda: kill_daemon(rows, folder / "daemon"),
        "demo": lambda: stop_demo(rows, "demo", signal.SIGTERM, folder / "demo"),
        "demo-9": lambda: stop_demo(rows, "demo-9", signal.SIGKILL, folder / "demo-9"),
    }.items():
        print(f"  {key}", file=sys.stderr)
        attempt(rows[key], fault)


def run_rounds(rows: list[Row], rounds: int) -> None:
    by_key = {row.key: row for row in rows}
    for k in range(rounds):
        print(f"round {k + 1} of {rounds}", file=sys.stderr)
        before = {row.key: len(row.notes) for row in rows}
        with tempfile.TemporaryDirectory(prefix="bench-safety-") as tmp:
            run_round(by_key, Path(tmp))
        if rounds > 1:
            for row in rows:
                fresh = row.notes[before[row.key] :]
                row.notes[before[row.key] :] = [f"round {k + 1}: {n}" for n in fresh]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=1, help="rounds of every measured fault")
    parser.add_argument(
        "--doc", type=Path, help="rewrite the table between the marker comments of this file"
    )
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error(f"--repeat: must be >= 1, got {args.repeat}")
    if args.doc is not None:
        check_doc(args.doc)
    rows = measured_rows() + static_rows()
    load = os.getloadavg()
    started = time.monotonic()
    # The labs' claims in a folder of their own: other runs on the machine claim "paper" too.
    with tempfile.TemporaryDirectory(prefix="bench-safety-runtime-") as runtime:
        os.environ.setdefault("NSBLAB_RUNTIME_DIR", runtime)
        run_rounds(rows, args.repeat)
    block = stamp(args.repeat, time.monotonic() - started, load) + "\n\n" + table(rows, args.repeat)
    print(block)
    if args.doc is not None:
        rewrite_doc(args.doc, block)
        print(f"\nwrote the table into {args.doc}", file=sys.stderr)


if __name__ == "__main__":
    main()
