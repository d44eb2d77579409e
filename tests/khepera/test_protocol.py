"""The Khepera II codec: requests and replies both ways, framing and the specific errors."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nsblab.khepera import protocol as kp

# One legal request and one legal reply per command of the table.
EXAMPLES = {
    "A": ((3800, 800, 100), b"a\r\n", ()),
    "B": ((), b"b,5.02,5.01\r\n", None),
    "C": ((1000, -2000), b"c\r\n", ()),
    "D": ((10, -10), b"d\r\n", ()),
    "E": ((), b"e,10,-10\r\n", (10, -10)),
    "F": ((3000, 20, 4000), b"f\r\n", ()),
    "G": ((0, -(2**31)), b"g\r\n", ()),
    "H": ((), b"h,1200,-340\r\n", (1200, -340)),
    "I": ((5,), b"i,900\r\n", (900,)),
    "J": ((20, 64, 20, 64), b"j\r\n", ()),
    "K": ((), b"k,1,0,0,0,1,-12\r\n", (1, 0, 0, 0, 1, -12)),
    "L": ((1, 2), b"l\r\n", ()),
    "N": ((), b"n,0,1,2,3,4,5,6,1023\r\n", (0, 1, 2, 3, 4, 5, 6, 1023)),
    "O": ((), b"o,500,450,400,350,300,250,200,50\r\n", (500, 450, 400, 350, 300, 250, 200, 50)),
    "P": ((-255, 255), b"p\r\n", ()),
    "R": ((7,), b"r,171\r\n", (171,)),
    "T": ((1, 2, 3), b"t,1,2\r\n", (1, 2)),
    "W": ((171, 7), b"w\r\n", ()),
}


def test_the_table_covers_every_command_of_the_protocol():
    assert set(kp.COMMANDS) == set("ABCDEFGHIJKLNOPRTW")
    assert set(EXAMPLES) == set(kp.COMMANDS)
    assert kp.COMMANDS["N"].n_values == 8 and kp.COMMANDS["K"].n_values == 6


@pytest.mark.parametrize("cmd", sorted(EXAMPLES))
def test_every_request_encodes_and_parses_back(cmd):
    args, _, _ = EXAMPLES[cmd]
    line = kp.encode_request(cmd, *args)
    assert line.endswith(b"\r") and line.count(b"\r") == 1
    assert line == ",".join([cmd, *map(str, args)]).encode() + b"\r"
    assert kp.parse_request(line) == kp.Request(cmd, args)


@pytest.mark.parametrize("cmd", sorted(EXAMPLES))
def test_every_reply_parses_and_formats_back(cmd):
    _, reply, values = EXAMPLES[cmd]
    if values is None:
        assert kp.parse_version_reply(reply) == ("5.02", "5.01")
        assert kp.format_reply(cmd, "5.02", "5.01") == reply
    else:
        assert kp.parse_reply(cmd, reply) == values
        assert kp.format_reply(cmd, *values) == reply


def test_reply_line_end_is_optional_for_the_parser():
    assert kp.parse_reply("H", b"h,1,2") == kp.parse_reply("H", "h,1,2\r\n") == (1, 2)


@pytest.mark.parametrize(
    ("cmd", "line", "why"),
    [
        ("H", b"e,1,2\r\n", "must start 'h'"),
        ("H", b"H,1,2\r\n", "must start 'h'"),
        ("H", b"h,1\r\n", "2 value(s), got 1"),
        ("H", b"h,1,2,3\r\n", "2 value(s), got 3"),
        ("H", b"h,1,x\r\n", "position_right is not an integer"),
        ("H", b"h,1, 2\r\n", "not an integer"),
        ("H", b"h,1,2.5\r\n", "not an integer"),
        ("H", b"h,1,+2\r\n", "not an integer"),
        ("H", b"h,99999999999,0\r\n", "outside"),
        ("N", b"n,0,0,0,0,0,0,0,1024\r\n", "ir7=1024 outside 0..1023"),
        ("D", b"d,0\r\n", "0 value(s), got 1"),
        ("D", b"dd\r\n", "must start 'd'"),
        ("D", b"d\x0c\n", "must start 'd' then ','"),
        ("D", b"\xe4\r\n", "non-ASCII"),
        ("D", b"\r\n", "empty reply"),
        ("D", b"d\r\r\n", "control bytes"),
    ],
)
def test_a_bad_reply_raises_reply_error_carrying_the_line(cmd, line, why):
    with pytest.raises(kp.ReplyError, match=None) as caught:
        kp.parse_reply(cmd, line)
    assert caught.value.line == line
    assert why in str(caught.value)
    assert repr(line) in str(caught.value)


@pytest.mark.parametrize("line", [kp.COMMAND_NOT_FOUND, kp.PROTOCOL_ERROR])
def test_the_error_replies_are_recognised_as_refusals(line):
    with pytest.raises(kp.ErrorReply):
        kp.parse_reply("D", line)
    with pytest.raises(kp.ErrorReply):
        kp.parse_version_reply(line)


@pytest.mark.parametrize(
    "line", [b"b,5.02\r\n", b"b,5.02,5.01,1\r\n", b"b,,5.01\r\n", b"b,5 02,5.01\r\n", b"c,5,5\r\n"]
)
def test_a_bad_version_reply_is_refused(line):
    with pytest.raises(kp.ReplyError) as caught:
        kp.parse_version_reply(line)
    assert caught.value.line == line


@pytest.mark.parametrize(
    ("cmd", "args", "why"),
    [
        ("X", (), "unknown command letter"),
        ("DD", (), "unknown command letter"),
        ("D", (1,), "takes 2 argument(s) (speed_left, speed_right), got 1"),
        ("D", (128, 0), "speed_left=128 outside -127..127"),
        ("D", (0, -128), "speed_right=-128 outside"),
        ("D", (1.5, 0), "must be an int"),
        ("D", (True, 0), "must be an int"),
        ("I", (6,), "channel=6 outside 0..5"),
        ("L", (2, 0), "led=2 outside 0..1"),
        ("B", (1,), "takes 0 argument(s)"),
        ("T", (), "at least one argument"),
        ("G", (2**31, 0), "outside"),
    ],
)
def test_encode_refuses_what_the_robot_would_not_take(cmd, args, why):
    with pytest.raises(kp.CommandValueError) as caught:
        kp.encode_request(cmd, *args)
    assert why in str(caught.value)
    assert repr(cmd) in str(caught.value)


def test_encode_accepts_either_case_and_sends_uppercase():
    assert kp.encode_request("d", 1, 2) == b"D,1,2\r"


@pytest.mark.parametrize(
    ("line", "reply"),
    [
        (b"X", kp.COMMAND_NOT_FOUND),
        (b"d,1,1", kp.COMMAND_NOT_FOUND),  # letters are case-sensitive
        (b"", kp.COMMAND_NOT_FOUND),
        (b"\xff", kp.COMMAND_NOT_FOUND),
        (b"D", kp.PROTOCOL_ERROR),
        (b"D,1", kp.PROTOCOL_ERROR),
        (b"D,1,2,3", kp.PROTOCOL_ERROR),
        (b"D,1,", kp.PROTOCOL_ERROR),
        (b"D,,1", kp.PROTOCOL_ERROR),
        (b"D,a,1", kp.PROTOCOL_ERROR),
        (b"D 1,1", kp.PROTOCOL_ERROR),
        (b"D,1,1\xe9", kp.PROTOCOL_ERROR),
        (b"E,1", kp.PROTOCOL_ERROR),
        (b"I,6", kp.PROTOCOL_ERROR),
        (b"L,0,3", kp.PROTOCOL_ERROR),
        (b"J,20,0,20,64", kp.PROTOCOL_ERROR),
        (b"G,2147483648,0", kp.PROTOCOL_ERROR),
        (b"D," + b"1" * 70 + b",1", kp.PROTOCOL_ERROR),
        ("D,1,é", kp.PROTOCOL_ERROR),
    ],
)
def test_a_bad_request_gets_the_protocol_error_reply(line, reply):
    with pytest.raises(kp.RequestError) as caught:
        kp.parse_request(line)
    assert caught.value.reply == reply
    assert caught.value.line == line


def test_the_firmware_clamps_d_and_p_instead_of_refusing():
    assert kp.parse_request(b"D,300,-1000").args == (127, -127)
    assert kp.parse_request(b"P,-999,999").args == (-255, 255)


@pytest.mark.parametrize("end", [b"\r", b"\n", b"\r\n"])
def test_the_framer_accepts_cr_lf_and_crlf(end):
    framer = kp.RequestFramer()
    assert list(framer.feed(b"D,1,2" + end + b"H" + end)) == [b"D,1,2", b"H"]


def test_the_framer_joins_split_writes_and_skips_empty_lines():
    framer = kp.RequestFramer()
    stream = b"D,1\r" + b"\n\n\r\r\n" + b"0,2\rH\r"
    lines = [line for byte in stream for line in framer.feed(bytes([byte]))]
    assert lines == [b"D,1", b"0,2", b"H"]


def test_crlf_split_across_two_reads_is_one_line_end():
    framer = kp.RequestFramer()
    assert list(framer.feed(b"E\r")) == [b"E"]
    assert list(framer.feed(b"\nH\r")) == [b"H"]


def test_an_overlong_line_is_cut_and_refused_and_the_next_line_works():
    framer = kp.RequestFramer()
    lines = list(framer.feed(b"D," + b"9" * 500 + b"\rB\r"))
    assert len(lines) == 2 and len(lines[0]) == kp.MAX_LINE + 1
    with pytest.raises(kp.RequestError) as caught:
        kp.parse_request(lines[0])
    assert caught.value.reply == kp.PROTOCOL_ERROR
    assert lines[1] == b"B"


def test_the_extension_bus_takes_bytes_and_w_puts_the_value_first():
    assert kp.parse_request(b"W,255,0") == kp.Request("W", (255, 0))
    assert [f.name for f in kp.COMMANDS["W"].args] == ["value", "address"]
    for line in (b"R,256", b"R,-1", b"W,256,0", b"W,0,256", b"W,1", b"R"):
        with pytest.raises(kp.RequestError) as caught:
            kp.parse_request(line)
        assert caught.value.reply == kp.PROTOCOL_ERROR, line
    with pytest.raises(kp.CommandValueError, match=r"address=300 outside 0\.\.255"):
        kp.encode_request("R", 300)
    with pytest.raises(kp.ReplyError):
        kp.parse_reply("R", b"r,256\r\n")


def test_the_banner_begins_like_the_real_rom_and_is_never_a_reply():
    assert kp.REBOOT_BANNER.startswith(b"ROM of minirobot KHEPERA")
    assert kp.is_reboot_banner(kp.REBOOT_BANNER)
    # The real ROM's tail differs by version: the start alone makes it a banner.
    assert kp.is_reboot_banner(b"ROM of minirobot KHEPERA Version 5.02 (c) K-Team\r\n")
    assert not kp.is_reboot_banner(b"r,171\r\n")
    assert not kp.is_reboot_banner(b"Command not found\r\n")
    for cmd, spec in kp.COMMANDS.items():
        with pytest.raises(kp.ReplyError):
            if spec.values is None:
                kp.parse_version_reply(kp.REBOOT_BANNER)
            else:
                kp.parse_reply(cmd, kp.REBOOT_BANNER)


@st.composite
def legal_requests(draw) -> tuple[str, tuple[int, ...]]:
    cmd = draw(st.sampled_from(sorted(kp.COMMANDS)))
    spec = kp.COMMANDS[cmd]
    fields = spec.args * draw(st.integers(1, 5)) if spec.variadic else spec.args
    return cmd, tuple(draw(st.integers(f.lo, f.hi)) for f in fields)


@given(legal_requests())
@settings(max_examples=300, deadline=None)
def test_any_legal_request_round_trips(request_):
    cmd, args = request_
    assert kp.parse_request(kp.encode_request(cmd, *args)) == kp.Request(cmd, args)


@given(st.sampled_from([c for c, s in kp.COMMANDS.items() if s.values]), st.data())
@settings(max_examples=300, deadline=None)
def test_any_legal_reply_round_trips(cmd, data):
    spec = kp.COMMANDS[cmd]
    fields = spec.values * data.draw(st.integers(1, 5)) if spec.variadic else spec.values
    values = tuple(data.draw(st.integers(f.lo, f.hi)) for f in fields)
    assert kp.parse_reply(cmd, kp.format_reply(cmd, *values)) == values
