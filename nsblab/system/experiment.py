"""One script, three places: ``nsblab.Experiment(lab).run(mission, where=…)``.

``where`` says what runs the mission:

* ``"offline"``: the simulated world, faster than real time (what ``nsblab sim`` runs);
* ``"emulated"``: an emulated lab (emulator, virtual cameras, vision, driver, controller as
  processes over Zenoh, as ``nsblab demo`` starts), for as long as the mission takes in real
  time; the trace holds the emulator's true world;
* ``"lab"``: the lab that is running (``nsblab run`` on this machine, or the lab file's
  endpoints), through its controller's mission queryable; the trace holds the poses the cameras
  saw. Its controller runs the mission of *its* lab file, so the mission given here must have
  the same phases (checked against the controller's reply; the bus cannot load code).

Every run returns a ``RunResult``: the trace (``experiments.trace.Trace`` keys, the same dtype
kinds and per-row shapes in all three places), the summary (``experiments.metrics.run_summary``:
the metrics, ``phases``, ``mission_events``, ``notes``, ``loop``, … — one schema in every place,
``nsblab sim`` and ``nsblab demo`` included, docs/summary.md), the mission's events and the
output folder. By nature t is k·T offline and the telemetry's stamps live, and live speeds are
the emulator's truth or the drivers'.

A mission is a mapping of mission fields (``target_start``, ``waypoints``, ``phases``, …), a
YAML file of one (or of a ``mission:`` section), or None for the lab file's own; it replaces the
lab file's mission whole. A relative task file (``type: my_task.py:Class``) is relative to the
file that names it (the lab file, the mission file; the lab file for a mapping) and made
absolute when that file is read, so the copy of the lab file a live run writes into its run
folder names the same files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import yaml

from nsblab.bus.messages import MissionCommand, MissionState
from nsblab.config.loader import (
    absolute_phase_task_paths,
    deep_merge,
    read_lab_file,
    read_mission_file,
    resolve_config_path,
    validate_config,
)
from nsblab.config.schema import Lab
from nsblab.errors import UserError
from nsblab.experiments import offline
from nsblab.experiments.figures import write_figures
from nsblab.experiments.metrics import run_config, run_summary
from nsblab.experiments.trace import Trace, save_trace

if TYPE_CHECKING:  # imported by live runs only (_live)
    from nsblab.experiments.live import LiveRecorder

Where = Literal["offline", "emulated", "lab"]
PLACES: tuple[str, ...] = ("offline", "emulated", "lab")
POLL_S = 0.25  # how often a live run asks the controller for the mission state


@dataclasses.dataclass
class RunResult:
    """What one run gives back, alike in the three places."""

    where: str
    trace: Trace
    summary: dict[str, Any]
    events: list[tuple[float | None, str]]
    out: Path | None


class Experiment:
    """A lab (a lab file's path, a built-in name or a ``Lab``'s source data) to run missions in.

    ``overrides`` are deep-merged into the lab file as ``load_config`` does."""

    def __init__(self, lab: str | Path = "paper", overrides: dict[str, Any] | None = None) -> None:
        self.source = resolve_config_path(lab)
        # Task files made absolute here, so the copy a live run writes finds the same ones.
        data = read_lab_file(self.source)
        self.data = deep_merge(data, overrides or {})
        self.lab = self._validate(self.data)

    def _validate(self, data: dict[str, Any], sources: dict[str, str] | None = None) -> Lab:
        return validate_config(
            data, source=self.source.name, base_dir=self.source.parent, sources=sources
        )

    def with_mission(self, mission: str | Path | dict[str, Any] | None) -> tuple[Lab, dict]:
        """The lab with ``mission`` in place of its own, and the lab file's data for it.

        A mission file's relative task files are relative to it; a mapping's, to the lab
        file."""
        if mission is None:
            return self.lab, self.data
        if isinstance(mission, dict):
            spec = absolute_phase_task_paths(dict(mission), self.source.parent)
            sources = None
        else:
            spec = read_mission_file(Path(mission))
            sources = {"mission": Path(mission).name}
        data = {**self.data, "mission": spec}
        return self._validate(data, sources), data

    def run(
        self,
        mission: str | Path | dict[str, Any] | None = None,
        *,
        where: Where = "offline",
        duration_s: float | None = None,
        out: Path | None = None,
        stop_when_done: float | None = None,
        seed: int | None = None,
        method: str | None = None,
        space: str | None = None,
        projection: str | None = None,
        figures: bool = False,
    ) -> RunResult:
        """Run ``mission`` ``where`` for ``duration_s`` (default mission.duration_s), or until
        ``stop_when_done`` s after its last phase was entered; write summary.json and trace.npz
        (and the figures if asked) to ``out`` if given. Without ``out`` a live run keeps its
        lab file, links and node logs in a temporary folder, removed after the run even when it
        fails."""
        if where not in PLACES:
            raise UserError(f"unknown place {where!r}; valid: {', '.join(PLACES)}")
        if stop_when_done is not None and not stop_when_done >= 0:
            raise UserError(f"stop_when_done must be >= 0 s, got {stop_when_done}")
        lab, data = self.with_mission(mission)
        duration = lab.mission.duration_s if duration_s is None else float(duration_s)
        if not (math.isfinite(duration) and duration > 0):
            raise UserError(f"duration_s must be a positive number of seconds, got {duration_s}")
        choices = {"method": method, "space": space, "projection": projection}
        name = mission_name(mission)
        if where == "offline":
            trace, summary, events = _offline(lab, name, duration, stop_when_done, seed, choices)
        else:
            if seed is not None or any(choices.values()):
                raise UserError(f"seed, method, space, projection: offline choices, not {where}")
            with _run_folder(out) as run_dir:
                trace, events, loop = _live(where, lab, data, run_dir, duration, stop_when_done)
            config = run_config(lab, where, mission=name, duration_s=duration)
            summary = run_summary(trace, lab, config, events=events, loop=loop)
        result = RunResult(where, trace, summary, events, Path(out) if out is not None else None)
        if out is not None:
            write_result(result, Path(out), figures)
        return result


@contextlib.contextmanager
def _run_folder(out: Path | None) -> Iterator[Path]:
    """``out``, or a temporary folder removed after the run, whether it succeeded or not."""
    if out is not None:
        yield Path(out)
        return
    with tempfile.TemporaryDirectory(prefix="nsblab-run-", ignore_cleanup_errors=True) as tmp:
        yield Path(tmp)


def mission_name(mission: str | Path | dict[str, Any] | None) -> str | None:
    """The summary's name of a mission: a file's stem, "the mission given" for a mapping, None
    for the lab file's own (``metrics.run_config`` names the paper's escort by its content)."""
    if mission is None:
        return None
    return "the mission given" if isinstance(mission, dict) else Path(mission).stem


# --- the three places -------------------------------------------------------------------------


def _offline(
    lab: Lab, name: str | None, duration: float, stop: float | None, seed: int | None, choices: dict
) -> tuple[Trace, dict[str, Any], list[tuple[float | None, str]]]:
    setup = offline.prepare(
        lab, seed=seed, duration_s=duration, config_source=lab.lab, mission=name, **choices
    )
    result = offline.simulate(setup, stop_when_done=stop)
    return result.trace, result.summary, result.mission_events


def _live(
    where: str, lab: Lab, data: dict, run_dir: Path, duration: float, stop: float | None
) -> tuple[Trace, list[tuple[float | None, str]], dict[str, Any]]:
    from nsblab.bus.address import reach_overrides
    from nsblab.bus.session import Bus
    from nsblab.experiments.live import LiveRecorder
    from nsblab.system.lab import EmulatedLab

    run_dir.mkdir(parents=True, exist_ok=True)
    if where == "emulated":
        source = run_dir / "experiment-lab.yaml"
        source.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
        with EmulatedLab(run_dir / "emulated", source) as emulated:
            events = _drive(emulated.mission, lab, duration, stop)
            return _recorded(emulated.recorder, where), events, emulated.recorder.loop_figures()
    with Bus(lab, f"experiment-{id(lab):x}", announce=False, **reach_overrides(lab)) as bus:
        recorder = LiveRecorder(lab, bus, source="vision")
        if not bus.wait_queryable(bus.keys.mission, 5.0):
            raise UserError(f"no controller of lab {lab.lab!r} answered within 5 s")

        def ask(action: str, **fields: Any) -> MissionState:
            command = MissionCommand(action=action, by="experiment", stamp=time.time(), **fields)
            return bus.request(bus.keys.mission, command, MissionState, timeout_s=5.0)

        events = _drive(ask, lab, duration, stop)
        return _recorded(recorder, where), events, recorder.loop_figures()


def _recorded(recorder: LiveRecorder, where: str) -> Trace:
    """The live run's trace; a run in which no control cycle ran is a UserError saying so."""
    try:
        return recorder.trace()
    except ValueError as error:  # no row: the poses came too late or never (see nodes.log)
        raise UserError(f"{where} run: {error} (the poses arrived late or never)") from None


def _drive(
    ask: Callable[..., MissionState], lab: Lab, duration: float, stop: float | None
) -> list[tuple[float | None, str]]:
    """Start the mission, follow it until done (+ ``stop``) or ``duration``, stop it."""
    names = [p.name for p in lab.mission.phase_list()]
    first = ask("state")
    if first.phases and first.phases != names:
        raise UserError(
            f"the running controller's mission has phases {first.phases}, not {names}: "
            "put this mission in the lab file it runs"
        )
    started = ask("start")
    if not started.accepted:
        raise UserError(f"mission start refused: {started.detail}")
    t0 = time.monotonic()
    events: list[tuple[float | None, str]] = [(0.0, "start")]
    state, done_at = started.state, None
    try:
        while (now := time.monotonic() - t0) < duration:
            reply = ask("state")
            if reply.state != state:
                state = reply.state
                events.append((round(now, 3), f"phase {state}"))
            if reply.phase_index == len(names) - 1 and done_at is None:
                done_at = now
            if reply.state == "stopped" or (
                stop is not None and done_at is not None and now - done_at >= stop
            ):
                break
            time.sleep(POLL_S)
    finally:
        ask("stop")
    events.append((round(time.monotonic() - t0, 3), "stop"))
    return events


def write_result(result: RunResult, out: Path, figures: bool) -> list[Path]:
    """summary.json and trace.npz (and the figures) of a run into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "summary.json", out / "trace.npz"]
    paths[0].write_text(json.dumps(result.summary, indent=2, allow_nan=False) + "\n", "utf-8")
    save_trace(result.trace, paths[1])
    if figures:
        paths += write_figures(result.trace, out)
    return paths
