"""The end conditions of a mission's phases, as a lab file writes them.

A phase ends when its ``until`` holds. A condition is one of

* ``entrapped`` (or ``{entrapped: {tolerance_m: 0.02}}``): the escort criterion of
  ``controller/mission.py`` on the control points, with the mission's tolerance by default;
* ``arrived``: the target has passed every waypoint of its route;
* ``{errors_below: {<task label>: threshold}}``: each named task's error ‖σ_d − σ‖ of the last
  cycle is below its threshold (in the task's units);
* ``{timeout_s: T}``: T seconds on the phase clock (from the phase's first update);
* ``operator``: an operator sent ``nsblab mission next`` during the phase;
* ``never``, ``always``;
* ``{all: [...]}``, ``{any: [...]}``: every one / at least one of the conditions listed.

Any condition may add ``for_s: S``: it must have held continuously for S seconds. A bare string
is the condition with its defaults (``arrived`` is ``{arrived: true}``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

LEAVES = ("entrapped", "arrived", "errors_below", "timeout_s", "operator", "never", "always")
GROUPS = ("all", "any")
KINDS = (*LEAVES, *GROUPS)


@dataclass(frozen=True)
class Condition:
    """One node of an ``until`` tree; ``path`` (``until.all[1]``) identifies it in snapshots."""

    kind: str
    path: str = "until"
    for_s: float = 0.0
    tolerance_m: float | None = None  # entrapped
    thresholds: tuple[tuple[str, float], ...] = ()  # errors_below, in the file's order
    timeout_s: float | None = None
    parts: tuple[Condition, ...] = ()  # all / any

    def nodes(self) -> Iterator[Condition]:
        """This node and every node below it, depth first."""
        yield self
        for part in self.parts:
            yield from part.nodes()

    def task_labels(self) -> list[str]:
        """The task labels every ``errors_below`` below names."""
        return [name for node in self.nodes() for name, _ in node.thresholds]

    def uses(self, kind: str) -> bool:
        return any(node.kind == kind for node in self.nodes())

    def text(self) -> str:
        """A short English reading: ``arrived and entrapped``, ``rendezvous < 0.05 for 1 s``."""
        if self.kind in GROUPS:
            inner = f" {'and' if self.kind == 'all' else 'or'} ".join(
                f"({p.text()})" if p.kind in GROUPS else p.text() for p in self.parts
            )
        elif self.kind == "errors_below":
            inner = ", ".join(f"{name} < {value:g}" for name, value in self.thresholds)
        elif self.kind == "timeout_s":
            inner = f"{self.timeout_s:g} s"
        elif self.kind == "entrapped" and self.tolerance_m is not None:
            inner = f"entrapped within {self.tolerance_m:g} m"
        else:
            inner = self.kind
        return f"{inner} for {self.for_s:g} s" if self.for_s else inner

    def to_data(self) -> Any:
        """The lab-file form, which ``parse_condition`` reads back to an equal condition."""
        if self.kind in GROUPS:
            value: Any = [p.to_data() for p in self.parts]
        elif self.kind == "errors_below":
            value = dict(self.thresholds)
        elif self.kind == "timeout_s":
            value = self.timeout_s
        elif self.kind == "entrapped" and self.tolerance_m is not None:
            value = {"tolerance_m": self.tolerance_m}
        else:
            if not self.for_s:
                return self.kind
            value = True
        return {self.kind: value, **({"for_s": self.for_s} if self.for_s else {})}


def parse_condition(data: Any, path: str = "") -> Condition:
    """The condition ``data`` writes; ValueError naming the sub-field (``all[1].timeout_s``)
    below ``path`` (the lab file's own error already names ``…until``)."""
    if isinstance(data, Condition):
        return data
    if isinstance(data, str):
        data = {data: True}
    if not isinstance(data, dict):
        raise ValueError(
            f"{path or 'until'}: a condition is a name ({', '.join(KINDS)}) or a mapping"
        )
    keys = [k for k in data if k != "for_s"]
    if len(keys) != 1 or keys[0] not in KINDS:
        raise ValueError(
            f"{path or 'until'}: needs exactly one of {', '.join(KINDS)} (and optionally for_s), "
            f"got {', '.join(map(str, keys)) or 'none'}"
        )
    kind, value = keys[0], data[keys[0]]
    here = _join(path, kind)
    fields: dict[str, Any] = {
        "for_s": _seconds(data.get("for_s", 0.0), _join(path, "for_s"), zero=True)
    }
    if kind in GROUPS:
        if not isinstance(value, list) or not value:
            raise ValueError(f"{here}: must be a non-empty list of conditions")
        fields["parts"] = tuple(parse_condition(v, f"{here}[{i}]") for i, v in enumerate(value))
    elif kind == "errors_below":
        if not isinstance(value, dict) or not value:
            raise ValueError(f"{here}: must map task labels to error thresholds")
        fields["thresholds"] = tuple(
            (str(name), _seconds(v, f"{here}.{name}", zero=False, unit="a positive threshold"))
            for name, v in value.items()
        )
    elif kind == "timeout_s":
        fields["timeout_s"] = _seconds(value, here, zero=False)
    elif kind == "entrapped" and isinstance(value, dict):
        extra = sorted(set(value) - {"tolerance_m"})
        if extra:
            raise ValueError(f"{here}.{extra[0]}: unknown field")
        if "tolerance_m" in value:
            fields["tolerance_m"] = _seconds(
                value["tolerance_m"], f"{here}.tolerance_m", zero=False, unit="> 0 m"
            )
    elif value is not True:
        raise ValueError(f"{here}: write it as '{kind}' or {{{kind}: true}}")
    return Condition(kind, path or "until", **fields)


def _join(path: str, part: str) -> str:
    return f"{path}.{part}" if path else part


def _seconds(value: Any, path: str, *, zero: bool, unit: str = "seconds") -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or value < 0 or (value == 0 and not zero):
        bound = ">= 0" if zero else "> 0"
        raise ValueError(f"{path}: must be a number {bound} ({unit}), got {value!r}")
    return float(value)
