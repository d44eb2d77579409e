"""Output that loses its reader: after ``survive_lost_output()`` a print into a pipe nobody
reads any more is dropped, and the process goes on to do what it still has to."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

CHILD = """
import sys
from pathlib import Path
from nsblab.lifecycle import survive_lost_output
{setup}
print("ready", flush=True)
sys.stdin.readline()  # the parent has closed our output by now
print("x" * 100_000, flush=True)
print("late line", file=sys.stderr, flush=True)
Path(sys.argv[1]).write_text("finished")
"""


def _run_with_reader_gone(tmp_path: Path, setup: str) -> tuple[int, bool]:
    marker = tmp_path / "finished"
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD.format(setup=setup), str(marker)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert child.stdout.readline() == b"ready\n"
    child.stdout.close()
    child.stderr.close()
    child.stdin.write(b"go\n")
    child.stdin.close()
    return child.wait(30), marker.exists()


def test_a_print_into_a_closed_pipe_is_dropped_and_the_process_finishes(tmp_path: Path) -> None:
    assert _run_with_reader_gone(tmp_path, "survive_lost_output()") == (0, True)


def test_without_it_the_same_print_ends_the_process(tmp_path: Path) -> None:
    code, finished = _run_with_reader_gone(tmp_path, "")
    assert code != 0 and not finished
