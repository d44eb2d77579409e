"""``nsblab khepera`` against ``nsblab emulate --tcp`` running in another process.

A few runs are real subprocesses (exit code, stdout, stderr); the rest call ``nsblab.cli.main``
in this process to save interpreter start-ups, still over TCP to the emulator process.
"""

from __future__ import annotations

import contextlib
import os
import random
import re
import socket
import subprocess
import sys
import threading

import pytest

from nsblab.cli import main

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

PYTHON = sys.executable
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def nsblab(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [PYTHON, "-m", "nsblab", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ENV,
        check=False,
    )


@pytest.fixture(scope="module")
def emulated() -> dict[int, str]:
    """Two emulated robots on consecutive TCP ports; their URLs by robot id."""
    for _ in range(5):
        base = random.randrange(20000, 60000)
        process = subprocess.Popen(
            [PYTHON, "-m", "nsblab", "emulate", "--robots", "2", "--tcp", str(base)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
        )
        urls = {}
        for line in process.stdout:
            if line.strip() == "ready":
                break
            match = re.fullmatch(r"robot (\d+) (\S+)", line.strip())
            if match:
                urls[int(match[1])] = match[2]
        if len(urls) == 2:
            break
        process.wait(timeout=10)  # ports taken: try another base
    else:
        pytest.fail(f"nsblab emulate did not start: {process.stderr.read()}")
    yield urls
    process.terminate()
    process.wait(timeout=10)


def test_version_and_speed_for_a_while(emulated):
    url = emulated[1]
    out = nsblab("khepera", url, "version")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "bios 5.02 protocol 5.01"
    out = nsblab("khepera", url, "speed", "0.08", "-0.04", "--for", "0.2")
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [
        "speed set: left 10 right -5 units (0.080 -0.040 m/s)",
        "stopped",
    ]


def run_main(capsys, *args: str) -> tuple[int, str, str]:
    """The same command line, in this process (the emulator is still another process)."""
    code = main(["khepera", *args])
    out = capsys.readouterr()
    return code, out.out.strip(), out.err.strip()


def test_speed_holds_after_the_command_and_stop_stops(emulated, capsys):
    url = emulated[2]
    assert run_main(capsys, url, "speed", "0.04", "0.04")[0] == 0
    # The firmware keeps its speed after the command has returned.
    assert run_main(capsys, url, "read-speed") == (0, "left 0.040 right 0.040 m/s", "")
    assert run_main(capsys, url, "stop") == (0, "stopped", "")
    assert run_main(capsys, url, "read-speed") == (0, "left 0.000 right 0.000 m/s", "")


def test_the_other_commands(emulated, capsys):
    url = emulated[1]
    assert run_main(capsys, url, "set-position", "1200", "-340") == (0, "", "")
    assert run_main(capsys, url, "position") == (0, "left 1200 right -340 pulses", "")
    assert run_main(capsys, url, "read-speed") == (0, "left 0.000 right 0.000 m/s", "")
    for command in ("proximity", "ambient"):
        code, out, _ = run_main(capsys, url, command)
        values = [int(v) for v in out.split()]
        assert code == 0 and len(values) == 8 and all(0 <= v <= 1023 for v in values)
    assert run_main(capsys, url, "led", "1", "on") == (0, "", "")
    assert run_main(capsys, url, "raw", "L,1") == (0, "z,Protocol error", "")
    assert run_main(capsys, url, "raw", "X,1") == (0, "Command not found", "")
    code, _, err = run_main(capsys, url, "set-position", "9999999999", "0")
    assert code == 2 and err.startswith(f"nsblab khepera: error: robot at {url}: command 'G'")


def test_a_byte_on_the_extension_bus_is_written_and_read_back(emulated, capsys):
    url = emulated[2]
    assert run_main(capsys, url, "read-byte", "42") == (0, "0", "")  # zero at power-up
    assert run_main(capsys, url, "write-byte", "42", "171") == (0, "", "")
    assert run_main(capsys, url, "read-byte", "42") == (0, "171", "")
    assert run_main(capsys, url, "raw", "R,42") == (0, "r,171", "")  # W put the value first
    assert run_main(capsys, url, "raw", "W,5,42") == (0, "w", "")
    assert run_main(capsys, url, "read-byte", "42") == (0, "5", "")
    code, _, err = run_main(capsys, url, "write-byte", "42", "256")
    assert code == 2 and err == (
        f"nsblab khepera: error: robot at {url}: command 'W': value=256 outside 0..255"
    )


def test_out_of_range_speed_names_robot_and_url(emulated):
    url = emulated[1]
    out = nsblab("khepera", "--config", "paper", "--robot", "3", url, "speed", "0.3", "0")
    assert out.returncode == 2
    assert out.stderr.strip() == (
        f"nsblab khepera: error: robot 3 at {url}: left wheel speed 0.3 m/s is outside the wheel"
        " limits [-0.15, 0.15] m/s"
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unopenable_port_names_robot_and_url(capsys):
    url = f"socket://127.0.0.1:{free_port()}"
    code, _, err = run_main(capsys, "--config", "paper", "--robot", "2", url, "version")
    assert code == 2 and len(err.splitlines()) == 1
    assert err.startswith(f"nsblab khepera: error: robot 2 at {url}: cannot open port")


def test_a_port_that_is_not_a_khepera(capsys):
    """A TCP peer that answers every line with modem chatter."""
    server = socket.create_server(("127.0.0.1", 0))
    url = f"socket://127.0.0.1:{server.getsockname()[1]}"

    def serve() -> None:
        with contextlib.suppress(OSError):
            conn, _ = server.accept()
            with conn:
                while data := conn.recv(100):
                    conn.sendall(b"OK\r\n" * data.count(b"\r"))

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    code, _, err = run_main(capsys, "--timeout", "0.1", url, "version")
    server.close()
    assert code == 2
    assert err == (
        f"nsblab khepera: error: robot at {url}: not a Khepera: no valid 'b' reply to B in 4"
        " tries (last line received b'OK\\r\\n')"
    )
