"""How every nsblab process ends: the signals people stop things with, and a supervisor's death.

``stop_on_signals(stop)`` makes SIGHUP (the terminal closed), SIGINT (Ctrl-C), SIGTERM (``kill``,
a service manager) and SIGQUIT (Ctrl-\\) all set one event, so each process leaves its loop and
shuts down in order — a driver stops its robots first. After SIGHUP the terminal is gone, so
standard output and error are pointed at /dev/null: a late ``print`` must not kill the shutdown.
``survive_lost_output()`` does the same for a reader that goes away unannounced (Ctrl-C on
``nsblab demo | tee log`` ends tee too): the first write that fails drops the output instead.

``watch_supervisor(stop)`` ends a supervised process whose supervisor died, even by SIGKILL: the
supervisor passes its pid in ``NSBLAB_SUPERVISOR_PID`` and the child sets ``stop`` as soon as
it is re-parented.

``os_priority(fifo, nice)`` raises a process's scheduling as far as the OS permits, before it
starts threads, so they inherit it; ``children_normal()`` then keeps any process it spawns from
inheriting it, and ``thread_fifo(p)`` raises one thread (whose children are normal). The kernel
applies SCHED_RESET_ON_FORK to new *threads* too, which is why the process-wide raise sets it
only once the node's threads exist. See docs/deployment.md.

``Node`` is the one lifecycle of every lab process (``nsblab node KIND``): ``start()`` wires it
to the bus and returns, ``run(stop)`` works until ``stop`` is set, ``stop()`` releases what it
holds (a driver stops its robots there, before the bus closes), ``stats()`` its own counters.
"""

from __future__ import annotations

import contextlib
import errno
import os
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, TextIO

ENV_SUPERVISOR_PID = "NSBLAB_SUPERVISOR_PID"
STOP_SIGNALS = (signal.SIGHUP, signal.SIGINT, signal.SIGTERM, signal.SIGQUIT)
SUPERVISOR_CHECK_S = 0.05


def _point_at_devnull(*fds: int) -> None:
    devnull = os.open(os.devnull, os.O_WRONLY)
    for fd in fds:
        os.dup2(devnull, fd)
    os.close(devnull)


def _detach_from_terminal() -> None:
    _point_at_devnull(1, 2)


class _OutputWithoutReader:
    """A text stream that, once a write fails (a closed pipe, a hung-up terminal), points its
    descriptor at /dev/null and drops what it is given instead of raising."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except OSError as exc:
            self._drop_output_if_reader_gone(exc)
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except OSError as exc:
            self._drop_output_if_reader_gone(exc)

    def _drop_output_if_reader_gone(self, exc: OSError) -> None:
        if not isinstance(exc, BrokenPipeError) and exc.errno != errno.EIO:
            raise exc
        self._drop_output()

    def _drop_output(self) -> None:
        # What is still buffered then goes to /dev/null too, so the next flush succeeds.
        with contextlib.suppress(OSError, ValueError):
            _point_at_devnull(self._stream.fileno())

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


def survive_lost_output() -> None:
    """Standard output and error whose reader may go away without a signal: a print that meets
    it is dropped, so the process still stops its robots and writes its outputs."""
    sys.stdout = _OutputWithoutReader(sys.stdout)  # type: ignore[assignment]
    sys.stderr = _OutputWithoutReader(sys.stderr)  # type: ignore[assignment]


def stop_on_signals(stop: threading.Event, on_signal: Callable[[int], None] | None = None) -> None:
    """Every stop signal sets ``stop`` (``on_signal(signum)`` is told which, e.g. to log it)."""

    def handler(signum: int, _frame: Any) -> None:
        if signum == signal.SIGHUP:
            _detach_from_terminal()
        stop.set()
        if on_signal is not None:
            on_signal(signum)

    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)


def supervisor_env() -> dict[str, str]:
    """The environment a supervisor gives its children so they notice its death."""
    return {ENV_SUPERVISOR_PID: str(os.getpid())}


def watch_supervisor(
    stop: threading.Event, on_orphaned: Callable[[], None] | None = None
) -> threading.Thread | None:
    """Set ``stop`` when the supervisor named in the environment is no longer our parent.

    Returns the watching thread, or None for a process nobody supervises.
    """
    text = os.environ.get(ENV_SUPERVISOR_PID)
    if not text or not text.isdigit():
        return None
    supervisor = int(text)

    def watch() -> None:
        while not stop.wait(SUPERVISOR_CHECK_S):
            if os.getppid() != supervisor:
                if on_orphaned is not None:
                    on_orphaned()
                stop.set()
                return

    thread = threading.Thread(target=watch, name="supervisor-watch", daemon=True)
    thread.start()
    return thread


class Node(Protocol):
    """A lab process's part: built by the node registry, run by ``nsblab node`` (see above)."""

    def start(self) -> None: ...

    def run(self, stop: threading.Event) -> None: ...

    def stop(self) -> None: ...

    def stats(self) -> dict[str, int]: ...


def _fifo(priority: int, reset_on_fork: bool = True) -> None:
    """The calling thread at SCHED_FIFO ``priority``; with ``reset_on_fork`` neither the
    threads nor the processes it starts inherit it."""
    flag = os.SCHED_RESET_ON_FORK if reset_on_fork else 0
    os.sched_setscheduler(0, os.SCHED_FIFO | flag, os.sched_param(priority))


def _normal_in_child() -> None:
    with contextlib.suppress(OSError):  # a forked child starts at normal priority
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def os_priority(fifo: int | None = None, nice: int | None = None) -> str:
    """Raise the calling thread, and every thread it starts later, to SCHED_FIFO ``fifo`` or
    else to ``nice``; says what it got ("fifo 10", "nice -5", "normal (not permitted: …)").

    Never raises: a process without the right (CAP_SYS_NICE or systemd's LimitRTPRIO/LimitNICE)
    simply runs at normal priority. Call ``children_normal()`` once its threads are started.
    """
    try:
        if fifo is not None:
            _fifo(fifo, reset_on_fork=False)
            os.register_at_fork(after_in_child=_normal_in_child)
            return f"fifo {fifo}"
        if nice is not None:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
            _autogroup_nice(nice)
            return f"nice {nice}"
    except OSError as exc:
        return f"normal (not permitted: {exc.strerror or exc})"
    return "normal"


def _autogroup_nice(nice: int) -> None:
    """The same nice for the process's autogroup, where the kernel schedules by session.

    With autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``) the processes of
    one session share one CPU share, weighed against other sessions by the group's nice only, so
    a process's own nice does nothing against a busy process of another session. Our nodes run
    in sessions of their own (see the supervisor), so the group is the node.
    """
    with contextlib.suppress(OSError):  # no autogroups (or not permitted): the nice is all
        Path("/proc/self/autogroup").write_text(str(nice))


def children_normal() -> None:
    """A real-time calling thread keeps its priority, but what it spawns from now on does not."""
    if os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO:
        _fifo(os.sched_getparam(0).sched_priority)


def thread_fifo(priority: int) -> bool:
    """The calling thread at SCHED_FIFO ``priority`` if permitted; True if so."""
    try:
        _fifo(priority)
    except OSError:
        return False
    return True
