"""The Khepera II ASCII serial protocol: encode and parse both directions, no transport.

Following pyserial's split of protocol and transport, this module only turns values into bytes
and bytes into values; links (pty, TCP, /dev/rfcommN) live elsewhere. The driver uses
``encode_request`` and ``parse_reply``; the emulator uses ``RequestFramer``, ``parse_request`` and
``format_reply``. See ``docs/khepera-protocol.md`` for the command table.

Framing:
    request  ``D,10,-10`` + line end (the driver sends ``\\r``; ``\\n``, ``\\r\\n`` also accepted)
    reply    ``d`` + ``,value`` per value + ``\\r\\n``

Every error raised on bytes from the wire is a ``ProtocolError`` (a ``ValueError``) that carries
the offending line, so a bad line is reported, dropped and counted, never taken for a good one.

Points the public sources disagree on (marked *uncertain* in the protocol notes) are module
constants so they can be changed in one place:
``COMMAND_NOT_FOUND``/``PROTOCOL_ERROR`` (the two error replies), ``MAX_LINE`` (the firmware's
input buffer), the ranges of the PID gains and of the J profile, the K mode codes and the banner.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass

# --- framing constants ----------------------------------------------------------------------

REQUEST_END = b"\r"  # what the driver sends (the emulator also accepts \n and \r\n)
REPLY_END = b"\r\n"
# Unknown command letter (uncertain: one source) and malformed arguments (uncertain).
COMMAND_NOT_FOUND = b"Command not found\r\n"
PROTOCOL_ERROR = b"z,Protocol error\r\n"
# Longest request line accepted, terminator excluded. The firmware's buffer size is not
# documented; 64 bytes holds the longest legal request (J with four 3-digit values, T) easily.
MAX_LINE = 64
# Banner a rebooted robot prints before accepting commands. The real ROM's banner begins
# ``ROM of minirobot KHEPERA`` (K-Team's Khepera II FAQ) and some clients look for exactly that
# text to detect a robot; the rest of the line is ours (uncertain). It starts with an uppercase
# letter and contains no comma, so no ``parse_reply`` ever takes it for a reply.
BANNER_PREFIX = b"ROM of minirobot KHEPERA"
REBOOT_BANNER = BANNER_PREFIX + b" II BIOS 5.02 protocol 5.01 (K-Team S.A.)\r\n"

INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
INT16_MIN, INT16_MAX = -(2**15), 2**15 - 1
AD_MAX = 1023  # 10-bit A/D, IR and ambient readings

# K reply mode codes (uncertain: the sources only say "mode").
MODE_SPEED, MODE_POSITION, MODE_PWM = 0, 1, 2

# The extension bus (R, W): 8-bit addresses and values.
BYTE_MAX = 255

_INT = re.compile(rb"-?[0-9]{1,11}")
_VERSION = re.compile(rb"[0-9A-Za-z._\-]{1,16}")


# --- errors ---------------------------------------------------------------------------------


class ProtocolError(ValueError):
    """Bytes that do not follow the protocol; ``.line`` holds them as received."""

    def __init__(self, message: str, line: bytes | str = b"") -> None:
        self.line = line
        super().__init__(f"{message}: {_show(line)}")


class ReplyError(ProtocolError):
    """A reply with the wrong letter, the wrong number of fields or a bad field."""


class ErrorReply(ReplyError):
    """The robot answered with one of the protocol's error replies (it refused the request)."""


class RequestError(ProtocolError):
    """A request the firmware cannot parse; ``.reply`` is the error reply the robot sends."""

    def __init__(self, message: str, line: bytes | str, reply: bytes) -> None:
        self.reply = reply
        super().__init__(message, line)


class CommandValueError(ValueError):
    """A request the driver must not send (unknown letter, wrong count, value out of range)."""

    def __init__(self, cmd: str, message: str) -> None:
        self.cmd = cmd
        super().__init__(f"command {cmd!r}: {message}")


def _as_bytes(line: bytes | str) -> bytes:
    """Bytes of a line; a str's non-ASCII characters become backslash escapes, never valid."""
    return line.encode("ascii", "backslashreplace") if isinstance(line, str) else bytes(line)


def _show(line: bytes | str) -> str:
    """The line as a short, printable repr for error messages."""
    text = repr(line)
    return text if len(text) <= 80 else text[:77] + "..."


# --- the command table ----------------------------------------------------------------------


@dataclass(frozen=True)
class Field:
    """One integer field of a request or a reply, with its legal range."""

    name: str
    lo: int
    hi: int
    clamp: bool = False  # the firmware clamps an out-of-range request value instead of refusing

    def check(self, value: int) -> bool:
        return self.lo <= value <= self.hi


@dataclass(frozen=True)
class CommandSpec:
    """A command letter: its request arguments and its reply values.

    ``values`` is None for B, whose reply fields are version strings, not integers. ``variadic``
    (T only) means at least one argument/value, each in the range of the first field.
    """

    letter: str
    args: tuple[Field, ...]
    values: tuple[Field, ...] | None
    meaning: str
    variadic: bool = False

    @property
    def n_args(self) -> int:
        return len(self.args)

    @property
    def n_values(self) -> int:
        return 2 if self.values is None else len(self.values)

    @property
    def reply_letter(self) -> str:
        return self.letter.lower()


def _pair(name: str, lo: int, hi: int, clamp: bool = False) -> tuple[Field, Field]:
    return Field(f"{name}_left", lo, hi, clamp), Field(f"{name}_right", lo, hi, clamp)


def _eight(name: str) -> tuple[Field, ...]:
    return tuple(Field(f"{name}{k}", 0, AD_MAX) for k in range(8))


# PID gains: the firmware stores 16-bit values; that they are non-negative is an assumption.
_GAIN = (0, INT16_MAX)
# J profile: max speed in pulses/10 ms, acceleration in (pulses/256)/(10 ms)² (uncertain units).
_J_SPEED, _J_ACC = (0, 127), (1, 255)

COMMANDS: dict[str, CommandSpec] = {
    spec.letter: spec
    for spec in (
        CommandSpec(
            "A",
            (Field("kp", *_GAIN), Field("ki", *_GAIN), Field("kd", *_GAIN)),
            (),
            "speed-controller PID",
        ),
        CommandSpec("B", (), None, "firmware versions (bios, protocol)"),
        CommandSpec(
            "C",
            _pair("position", INT32_MIN, INT32_MAX),
            (),
            "move to absolute wheel positions (pulses) with the J profile",
        ),
        CommandSpec(
            "D", _pair("speed", -127, 127, clamp=True), (), "set wheel speeds (pulses / 10 ms)"
        ),
        CommandSpec(
            "E", (), _pair("speed", INT16_MIN, INT16_MAX), "read wheel speeds (pulses / 10 ms)"
        ),
        CommandSpec(
            "F",
            (Field("kp", *_GAIN), Field("ki", *_GAIN), Field("kd", *_GAIN)),
            (),
            "position-controller PID",
        ),
        CommandSpec(
            "G", _pair("position", INT32_MIN, INT32_MAX), (), "set position counters (pulses)"
        ),
        CommandSpec(
            "H",
            (),
            _pair("position", INT32_MIN, INT32_MAX),
            "read position counters (pulses, signed 32-bit)",
        ),
        CommandSpec(
            "I",
            (Field("channel", 0, 5),),
            (Field("value", 0, AD_MAX),),
            "read a 10-bit A/D channel",
        ),
        CommandSpec(
            "J",
            (
                Field("max_left", *_J_SPEED),
                Field("acc_left", *_J_ACC),
                Field("max_right", *_J_SPEED),
                Field("acc_right", *_J_ACC),
            ),
            (),
            "speed/acceleration profile of C",
        ),
        CommandSpec(
            "K",
            (),
            (
                Field("on_target_left", 0, 1),
                Field("mode_left", 0, 255),
                Field("error_left", INT32_MIN, INT32_MAX),
                Field("on_target_right", 0, 1),
                Field("mode_right", 0, 255),
                Field("error_right", INT32_MIN, INT32_MAX),
            ),
            "motion-controller status per wheel",
        ),
        CommandSpec(
            "L", (Field("led", 0, 1), Field("action", 0, 2)), (), "LED: 0 off, 1 on, 2 toggle"
        ),
        CommandSpec("N", (), _eight("ir"), "8 IR proximity readings"),
        CommandSpec("O", (), _eight("ambient"), "8 ambient-light readings"),
        CommandSpec("P", _pair("pwm", -255, 255, clamp=True), (), "raw motor PWM"),
        CommandSpec(
            "R",
            (Field("address", 0, BYTE_MAX),),
            (Field("value", 0, BYTE_MAX),),
            "read a byte on the extension bus",
        ),
        CommandSpec(
            "T",
            (Field("byte", -128, 255),),
            (Field("byte", -128, 255),),
            "pass-through to an extension turret",
            variadic=True,
        ),
        CommandSpec(
            "W",
            (Field("value", 0, BYTE_MAX), Field("address", 0, BYTE_MAX)),
            (),
            "write a byte on the extension bus (value first, then address)",
        ),
    )
}


@dataclass(frozen=True)
class Request:
    """A parsed request: the command letter and its integer arguments."""

    cmd: str
    args: tuple[int, ...] = ()

    def encode(self) -> bytes:
        return encode_request(self.cmd, *self.args)


# --- driver side ----------------------------------------------------------------------------


def spec_of(cmd: str) -> CommandSpec:
    """The table entry of a command letter (either case); CommandValueError if unknown."""
    spec = COMMANDS.get(cmd.upper()) if isinstance(cmd, str) and len(cmd) == 1 else None
    if spec is None:
        raise CommandValueError(str(cmd), f"unknown command letter (known: {''.join(COMMANDS)})")
    return spec


def encode_request(cmd: str, *args: int) -> bytes:
    """``encode_request("D", 10, -10)`` → ``b"D,10,-10\\r"``; refuses what the robot would not take.

    Arguments are checked against the table's ranges, including the ones the firmware would
    clamp (D, P): a driver asking for more than the protocol allows has a bug to report.
    """
    spec = spec_of(cmd)
    if spec.variadic:
        if not args:
            raise CommandValueError(spec.letter, "needs at least one argument")
        fields = (spec.args[0],) * len(args)
    else:
        if len(args) != spec.n_args:
            names = ", ".join(f.name for f in spec.args) or "none"
            raise CommandValueError(
                spec.letter, f"takes {spec.n_args} argument(s) ({names}), got {len(args)}"
            )
        fields = spec.args
    for field, value in zip(fields, args, strict=True):
        if isinstance(value, bool) or not isinstance(value, int):
            raise CommandValueError(spec.letter, f"{field.name} must be an int, got {value!r}")
        if not field.check(value):
            raise CommandValueError(
                spec.letter, f"{field.name}={value} outside {field.lo}..{field.hi}"
            )
    return ",".join([spec.letter, *map(str, args)]).encode("ascii") + REQUEST_END


def _reply_fields(expected: CommandSpec, line: bytes | str) -> list[bytes]:
    """Split a reply into its fields after checking the line end, the charset and the letter."""
    raw = _as_bytes(line)
    if raw.endswith(b"\n"):
        raw = raw[:-1]
    if raw.endswith(b"\r"):
        raw = raw[:-1]
    if raw + REPLY_END in (COMMAND_NOT_FOUND, PROTOCOL_ERROR):
        raise ErrorReply(f"robot refused {expected.letter!r} with an error reply", line)
    if not raw:
        raise ReplyError(f"empty reply to {expected.letter!r}", line)
    if not raw.isascii() or b"\r" in raw or b"\n" in raw:
        raise ReplyError(f"reply to {expected.letter!r} has non-ASCII or control bytes", line)
    parts = raw.split(b",")
    if parts[0] != expected.reply_letter.encode():
        letter = expected.reply_letter
        raise ReplyError(
            f"reply to {expected.letter!r} must start {letter!r} then ',' or end", line
        )
    return parts[1:]


def parse_reply(expected_cmd: str, line: bytes | str) -> tuple[int, ...]:
    """The integer values of a reply to ``expected_cmd``; ReplyError (with the line) otherwise.

    ``parse_reply("H", b"h,1200,-340\\r\\n")`` → ``(1200, -340)``. The line end is optional (a
    trailing ``\\r\\n``, ``\\n`` or ``\\r`` is removed); each value must be a plain decimal
    integer inside the table's range, so a corrupted reply is rejected wherever the
    corruption makes it ill-formed.
    """
    spec = spec_of(expected_cmd)
    if spec.values is None:
        raise CommandValueError(
            spec.letter, "its reply fields are not integers; use its own parser"
        )
    fields = _reply_fields(spec, line)
    expected_fields = spec.values * len(fields) if spec.variadic else spec.values
    if len(fields) != len(expected_fields) or (spec.variadic and not fields):
        raise ReplyError(
            f"reply to {spec.letter!r} must have {spec.n_values} value(s), got {len(fields)}", line
        )
    values = []
    for field, text in zip(expected_fields, fields, strict=True):
        if not _INT.fullmatch(text):
            raise ReplyError(f"reply to {spec.letter!r}: {field.name} is not an integer", line)
        value = int(text)
        if not field.check(value):
            raise ReplyError(
                f"reply to {spec.letter!r}: {field.name}={value} outside {field.lo}..{field.hi}",
                line,
            )
        values.append(value)
    return tuple(values)


def parse_version_reply(line: bytes | str) -> tuple[str, str]:
    """``b"b,5.02,5.01\\r\\n"`` → ``("5.02", "5.01")``: BIOS and protocol versions (strings)."""
    fields = _reply_fields(COMMANDS["B"], line)
    if len(fields) != 2 or not all(_VERSION.fullmatch(f) for f in fields):
        raise ReplyError("reply to 'B' must be b,<bios>,<protocol>", line)
    return fields[0].decode(), fields[1].decode()


def is_reboot_banner(line: bytes | str) -> bool:
    """True for the line a rebooted robot prints: it begins ``BANNER_PREFIX``, whatever follows
    (the real ROM's tail differs between firmware versions)."""
    return _as_bytes(line).startswith(BANNER_PREFIX)


# --- robot side -----------------------------------------------------------------------------


def parse_request(line: bytes | str) -> Request:
    """A request line (terminator optional) → ``Request``; RequestError with the robot's reply.

    An unknown first character gets ``COMMAND_NOT_FOUND``; a known letter with a malformed tail,
    the wrong number of arguments or a value the firmware refuses gets ``PROTOCOL_ERROR``.
    Values of D and P outside their range are clamped, as the firmware does.
    """
    body = _as_bytes(line).rstrip(b"\r\n")
    if len(body) > MAX_LINE:
        raise RequestError(f"request longer than {MAX_LINE} bytes", line, PROTOCOL_ERROR)
    spec = COMMANDS.get(chr(body[0])) if body else None
    if spec is None:
        raise RequestError("unknown command", line, COMMAND_NOT_FOUND)
    if not body.isascii() or b"\r" in body or b"\n" in body:
        raise RequestError("non-ASCII or control bytes in request", line, PROTOCOL_ERROR)
    parts = body.split(b",")
    if parts[0] != spec.letter.encode():
        raise RequestError(
            f"{spec.letter!r} must be followed by ',' or the line end", line, PROTOCOL_ERROR
        )
    texts = parts[1:]
    fields = spec.args * len(texts) if spec.variadic else spec.args
    if len(texts) != len(fields) or (spec.variadic and not texts):
        raise RequestError(f"{spec.letter!r} takes {spec.n_args} argument(s)", line, PROTOCOL_ERROR)
    return Request(
        spec.letter,
        tuple(_request_value(spec, f, t, line) for f, t in zip(fields, texts, strict=True)),
    )


def _request_value(spec: CommandSpec, field: Field, text: bytes, line: bytes | str) -> int:
    if not _INT.fullmatch(text):
        raise RequestError(f"{spec.letter!r}: {field.name} is not an integer", line, PROTOCOL_ERROR)
    value = int(text)
    if field.check(value):
        return value
    if field.clamp:
        return min(max(value, field.lo), field.hi)
    raise RequestError(
        f"{spec.letter!r}: {field.name}={value} outside {field.lo}..{field.hi}",
        line,
        PROTOCOL_ERROR,
    )


def format_reply(cmd: str, *values: int | str) -> bytes:
    """``format_reply("H", 1200, -340)`` → ``b"h,1200,-340\\r\\n"`` (cmd in either case)."""
    spec = spec_of(cmd)
    if not spec.variadic and len(values) != spec.n_values:
        raise CommandValueError(
            spec.letter, f"reply has {spec.n_values} value(s), got {len(values)}"
        )
    return ",".join([spec.reply_letter, *map(str, values)]).encode("ascii") + REPLY_END


class RequestFramer:
    """Cuts a byte stream into request lines, as the firmware's input routine does.

    ``\\r``, ``\\n`` and ``\\r\\n`` all end a line (a ``\\n`` right after ``\\r`` is the same line
    end, even across two ``feed`` calls); empty lines are skipped. A line that grows past
    ``max_line`` keeps only its first ``max_line + 1`` bytes (the rest is discarded up to the
    terminator), so ``parse_request`` answers it with ``PROTOCOL_ERROR`` and the buffer stays small.
    """

    def __init__(self, max_line: int = MAX_LINE) -> None:
        self.max_line = max_line
        self._buffer = bytearray()
        self._after_cr = False

    def feed(self, data: bytes) -> Iterator[bytes]:
        """Yield each complete line (without its terminator) that ``data`` finishes."""
        for byte in data:
            if byte == 0x0A and self._after_cr:
                self._after_cr = False
                continue
            self._after_cr = byte == 0x0D
            if byte in (0x0A, 0x0D):
                if self._buffer:
                    line = bytes(self._buffer)
                    self._buffer.clear()
                    yield line
            elif len(self._buffer) <= self.max_line:
                self._buffer.append(byte)

    def reset(self) -> None:
        """Forget a partial line (after a reboot or a reconnection)."""
        self._buffer.clear()
        self._after_cr = False
