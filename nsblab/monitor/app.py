"""The live terminal monitor (textual): the model's snapshot redrawn every ``REFRESH_S``.

Keys: ``e``/space e-stop, ``r`` reset it, ``p`` pause/resume, ``s`` start the mission, Enter on a
robot's row its detail view (Escape closes it), ``q`` quit. Operator acts go out from worker
threads, so a controller that does not answer never freezes the screen.
"""

from __future__ import annotations

from typing import ClassVar

from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.screen import ModalScreen
from textual.widgets import DataTable, Footer, Label, Sparkline, Static

from nsblab.bus.connection import BusError
from nsblab.monitor.client import MonitorClient
from nsblab.monitor.model import Snapshot
from nsblab.monitor.render import (
    ROBOT_COLUMNS,
    alerts_text,
    controller_summary,
    header_text,
    robot_cells,
    robot_detail,
    tasks_table,
    vision_table,
)

REFRESH_S = 0.25


class RobotDetail(ModalScreen[None]):
    """One robot: pose, commands, odometry, link, IR bars and a speed history plot."""

    BINDINGS: ClassVar = [Binding("escape,enter,q", "dismiss", "close")]
    DEFAULT_CSS = """
    RobotDetail { align: center middle; }
    #detail-box { width: 80; height: auto; border: round $accent; padding: 0 1; }
    #speed { height: 3; }
    """

    def __init__(self, app_: MonitorApp, robot_id: int) -> None:
        super().__init__()
        self._monitor = app_
        self.robot_id = robot_id

    def compose(self) -> ComposeResult:
        with Vertical(id="detail-box"):
            yield Static(id="detail")
            yield Label("speed ‖ṗ‖ from successive poses (m/s)")
            yield Sparkline([], id="speed")

    def on_mount(self) -> None:
        # Held, not queried per tick: a tick may come while the screen is being taken down.
        self._detail = self.query_one("#detail", Static)
        self._speed = self.query_one("#speed", Sparkline)
        self.redraw(self._monitor.snapshot)
        self.set_interval(REFRESH_S, lambda: self.redraw(self._monitor.snapshot))

    def redraw(self, snapshot: Snapshot | None) -> None:
        if snapshot is None:
            return
        robot = snapshot.robot(self.robot_id)
        self._detail.update(robot_detail(robot, snapshot.header))
        self._speed.data = robot.speed_history


class MonitorApp(App[None]):
    """The dashboard of one lab, fed by a :class:`MonitorClient`."""

    TITLE = "nsblab monitor"
    BINDINGS: ClassVar = [
        Binding("e,space", "estop", "e-stop"),
        Binding("r", "reset", "reset e-stop"),
        Binding("p", "pause", "pause/resume"),
        Binding("s", "start", "start"),
        Binding("q", "quit", "quit"),
    ]
    CSS = """
    #header { height: auto; }  /* a second line: the lab's CPU, once two stats rounds are in */
    #robots { height: auto; max-height: 14; }
    #middle { height: auto; }
    #vision { width: 40; }
    #controller { width: 1fr; height: auto; }
    .plot { height: 1; }
    .plot Label { width: 14; }
    .plot Sparkline { width: 1fr; }
    #alerts { height: auto; min-height: 3; border: round $warning; }
    """

    def __init__(self, client: MonitorClient) -> None:
        super().__init__()
        self.client = client
        self.snapshot: Snapshot | None = None

    def compose(self) -> ComposeResult:
        yield Static(id="header")
        yield DataTable(id="robots", cursor_type="row", zebra_stripes=True)
        with Horizontal(id="middle"):
            yield Static(id="vision")
            with Vertical(id="controller"):
                yield Static(id="summary")
                with Horizontal(classes="plot"):
                    yield Label("cycle ms")
                    yield Sparkline([], id="cycle")
                with Horizontal(classes="plot"):
                    yield Label("β")
                    yield Sparkline([], id="beta")
                yield Static(id="tasks")
        with VerticalScroll(id="alerts"):
            yield Static(id="alert-lines")
        yield Footer()

    def on_mount(self) -> None:
        # Held, not queried per tick: a tick may come while the app is being taken down.
        self._table = self.query_one("#robots", DataTable)
        self._statics = {
            name: self.query_one(f"#{name}", Static)
            for name in ("header", "vision", "summary", "tasks", "alert-lines")
        }
        self._cycle = self.query_one("#cycle", Sparkline)
        self._beta = self.query_one("#beta", Sparkline)
        for name in ROBOT_COLUMNS:
            self._table.add_column(name, key=name)
        for robot in self.client.lab.robots:
            self._table.add_row(*[""] * len(ROBOT_COLUMNS), key=str(robot.id))
        self.query_one("#alerts").border_title = "alerts"
        self.redraw()
        self.set_interval(REFRESH_S, self.redraw)

    def redraw(self) -> None:
        """Take a snapshot and update every widget from it."""
        snapshot = self.client.model.snapshot()
        self.snapshot = snapshot
        for robot in snapshot.robots:
            for name, cell in zip(ROBOT_COLUMNS, robot_cells(robot, snapshot.header), strict=True):
                self._table.update_cell(str(robot.id), name, cell, update_width=True)
        views = {
            "header": header_text(snapshot.header),
            "vision": vision_table(snapshot),
            "summary": controller_summary(snapshot),
            "tasks": tasks_table(snapshot),
            "alert-lines": alerts_text(snapshot.alerts),
        }
        for name, view in views.items():
            self._statics[name].update(view)
        self._cycle.data = snapshot.controller.cycle_history_ms
        self._beta.data = snapshot.controller.beta_history

    # --- operator acts ----------------------------------------------------------------------

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        self.push_screen(RobotDetail(self, int(str(event.row_key.value))))

    def action_estop(self) -> None:
        self.run_worker(lambda: self._estop(True), thread=True, group="estop")

    def action_reset(self) -> None:
        self.run_worker(lambda: self._estop(False), thread=True, group="estop")

    def action_pause(self) -> None:
        paused = self.snapshot is not None and self.snapshot.header.paused
        self._mission("resume" if paused else "pause")

    def action_start(self) -> None:
        self._mission("start")

    def _estop(self, engaged: bool) -> None:
        what = "e-stop engaged" if engaged else "e-stop reset"
        if self.client.estop(engaged, reason="from the monitor"):
            severity = "warning" if engaged else "information"
            self.call_from_thread(self.notify, what, severity=severity)
        else:
            self.call_from_thread(
                self.notify, f"{what}, but no driver is listening", severity="error"
            )

    def _mission(self, action: str) -> None:
        def ask() -> None:
            try:
                reply = self.client.mission(action)
            except BusError as exc:
                self.call_from_thread(self.notify, f"{action}: {exc}", severity="error")
                return
            verdict = "accepted" if reply.accepted else f"refused: {reply.detail}"
            self.call_from_thread(self.notify, f"{action} {verdict} ({reply.state})")

        self.run_worker(ask, thread=True, group="mission")
