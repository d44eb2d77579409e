"""The realism of one emulated serial link: byte timing, Bluetooth latency and injected faults.

A request takes effect 11 n_req / baud after its first byte arrived (the firmware needs the
whole line), and its reply leaves ``delay`` seconds later:

    delay = 11 n_reply / baud  +  latency  (+ stall_s when a stall strikes)

(11 bits per character: start, 8 data, 2 stop bits; no byte timing when baud = 0), with the
Bluetooth latency uniform in [mean − jitter, mean + jitter] (floored at 0). A dropped reply is
never sent (the command still took effect, as when the radio loses the answer); a corrupted byte
has one random bit flipped. The settings come from ``robot.emulation`` and can be changed at run
time (``LinkModel.update``), so tests inject faults without a config file.
"""

from __future__ import annotations

import random
import threading
from dataclasses import dataclass, fields, replace

from nsblab.config.schema import Emulation

BITS_PER_CHAR = 11
BAUD_RATES = (0, 9600, 19200, 38400, 57600, 115200)
_PROBABILITIES = ("drop_reply", "corrupt_byte", "stall_probability")


@dataclass(frozen=True)
class LinkSettings:
    """Per-link timing and fault rates (probabilities per reply, or per byte for corruption)."""

    baud: int = 0
    latency_mean_s: float = 0.0
    latency_jitter_s: float = 0.0
    drop_reply: float = 0.0
    corrupt_byte: float = 0.0
    stall_probability: float = 0.0
    stall_s: float = 0.0

    @classmethod
    def from_emulation(cls, emulation: Emulation) -> LinkSettings:
        faults = emulation.faults
        return cls(
            baud=emulation.baud,
            latency_mean_s=emulation.latency.mean_s,
            latency_jitter_s=emulation.latency.jitter_s,
            drop_reply=faults.drop_reply,
            corrupt_byte=faults.corrupt_byte,
            stall_probability=faults.stall_probability,
            stall_s=faults.stall_s,
        )

    def validated(self) -> LinkSettings:
        """Self, or ValueError naming the first setting out of range."""
        if self.baud not in BAUD_RATES:
            raise ValueError(f"baud must be one of {BAUD_RATES}, got {self.baud!r}")
        for f in fields(self):
            value = getattr(self, f.name)
            if not value >= 0:
                raise ValueError(f"{f.name} must be >= 0, got {value!r}")
            if f.name in _PROBABILITIES and value > 1:
                raise ValueError(f"{f.name} is a probability, got {value!r}")
        return self


@dataclass(frozen=True)
class ReplyPlan:
    """What becomes of one reply: the bytes sent (None if dropped) and when."""

    data: bytes | None
    delay_s: float
    corrupted_bytes: int = 0
    stalled: bool = False


class LinkModel:
    """Draws the fate of each reply from the link settings with the robot's own RNG."""

    def __init__(self, settings: LinkSettings, rng: random.Random) -> None:
        self._settings = settings.validated()
        self._rng = rng
        self._lock = threading.Lock()

    @property
    def settings(self) -> LinkSettings:
        return self._settings

    def update(self, **changes: float) -> LinkSettings:
        """Change some settings now (e.g. ``drop_reply=0.05``); unknown names are an error."""
        known = {f.name for f in fields(LinkSettings)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise TypeError(f"unknown link setting(s) {unknown}; known: {sorted(known)}")
        with self._lock:
            self._settings = replace(self._settings, **changes).validated()
            return self._settings

    def wire_time(self, n_bytes: int) -> float:
        """Seconds n characters take on the wire at the configured baud rate."""
        baud = self._settings.baud
        return BITS_PER_CHAR * n_bytes / baud if baud else 0.0

    def plan(self, reply: bytes) -> ReplyPlan:
        """Delay, drop, corruption and stall of one reply."""
        with self._lock:
            s, rng = self._settings, self._rng
            latency = s.latency_mean_s
            if s.latency_jitter_s > 0:
                latency += rng.uniform(-s.latency_jitter_s, s.latency_jitter_s)
            stalled = s.stall_probability > 0 and rng.random() < s.stall_probability
            delay = self.wire_time(len(reply)) + max(latency, 0.0)
            delay += s.stall_s if stalled else 0.0
            if s.drop_reply > 0 and rng.random() < s.drop_reply:
                return ReplyPlan(None, delay, 0, stalled)
            data, flipped = self._corrupt(reply, s.corrupt_byte)
            return ReplyPlan(data, delay, flipped, stalled)

    def _corrupt(self, reply: bytes, probability: float) -> tuple[bytes, int]:
        if probability <= 0:
            return reply, 0
        out = bytearray(reply)
        flipped = 0
        for k in range(len(out)):
            if self._rng.random() < probability:
                out[k] ^= 1 << self._rng.randrange(8)
                flipped += 1
        return bytes(out), flipped


@dataclass
class FaultSchedule:
    """The config's timed faults (World seconds since the emulator started), each fired once."""

    disconnect_at_s: float | None
    disconnect_for_s: float
    reboot_at_s: float | None

    @classmethod
    def from_emulation(cls, emulation: Emulation) -> FaultSchedule:
        f = emulation.faults
        return cls(f.disconnect_at_s, f.disconnect_for_s, f.reboot_at_s)

    def due(self, t: float) -> list[str]:
        """The faults whose time has come ("disconnect", "reboot"), removed from the schedule."""
        fired = []
        if self.disconnect_at_s is not None and t >= self.disconnect_at_s:
            self.disconnect_at_s = None
            if self.disconnect_for_s > 0:
                fired.append("disconnect")
        if self.reboot_at_s is not None and t >= self.reboot_at_s:
            self.reboot_at_s = None
            fired.append("reboot")
        return fired
