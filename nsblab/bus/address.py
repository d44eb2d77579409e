"""Where a running lab can be reached on this machine: one runtime file per lab name.

``nsblab run`` and ``nsblab demo`` *claim* their lab: they write ``<runtime dir>/<lab>.json``
with the hub endpoint their nodes connect to and their pid. Every other command of the lab
(``estop``, ``monitor``, ``mission``, ``record``, ``replay``, ``node``) *looks it up* when its lab
file names no Zenoh endpoint, so one ``--config LAB`` reaches the running lab with no other
flag. A lab name is claimed once: a second ``nsblab run`` of the same lab is refused while the
first is alive, so two labs on one machine never share an address (their key prefixes differ
by name too).

The runtime directory is ``$NSBLAB_RUNTIME_DIR``, else ``$XDG_RUNTIME_DIR/nsblab-labs``,
else ``/tmp/nsblab-<uid>`` (never a folder named ``nsblab``: Python started beside it would
import it as the package). A file whose owner process has gone is stale and ignored.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from nsblab.bus.keys import check_chunk
from nsblab.config.schema import Lab
from nsblab.errors import UserError

ENV_RUNTIME_DIR = "NSBLAB_RUNTIME_DIR"


class LabNotRunning(UserError):
    """No process of this machine serves the lab, and its lab file names no endpoint."""


@dataclass(frozen=True)
class LabAddress:
    """One claim: the lab, the hub endpoint (None: the lab file's own endpoints), the owner."""

    lab: str
    endpoint: str | None
    pid: int
    owner: str  # the command that claimed it: "nsblab run", "nsblab demo"
    config: str
    started: float

    def describe(self) -> str:
        return f"{self.owner} (pid {self.pid}, config {self.config})"


def runtime_dir() -> Path:
    explicit = os.environ.get(ENV_RUNTIME_DIR)
    if explicit:
        return Path(explicit)
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and Path(xdg).is_dir():
        return Path(xdg) / "nsblab-labs"  # not "nsblab": a folder named like the package
    return Path(tempfile.gettempdir()) / f"nsblab-{os.getuid()}"


def address_file(lab_name: str) -> Path:
    return runtime_dir() / f"{check_chunk('lab name', lab_name)}.json"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's live process
    return True


def lookup(lab_name: str) -> LabAddress | None:
    """The live claim of ``lab_name`` on this machine, or None (no file, stale or unreadable)."""
    path = address_file(lab_name)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        address = LabAddress(**data)
    except (OSError, ValueError, TypeError):
        return None
    return address if _alive(address.pid) else None


def claim(lab_name: str, endpoint: str | None, owner: str, config: str) -> LabAddress:
    """Claim ``lab_name`` for this process; UserError naming the holder if one is alive."""
    holder = lookup(lab_name)
    if holder is not None and holder.pid != os.getpid():
        raise UserError(
            f"lab {lab_name!r} is already running on this machine: {holder.describe()}; "
            "stop it first (its commands reach it with the same --config)"
        )
    address = LabAddress(lab_name, endpoint, os.getpid(), owner, str(config), time.time())
    path = address_file(lab_name)
    try:
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        partial = path.with_suffix(f".{os.getpid()}.tmp")
        partial.write_text(json.dumps(asdict(address)), encoding="utf-8")
        partial.replace(path)  # atomic: a reader sees the old claim or the new, never half
    except OSError as exc:
        raise UserError(f"cannot write the lab's runtime file {path}: {exc.strerror}") from None
    return address


def release(address: LabAddress) -> None:
    """Remove the claim if it is still this process's (a later owner's is left alone)."""
    current = lookup(address.lab)
    if current is not None and current.pid == address.pid:
        with contextlib.suppress(OSError):
            address_file(address.lab).unlink()


def names_endpoints(lab: Lab) -> bool:
    """Whether the lab file itself says how to reach the lab (endpoints or scouting)."""
    zc = lab.zenoh
    return bool(zc.connect or zc.listen or zc.multicast_scouting or zc.mode == "client")


def reach_overrides(lab: Lab, connect: Sequence[str] = ()) -> dict[str, Any]:
    """``Bus`` keyword arguments that reach the running lab from a command of this machine.

    Explicit ``connect`` endpoints are added to the lab file's. Otherwise a lab claimed on this
    machine is reached through the loopback endpoint its ``nsblab run`` or ``nsblab demo``
    wrote (and nothing else: the file's listen endpoints are the daemon's, not this command's);
    an unclaimed lab through the lab file's own endpoints; and LabNotRunning says so when the
    file names none either.
    """
    if connect:
        return {"connect": list(connect)}
    address = lookup(lab.lab)
    if address is not None and address.endpoint is not None:
        return {"connect": [address.endpoint], "listen": [], "replace_endpoints": True}
    if names_endpoints(lab):
        return {}
    raise LabNotRunning(
        f"lab {lab.lab!r} is not running on this machine (no nsblab run or nsblab demo of it, "
        f"and its lab file names no Zenoh endpoint; looked for {address_file(lab.lab)})"
    )


def command_overrides(
    lab: Lab, connect: Sequence[str] = (), listen: Sequence[str] = ()
) -> dict[str, Any]:
    """``reach_overrides`` for a command that may also ``--listen``: its listen endpoints are
    added, and a command that listens can be reached, so an unserved lab is no error for it."""
    try:
        overrides = reach_overrides(lab, connect)
    except LabNotRunning:
        if not listen:
            raise
        overrides = {}
    if listen:
        overrides["listen"] = [*overrides.get("listen", []), *listen]
    return overrides


def reach_description(lab: Lab, connect: Sequence[str] = ()) -> str:
    """Where ``reach_overrides`` looks for the lab, for a 'nothing answered' line."""
    if connect:
        return f"at {', '.join(connect)}"
    address = lookup(lab.lab)
    if address is not None and address.endpoint is not None:
        return f"at {address.endpoint} of {address.describe()}"
    endpoints = [*lab.zenoh.connect, *lab.zenoh.listen]
    return f"at {', '.join(endpoints)}" if endpoints else "by multicast scouting"
