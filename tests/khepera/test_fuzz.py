"""Fuzzing the codec and the emulator's line handler with hypothesis.

Random byte streams never make the codec raise anything but its own ``ProtocolError`` and never
crash the emulator; a line the emulator refuses changes nothing; a single flipped bit in a reply
is rejected unless it turns one digit into another (the protocol has no checksum).
"""

from __future__ import annotations

import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nsblab.khepera import protocol as kp

TOKENS = [*"ABCDEFGHIJKLNOPTXabdz", *"0123456789", ",", "-", "+", " ", ".", "\r", "\n", "\x00"]
# Byte streams: raw binary, and streams built from protocol tokens (so valid commands occur too).
streams = st.one_of(
    st.binary(max_size=300),
    st.lists(st.sampled_from(TOKENS), max_size=120).map(lambda t: "".join(t).encode()),
    st.lists(st.sampled_from(TOKENS) | st.just("1" * 70), max_size=20).map(
        lambda t: "".join(t).encode()
    ),
)
INTEGER_REPLIES = sorted(c for c, s in kp.COMMANDS.items() if s.values is not None)
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@given(st.sampled_from(INTEGER_REPLIES), streams)
@FUZZ
def test_parse_reply_raises_only_reply_errors(cmd, line):
    try:
        values = kp.parse_reply(cmd, line)
    except kp.ReplyError as exc:
        assert exc.line == line
        return
    spec = kp.COMMANDS[cmd]
    assert spec.variadic or len(values) == spec.n_values
    assert all(isinstance(v, int) for v in values)


@given(streams)
@FUZZ
def test_parse_version_and_banner_never_crash(line):
    try:
        bios, proto = kp.parse_version_reply(line)
    except kp.ReplyError:
        pass
    else:
        assert bios and proto and "," not in bios + proto
    assert isinstance(kp.is_reboot_banner(line), bool)


@given(streams | st.text(max_size=80))
@FUZZ
def test_parse_request_gives_a_request_or_an_error_reply(line):
    try:
        request = kp.parse_request(line)
    except kp.RequestError as exc:
        assert exc.reply in (kp.COMMAND_NOT_FOUND, kp.PROTOCOL_ERROR)
        return
    assert kp.parse_request(request.encode()) == request  # what was accepted is legal


@given(st.lists(streams, max_size=5))
@FUZZ
def test_the_framer_cuts_bounded_lines_without_terminators(chunks):
    framer = kp.RequestFramer()
    for chunk in chunks:
        for line in framer.feed(chunk):
            assert line and len(line) <= kp.MAX_LINE + 1
            assert b"\r" not in line and b"\n" not in line


@given(st.sampled_from(INTEGER_REPLIES), st.data())
@FUZZ
def test_one_flipped_bit_is_rejected_unless_a_digit_becomes_a_digit(cmd, data):
    spec = kp.COMMANDS[cmd]
    fields = spec.values * data.draw(st.integers(1, 3)) if spec.variadic else spec.values
    values = [data.draw(st.integers(f.lo, f.hi)) for f in fields]
    reply = bytearray(kp.format_reply(cmd, *values))
    position, bit = data.draw(st.integers(0, len(reply) - 1)), data.draw(st.integers(0, 7))
    original = reply[position]
    reply[position] ^= 1 << bit
    try:
        kp.parse_reply(cmd, bytes(reply))
    except kp.ReplyError:
        return
    assert chr(original).isdigit() and chr(reply[position]).isdigit(), bytes(reply)


def _state(emu, robot_id: int) -> tuple:
    snap = emu.snapshot().robots[robot_id]
    fw = emu.firmware(robot_id).state
    return (snap.pose, snap.encoders, snap.wheel_units, snap.leds, snap.mode, fw.profile,
            fw.speed_pid, fw.position_pid, fw.pwm)  # fmt: skip


def test_the_emulator_line_handler_survives_any_stream(emulator):
    emu = emulator({"robot_defaults": {"emulation": {"ir_noise": 0.0}}}, robots=2, realtime=False)

    @given(streams)
    @FUZZ
    def feed(stream):
        framer = kp.RequestFramer()
        for line in framer.feed(stream + b"\r"):
            before = _state(emu, 1)
            reply = emu.handle_line(1, line)
            if reply in (kp.COMMAND_NOT_FOUND, kp.PROTOCOL_ERROR):
                assert _state(emu, 1) == before, line
                continue
            cmd = chr(line[0])
            if cmd == "B":
                kp.parse_version_reply(reply)
            else:
                kp.parse_reply(cmd, reply)  # a good line gets a well-formed reply

    feed()
    counters = emu.snapshot().robots[1].counters
    assert counters["internal_errors"] == 0 and counters["lines"] > 100


def test_random_streams_over_a_real_pty_never_stop_the_robot_answering(emulator, serial_link):
    emu = emulator({"robot_defaults": {"emulation": {"ir_noise": 0.0}}}, robots=1)
    port = serial_link(emu.urls[1])
    marker = iter(range(1_000_000, 2_000_000))

    @given(streams)
    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    def feed(stream):
        k = next(marker)
        port.write(stream + b"\rD,0,0\rG,%d,%d\rH\r" % (k, k))
        expected = b"h,%d,%d\r\n" % (k, k)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            if port.read_until(b"\n") == expected:
                return
        raise AssertionError(f"no answer to H after {stream!r}")

    feed()
    assert emu.snapshot().robots[1].counters["internal_errors"] == 0
