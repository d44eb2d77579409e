"""The emulated Khepera II firmware of one robot: what each request does to the shared World.

The firmware owns the per-robot state the World does not model (LEDs, PID gains, the J
profile, the motion mode) and turns request lines into replies. It never raises on input: a line
the codec refuses gets the protocol's error reply and changes nothing.

Modelling choices (the real controller is not documented in our sources):
- Speed mode (D): the wheels follow the command at once (ideal speed loop); the World clamps them
  to the robot's physical limit. E reports the *measured* speed, so a saturated wheel reads less
  than was asked. The A gains are stored but do not shape the response.
- Position mode (C): a trapezoidal profile per wheel (J: top speed v in pulses/10 ms and
  acceleration a in (pulses/256)/(10 ms)², i.e. v·100 pulses/s and a·10⁴/256 pulses/s²), tracked
  every ``TICK_S`` by a dead-beat position loop; the F gains are stored only.
- Raw PWM (P): open loop, no load: speed ≈ pwm/255 · 127 pulses/10 ms.
- T (turret pass-through): no turret is fitted, so it gets ``PROTOCOL_ERROR``.
- R, W (a byte on the extension bus): a 256-byte register file per robot, zero at power-up;
  ``W,value,address`` stores, ``R,address`` reads back.
- Like the real firmware there is no watchdog: a speed holds until the next command.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from nsblab.config.schema import Robot
from nsblab.khepera import protocol as kp
from nsblab.khepera.units import wrap_int32
from nsblab.sim_backend.world import World

TICK_S = 0.01  # period of the firmware's motion controller
BIOS_VERSION, PROTOCOL_VERSION = "5.02", "5.01"  # B reply (uncertain for the Khepera II)
DEFAULT_SPEED_PID = (3800, 800, 100)
DEFAULT_POSITION_PID = (3000, 20, 4000)
DEFAULT_PROFILE = (20, 64, 20, 64)  # J: max_left, acc_left, max_right, acc_right
# A/D channels (uncertain assignment): 0–4 free inputs near 0 V, 5 the battery through a ÷2
# divider (7.2 V NiMH pack → 3.6 V → 900 of 1023).
AD_LEVELS = (4, 4, 4, 4, 4, 900)
AD_NOISE = 2.0
AMBIENT_LEVEL = 420.0  # an evenly lit lab (~500 dark, ~50 bright); sensor noise below
AMBIENT_NOISE = 4.0
ON_TARGET_PULSES = 0.5


def trapezoid(distance: float, v_max: float, acc: float, tau: float) -> float:
    """Signed travel at time τ ≥ 0 of a trapezoidal move of ``distance`` (pulses, pulses/s, s).

    Accelerate at a to v (or to √(|d| a) for a short move), cruise, decelerate at a:
    t_a = v/a, T = 2 t_a + (|d| − v²/a)/v.
    """
    d = abs(distance)
    if d == 0 or v_max <= 0 or acc <= 0 or tau <= 0:
        return 0.0
    v = min(v_max, math.sqrt(d * acc))
    t_a = v / acc
    total = 2 * t_a + (d - v * t_a) / v
    if tau >= total:
        s = d
    elif tau < t_a:
        s = 0.5 * acc * tau**2
    elif tau < total - t_a:
        s = 0.5 * v * t_a + v * (tau - t_a)
    else:
        s = d - 0.5 * acc * (total - tau) ** 2
    return math.copysign(s, distance)


@dataclass
class Move:
    """A C move of both wheels: counter positions at the start (pulses) and the targets."""

    t0: float
    start: np.ndarray
    target: np.ndarray  # unwrapped counter positions, centred in the target pulse
    v_max: np.ndarray  # pulses/s
    acc: np.ndarray  # pulses/s²

    def reference(self, t: float) -> np.ndarray:
        return self.start + np.array(
            [
                trapezoid(self.target[k] - self.start[k], self.v_max[k], self.acc[k], t - self.t0)
                for k in range(2)
            ]
        )


@dataclass
class FirmwareState:
    """What the firmware remembers besides the World: reset by a reboot."""

    mode: int = kp.MODE_SPEED
    commanded: tuple[float, float] = (0.0, 0.0)  # speed asked for (pulses / 10 ms)
    leds: list[int] = field(default_factory=lambda: [0, 0])
    speed_pid: tuple[int, int, int] = DEFAULT_SPEED_PID
    position_pid: tuple[int, int, int] = DEFAULT_POSITION_PID
    profile: tuple[int, int, int, int] = DEFAULT_PROFILE
    pwm: tuple[int, int] = (0, 0)
    move: Move | None = None
    registers: bytearray = field(default_factory=lambda: bytearray(kp.BYTE_MAX + 1))


class Firmware:
    """One robot's firmware acting on robot ``index`` of a shared World.

    The caller holds the World's lock and has advanced the World to ``now`` (s, World time)
    before calling ``handle`` or ``tick``.
    """

    def __init__(self, world: World, index: int, rng: random.Random) -> None:
        self.world = world
        self.index = index
        self.robot: Robot = world.robots[index]
        self.rng = rng
        self.state = FirmwareState()
        self._handlers: dict[str, Callable[[tuple[int, ...], float], tuple]] = {
            "A": self._set_speed_pid, "B": self._version, "C": self._move_to,
            "D": self._set_speed, "E": self._read_speed, "F": self._set_position_pid,
            "G": self._set_counters, "H": self._read_counters, "I": self._read_ad,
            "J": self._set_profile, "K": self._status, "L": self._led,
            "N": self._proximity, "O": self._ambient, "P": self._set_pwm, "R": self._read_byte,
            "T": self._turret, "W": self._write_byte,
        }  # fmt: skip

    # --- requests ---------------------------------------------------------------------------

    def handle(self, line: bytes, now: float) -> tuple[kp.Request | None, bytes]:
        """Parse and execute one request line; the request applied (or None) and the reply."""
        try:
            request = kp.parse_request(line)
            values = self._handlers[request.cmd](request.args, now)
        except kp.RequestError as exc:
            return None, exc.reply
        return request, kp.format_reply(request.cmd, *values)

    def _set_speed_pid(self, args: tuple[int, ...], now: float) -> tuple:
        self.state.speed_pid = (args[0], args[1], args[2])
        return ()

    def _set_position_pid(self, args: tuple[int, ...], now: float) -> tuple:
        self.state.position_pid = (args[0], args[1], args[2])
        return ()

    def _version(self, args: tuple[int, ...], now: float) -> tuple:
        return BIOS_VERSION, PROTOCOL_VERSION

    def _set_speed(self, args: tuple[int, ...], now: float) -> tuple:
        self.state.mode, self.state.move = kp.MODE_SPEED, None
        self.state.commanded = (float(args[0]), float(args[1]))
        self.world.set_wheel_units(self.index, args[0], args[1])
        return ()

    def _read_speed(self, args: tuple[int, ...], now: float) -> tuple:
        return tuple(int(v) for v in self._measured_speed())

    def _set_counters(self, args: tuple[int, ...], now: float) -> tuple:
        self.world.set_encoders(self.index, args[0], args[1])
        return ()

    def _read_counters(self, args: tuple[int, ...], now: float) -> tuple:
        return self.world.encoders(self.index)

    def _read_ad(self, args: tuple[int, ...], now: float) -> tuple:
        level = AD_LEVELS[args[0]] + self.rng.gauss(0.0, AD_NOISE)
        return (min(max(round(level), 0), kp.AD_MAX),)

    def _set_profile(self, args: tuple[int, ...], now: float) -> tuple:
        self.state.profile = (args[0], args[1], args[2], args[3])
        return ()

    def _move_to(self, args: tuple[int, ...], now: float) -> tuple:
        """Start a C move toward absolute counter values, the short way round the 32-bit wrap."""
        position = self.world.encoder_positions(self.index).copy()
        counters = self.world.encoders(self.index)
        target = np.array(
            [np.floor(position[k]) + wrap_int32(args[k] - counters[k]) + 0.5 for k in range(2)]
        )
        max_l, acc_l, max_r, acc_r = self.state.profile
        v_max = np.array([max_l, max_r]) / 0.01  # pulses / 10 ms → pulses / s
        acc = np.array([acc_l, acc_r]) / 256.0 / 0.01**2  # (pulses/256) / (10 ms)² → pulses / s²
        self.state.mode = kp.MODE_POSITION
        self.state.move = Move(now, position, target, v_max, acc)
        self.tick(now)
        return ()

    def _status(self, args: tuple[int, ...], now: float) -> tuple:
        """K: per wheel (on target, mode, error): position error in C mode, else speed error."""
        if self.state.move is not None:
            errors = self.state.move.target - self.world.encoder_positions(self.index)
            on = np.abs(errors) <= ON_TARGET_PULSES
            errors = np.trunc(errors)
        else:
            errors = np.rint(np.array(self.state.commanded) - self._measured_speed())
            on = errors == 0
        mode = self.state.mode
        return (int(on[0]), mode, int(errors[0]), int(on[1]), mode, int(errors[1]))

    def _led(self, args: tuple[int, ...], now: float) -> tuple:
        led, action = args
        self.state.leds[led] = 1 - self.state.leds[led] if action == 2 else action
        return ()

    def _proximity(self, args: tuple[int, ...], now: float) -> tuple:
        return tuple(self.world.proximity(self.index, self.robot.emulation.ir_noise))

    def _ambient(self, args: tuple[int, ...], now: float) -> tuple:
        return tuple(
            min(max(round(AMBIENT_LEVEL + self.rng.gauss(0.0, AMBIENT_NOISE)), 0), kp.AD_MAX)
            for _ in range(8)
        )

    def _set_pwm(self, args: tuple[int, ...], now: float) -> tuple:
        self.state.mode, self.state.move = kp.MODE_PWM, None
        self.state.pwm = (args[0], args[1])
        rates = (args[0] / 255 * 127, args[1] / 255 * 127)
        self.state.commanded = rates
        self.world.set_wheel_rates(self.index, *rates)
        return ()

    def _read_byte(self, args: tuple[int, ...], now: float) -> tuple:
        return (self.state.registers[args[0]],)

    def _write_byte(self, args: tuple[int, ...], now: float) -> tuple:
        value, address = args
        self.state.registers[address] = value
        return ()

    def _turret(self, args: tuple[int, ...], now: float) -> tuple:
        raise kp.RequestError("no extension turret fitted", b"T", kp.PROTOCOL_ERROR)

    # --- the motion controller --------------------------------------------------------------

    def tick(self, now: float) -> None:
        """Position mode: speeds that bring each wheel onto the profile at ``now + TICK_S``.

        rate = (ref(t + Δt) − position) / Δt (dead-beat); after the profile ends the same law
        with half the gain settles the last fraction of a pulse even if ticks come late.
        """
        move = self.state.move
        if move is None:
            return
        position = self.world.encoder_positions(self.index)
        reference = move.reference(now + TICK_S)
        gain = 1.0 if np.any(reference != move.target) else 0.5
        error = reference - position
        error[np.abs(move.target - position) <= ON_TARGET_PULSES / 2] = 0.0
        rim_speed = gain * error * self.robot.encoder_m_per_pulse / TICK_S  # m/s
        units = rim_speed / self.robot.speed_unit_m_s
        self.state.commanded = (float(units[0]), float(units[1]))
        self.world.set_wheel_rates(self.index, units[0], units[1])

    def _measured_speed(self) -> np.ndarray:
        return np.rint(self.world.wheel_speeds[self.index] / self.robot.speed_unit_m_s)

    def reboot(self) -> None:
        """Power cycle: motors off, counters zero, every setting back to its default."""
        self.state = FirmwareState()
        self.world.set_wheel_units(self.index, 0, 0)
        self.world.set_encoders(self.index, 0, 0)
