"""``nsblab replay``: republish a recording on Zenoh at its recorded timing (or faster).

Message j (log time τ_j, first τ_0) is published at wall time w_0 + (τ_j − τ_0) / speed, on the
key it was recorded on. A message that falls behind schedule (a slow subscriber, a loaded
machine) goes at once and later ones keep their own slots: the replay never drifts, it only
catches up.

By default every Unix stamp in a message is mapped the same way, t ↦ u_0 + (t − τ_0) / speed
(u_0 the lap's start on the Unix clock): the replay looks live, so a monitor shows fresh poses
and a controller does not refuse them as stale. ``restamp=False`` (``--keep-stamps``) sends the
bytes exactly as they were on the wire (camera records become binary frames again).

Safety: robot commands (``robot/*/cmd``) and e-stops (``control/estop``) are **not** republished
unless ``include_commands``: replayed into a live lab, old commands would move its robots and an
old e-stop reset would release its e-stop.

To run a controller against a past mission, replay only its inputs (``--topics vision/poses``):
the controller publishes its own telemetry and commands, which the recorded ones would mix with.

With another lab name (``lab_name``), keys ``nsblab/{recorded}/…`` become ``nsblab/{lab_name}/…``
so a monitor or controller configured for that lab sees the replay.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import queue
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from nsblab.bus.address import command_overrides
from nsblab.bus.keys import ROOT
from nsblab.bus.messages import EStop, Message, WheelCommand
from nsblab.bus.session import Bus
from nsblab.config import Lab, load_config
from nsblab.errors import UserError
from nsblab.lifecycle import stop_on_signals
from nsblab.recording.fileformat import (
    NS,
    RecordedMessage,
    Recording,
    RecordingError,
    open_recording,
)

log = logging.getLogger("nsblab.recording")

COMMAND_KINDS = frozenset({WheelCommand.KIND, EStop.KIND})
COMMAND_KEYS = ("robot/*/cmd", "control/estop")
PREFETCH = 256  # messages read and rebuilt ahead of the schedule
LEAD_S = 0.2  # head start of the reader before the first slot
_Item = tuple[str, float, bytes]  # key, monotonic slot, payload


@dataclass
class ReplayStats:
    """What a replay published: per key, laps done, and its worst lateness (s)."""

    published: Counter[str] = field(default_factory=Counter)
    skipped_invalid: int = 0
    laps: int = 0
    max_late_s: float = 0.0

    @property
    def total(self) -> int:
        return sum(self.published.values())


class Replayer:
    """Republishes ``recording`` on ``session`` (see the module docstring)."""

    def __init__(
        self,
        recording: Recording,
        session: zenoh.Session,
        *,
        speed: float = 1.0,
        topics: list[str] | None = None,
        include_commands: bool = False,
        lab_name: str | None = None,
        restamp: bool = True,
    ) -> None:
        if not speed > 0:
            raise UserError(f"--speed must be > 0, got {speed}")
        self.recording = recording
        self.speed = speed
        self.restamp = restamp
        self._session = session
        self._recorded_prefix = f"{ROOT}/{recording.lab_name}/" if recording.lab_name else None
        self._prefix = f"{ROOT}/{lab_name}/" if lab_name and self._recorded_prefix else None
        self.topics = self._select(topics, include_commands)
        self._publishers: dict[str, zenoh.Publisher] = {}

    def _select(self, patterns: list[str] | None, include_commands: bool) -> list[str]:
        """Recorded topics to replay: those ``patterns`` intersect, less commands unless asked."""
        channels = self.recording.channels.values()
        selected = sorted({c.topic for c in channels})
        if patterns:
            exprs = [self._absolute(p) for p in patterns]
            selected = [t for t in selected if _matches(exprs, t)]
            if not selected:
                raise UserError(
                    f"--topics {' '.join(patterns)}: matches none of the recorded keys "
                    f"({', '.join(sorted({c.topic for c in channels}))})"
                )
        if not include_commands:
            commands = {c.topic for c in channels if c.metadata.get("kind") in COMMAND_KINDS}
            command_exprs = [self._absolute(k) for k in COMMAND_KEYS]
            selected = [t for t in selected if t not in commands and not _matches(command_exprs, t)]
        return selected

    def _absolute(self, pattern: str) -> zenoh.KeyExpr:
        if not pattern.startswith(f"{ROOT}/") and self._recorded_prefix:
            pattern = self._recorded_prefix + pattern
        elif not pattern.startswith(f"{ROOT}/"):
            pattern = f"{ROOT}/*/{pattern}"
        try:
            return zenoh.KeyExpr(pattern)
        except zenoh.ZError:
            raise UserError(f"--topics: {pattern!r} is not a Zenoh key expression") from None

    def key(self, topic: str) -> str:
        """The key a recorded topic is published on (its lab name replaced if asked)."""
        if self._prefix and self._recorded_prefix and topic.startswith(self._recorded_prefix):
            return self._prefix + topic[len(self._recorded_prefix) :]
        return topic

    def declare(self) -> None:
        """Declare a publisher per replayed key (blocking, not dropping: a replay is complete)."""
        for topic in self.topics:
            if topic not in self._publishers:
                self._publishers[topic] = self._session.declare_publisher(
                    self.key(topic), congestion_control=zenoh.CongestionControl.BLOCK
                )

    def wait_subscribers(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for any subscriber of a replayed key; True if one matched."""
        self.declare()
        deadline = time.monotonic() + timeout_s
        while not any(p.matching_status.matching for p in self._publishers.values()):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def run(self, stop: threading.Event | None = None, loop: bool = False) -> ReplayStats:
        """Replay once (or until ``stop`` with ``loop``); returns what was published."""
        stop = stop or threading.Event()
        stats = ReplayStats()
        self.declare()
        while not stop.is_set():
            self._lap(stop, stats)
            if stop.is_set():
                break
            stats.laps += 1  # a lap counts once finished
            if not loop:
                break
        return stats

    def _lap(self, stop: threading.Event, stats: ReplayStats) -> None:
        """One pass over the recording; a reader thread reads, re-stamps and rebuilds messages
        ahead, so decompression and encoding never delay a message's slot."""
        if not self.topics:
            return
        ahead: queue.Queue[_Item | BaseException | None] = queue.Queue(PREFETCH)
        done = threading.Event()
        clock = _LapClock(time.monotonic() + LEAD_S, time.time() + LEAD_S, self.speed)
        reader = threading.Thread(target=self._read, args=(ahead, done, clock, stats), daemon=True)
        reader.start()
        try:
            self._publish(ahead, stop, stats)
        finally:
            done.set()
            reader.join()

    def _publish(self, ahead: queue.Queue, stop: threading.Event, stats: ReplayStats) -> None:
        while (item := ahead.get()) is not None:
            if isinstance(item, BaseException):
                raise item
            key, due, payload = item
            if stop.wait(max(due - time.monotonic(), 0.0)):
                return
            self._publishers[key].put(payload)
            stats.published[key] += 1
            stats.max_late_s = max(stats.max_late_s, time.monotonic() - due)

    def _read(
        self, ahead: queue.Queue, done: threading.Event, clock: _LapClock, stats: ReplayStats
    ) -> None:
        def offer(item: _Item | BaseException | None) -> bool:
            while not done.is_set():
                with contextlib.suppress(queue.Full):
                    ahead.put(item, timeout=0.1)
                    return True
            return False

        try:
            for message in self.recording.messages(self.topics):
                due = clock.due(message.log_time)
                try:
                    payload = self._payload(message, clock)
                except (ValueError, KeyError, TypeError) as exc:  # MessageError is a ValueError
                    stats.skipped_invalid += 1
                    log.warning("replay: cannot rebuild a message on %s: %s", message.key, exc)
                    continue
                if not offer((message.key, due, payload)):
                    return
        except RecordingError as exc:
            offer(exc)
            return
        offer(None)

    def _payload(self, message: RecordedMessage, clock: _LapClock) -> bytes:
        if not self.restamp:
            return message.wire_payload()
        return restamp(message.message(), clock.stamp).encode()

    def close(self) -> None:
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._publishers.clear()


class _LapClock:
    """One lap's time map: recorded Unix time τ (first message τ_0) → slot and new stamp.

    slot(τ) = m_0 + (τ − τ_0)/speed on the monotonic clock; stamp(τ) = u_0 + (τ − τ_0)/speed on
    the Unix clock, so re-stamped messages look live and their spacing matches their slots.
    """

    def __init__(self, monotonic_start: float, unix_start: float, speed: float) -> None:
        self.monotonic_start = monotonic_start
        self.unix_start = unix_start
        self.speed = speed
        self.first_s: float | None = None

    def due(self, log_time_ns: int) -> float:
        """The monotonic time of a message's slot (the first message read fixes τ_0)."""
        if self.first_s is None:
            self.first_s = log_time_ns / NS
        return self.monotonic_start + (log_time_ns / NS - self.first_s) / self.speed

    def stamp(self, recorded: float) -> float:
        assert self.first_s is not None
        return self.unix_start + (recorded - self.first_s) / self.speed


def restamp(message: Message, shift: Callable[[float], float]) -> Message:
    """The message with every Unix stamp (``stamp``, ``capture_stamp``, the last command's)
    mapped through ``shift``; an unset stamp (0) stays 0. Durations (cycle, rtt) are kept."""
    update: dict[str, object] = {}
    for name in ("stamp", "capture_stamp"):
        value = getattr(message, name, 0.0)
        if value:
            update[name] = shift(value)
    last = getattr(message, "last_command", None)
    if last is not None and last.stamp:
        update["last_command"] = last.model_copy(update={"stamp": shift(last.stamp)})
    return message.model_copy(update=update)


def _matches(exprs: list[zenoh.KeyExpr], topic: str) -> bool:
    key = zenoh.KeyExpr(topic)
    return any(e.intersects(key) for e in exprs)


def replay_command(args: argparse.Namespace) -> int:
    """``nsblab replay``: the recording on the lab's bus until its end (or Ctrl-C with --loop)."""

    if args.wait < 0:
        raise UserError(f"--wait must be >= 0 s, got {args.wait}")
    with open_recording(args.recording) as recording:
        lab, overrides = _bus_setup(args, recording)
        stop = threading.Event()
        stop_on_signals(stop)
        with Bus(lab, f"replay-{os.getpid()}", **overrides) as bus:
            replayer = Replayer(
                recording,
                bus.session,
                speed=args.speed,
                topics=args.topics,
                include_commands=args.include_commands,
                lab_name=lab.lab,
                restamp=not args.keep_stamps,
            )
            print(_plan(replayer, bus.keys.everything, args.include_commands), file=sys.stderr)
            if not replayer.wait_subscribers(args.wait):
                print(f"no subscriber yet after {args.wait:g} s: replaying anyway", file=sys.stderr)
            try:
                stats = replayer.run(stop, loop=args.loop)
            finally:
                replayer.close()
    print(
        f"replayed {stats.total} messages on {len(stats.published)} keys"
        f" ({stats.laps} lap{'s' if stats.laps != 1 else ''}, at most "
        f"{stats.max_late_s * 1e3:.0f} ms behind schedule)"
    )
    return 0


def _bus_setup(args: argparse.Namespace, recording: Recording) -> tuple[Lab, dict[str, Any]]:
    """The lab to publish as and the session's endpoints.

    With ``--config``: that lab file, reached as every command reaches it (the running lab of
    that name on this machine, else the file's endpoints), ``--connect``/``--listen`` added.
    Without: the recorded lab, whose endpoints belonged to the recorded run — replaced by the
    given ones, or, with none given, reached as its name's running lab.
    """
    if args.config:
        lab = load_config(args.config)
        return lab, command_overrides(lab, args.connect, args.listen)
    if recording.lab is None:
        raise RecordingError(f"{recording.path}: no lab.json in the recording: give --config")
    if args.connect or args.listen:
        endpoints = {"connect": args.connect, "listen": args.listen}
        return recording.lab, {**endpoints, "replace_endpoints": True}
    return recording.lab, command_overrides(recording.lab)


def _plan(replayer: Replayer, everything: str, include_commands: bool) -> str:
    recording = replayer.recording
    line = (
        f"replaying {recording.path} ({recording.message_count} messages over "
        f"{recording.duration_s:.1f} s) at {replayer.speed:g}x: {len(replayer.topics)} keys "
        f"on {everything}"
    )
    if not include_commands:
        line += "; robot commands and e-stops not replayed (--include-commands)"
    return line
