"""``nsblab emulate`` as a user runs it: a subprocess that prints its robots, then ``ready``."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

from nsblab.cli import main
from nsblab.config.loader import BUILTIN_DIR
from nsblab.khepera import protocol as kp

STARTUP_TIMEOUT_S = 60.0  # imports on a loaded 2-core machine; the test ends either way


def start_emulate(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "nsblab", "emulate", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def read_until_ready(proc: subprocess.Popen) -> list[str]:
    """The stdout lines up to and including ``ready`` (fails if it never comes)."""
    out = b""
    fd = proc.stdout.fileno()
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while b"ready\n" not in out and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.5)
        chunk = os.read(fd, 4096) if ready else b""
        if ready and not chunk:
            break  # the process closed its stdout
        out += chunk
    if b"ready\n" not in out:
        proc.kill()
        pytest.fail(f"no 'ready' from nsblab emulate: {out!r} {proc.stderr.read()!r}")
    return out.decode().splitlines()


def stop(proc: subprocess.Popen, sig: int) -> int:
    proc.send_signal(sig)
    try:
        return proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise


def ask(url: str, request: bytes) -> bytes:
    with serial.serial_for_url(url, timeout=2.0) as port:
        port.reset_input_buffer()
        port.write(request)
        return port.read_until(b"\n")


@pytest.fixture
def lab_file(tmp_path: Path) -> Path:
    """The paper lab with its pty links moved under tmp_path."""
    text = (BUILTIN_DIR / "paper.yaml").read_text()
    path = tmp_path / "lab.yaml"
    path.write_text(text.replace("/tmp/nsblab-links/paper/", f"{tmp_path}/links/"))
    return path


def test_emulate_on_ptys_links_the_config_paths_and_cleans_up(lab_file, tmp_path):
    proc = start_emulate("--config", str(lab_file), "--robots", "3")
    try:
        lines = read_until_ready(proc)
        links = [tmp_path / "links" / f"robot-{k}" for k in (1, 2, 3)]
        assert lines == [f"robot {k} {link}" for k, link in zip((1, 2, 3), links, strict=True)] + [
            "ready"
        ]
        assert all(os.readlink(link).startswith("/dev/pts/") for link in links)
        assert kp.parse_version_reply(ask(str(links[2]), b"B\r")) == ("5.02", "5.01")
        assert ask(str(links[0]), b"D,3,3\r") == b"d\r\n"
    finally:
        code = stop(proc, signal.SIGTERM)
    assert code == 0
    assert list((tmp_path / "links").iterdir()) == []


def test_emulate_on_tcp_extends_the_team_from_robot_defaults(lab_file):
    proc = start_emulate("--config", str(lab_file), "--robots", "8", "--tcp", "0")
    try:
        lines = read_until_ready(proc)
        urls = dict(line.split()[1:] for line in lines[:-1])
        assert list(urls) == [str(k) for k in range(1, 9)]
        assert all(url.startswith("socket://127.0.0.1:") for url in urls.values())
        assert kp.parse_reply("H", ask(urls["8"], b"H\r")) == (0, 0)
    finally:
        code = stop(proc, signal.SIGINT)
    assert code == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--robots", "0"), "--robots 0: need at least one robot"),
        (("--config", "no-such-lab"), "no-such-lab: no such file"),
        (("--tcp", "65535"), "--tcp 65535: ports 65535..+5 are invalid"),
    ],
)
def test_emulate_refuses_bad_arguments_in_one_line(args, message, capsys):
    assert main(["emulate", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
