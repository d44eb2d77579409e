"""The floor plan of docs/architecture.md: a module imports its own unit or a lower layer.

A unit is a top-level module or package of nsblab (``nsblab.vision.node`` belongs to ``vision``).
Every import statement counts wherever it stands — inside a function (a lazy import) or under
``if TYPE_CHECKING:`` — and so does ``importlib.import_module("nsblab.…")`` with a literal name.
The command line is the one exception by design: ``nsblab.cli.COMMANDS`` names the command
modules as strings, so ``nsblab --help`` imports none of them; a test checks every name exists.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from functools import cache
from importlib.util import find_spec
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]
PACKAGE = PROJECT / "nsblab"
DOC = PROJECT / "docs" / "architecture.md"

GROUND = ("errors", "logs", "lifecycle")
BASE = ("khepera", "camera_model", "jpeg_tiles", "bus")
SIDES = ("controller", "vision", "driver", "sim_backend", "monitor", "recording")
LAYERS: dict[str, int] = {
    **dict.fromkeys(GROUND, 0),
    "config": 1,
    **dict.fromkeys(BASE, 2),
    **dict.fromkeys(SIDES, 3),
    "experiments": 4,
    "system": 5,
    "cli": 6,
    "__main__": 7,
}
# Units held to a narrower set than "anything lower": the command line reaches the command
# modules only through COMMANDS, and ``python -m nsblab`` only through the command line.
ONLY: dict[str, frozenset[str]] = {"cli": frozenset(GROUND), "__main__": frozenset({"cli"})}


def _module_name(path: Path) -> str:
    """``nsblab/vision/node.py`` → ``nsblab.vision.node``; an ``__init__`` → its package."""
    parts = path.relative_to(PROJECT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> Iterator[tuple[Path, str]]:
    for path in sorted(PACKAGE.rglob("*.py")):
        yield path, _module_name(path)


def _unit(module: str) -> str | None:
    """``nsblab.vision.node`` → ``vision``; the package face ``nsblab`` and non-nsblab → None."""
    parts = module.split(".")
    return parts[1] if parts[0] == "nsblab" and len(parts) > 1 else None


@cache
def _tree_units() -> frozenset[str]:
    return frozenset(u for _, m in _modules() if (u := _unit(m)) is not None)


def _absolute(node: ast.ImportFrom, path: Path, module: str) -> str:
    """The module a ``from … import`` reads, with relative levels resolved against ``module``."""
    if not node.level:
        return node.module or ""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    base = package[: len(package) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def _imports(path: Path, module: str) -> Iterator[tuple[int, str]]:
    """(line, imported module) for every import in the file, at any depth."""
    units = _tree_units()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            target = _absolute(node, path, module)
            if target == "nsblab":  # `from nsblab import vision` reaches the unit itself
                for alias in node.names:
                    unit_named = alias.name in units
                    yield node.lineno, f"nsblab.{alias.name}" if unit_named else target
            else:
                yield node.lineno, target
        elif isinstance(node, ast.Call) and (named := _literal_import(node)) is not None:
            yield node.lineno, named


def _literal_import(call: ast.Call) -> str | None:
    """The module named by ``import_module("…")`` or ``__import__("…")``, else None."""
    func = call.func
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
    if name not in {"import_module", "__import__"} or not call.args:
        return None
    first = call.args[0]
    return first.value if isinstance(first, ast.Constant) and isinstance(first.value, str) else None


def _layer_name(unit: str) -> str:
    return f"layer {LAYERS[unit]} {unit}"


def _violation(src: str, dst: str) -> bool:
    if src in ONLY:
        return dst not in ONLY[src]
    return LAYERS[dst] >= LAYERS[src]


def test_every_unit_has_a_layer() -> None:
    """A new top-level module or package must be placed, here and in docs/architecture.md."""
    units = _tree_units()
    unplaced = sorted(units - set(LAYERS))
    assert not unplaced, f"place {unplaced} in LAYERS of tests/test_layers.py and in {DOC.name}"
    gone = sorted(set(LAYERS) - units)
    assert not gone, f"LAYERS names {gone}, which nsblab/ no longer has"


def test_the_floor_plan_names_every_unit() -> None:
    text = DOC.read_text(encoding="utf-8")
    missing = sorted(u for u in LAYERS if f"`{u}`" not in text)
    assert not missing, f"{DOC.relative_to(PROJECT)} does not name {missing}"


def test_no_module_imports_across_or_up() -> None:
    bad = []
    for path, module in _modules():
        src = _unit(module)
        if src is None or src not in LAYERS:
            continue  # the package face is checked below; an unplaced unit fails above
        for line, target in _imports(path, module):
            dst = _unit(target)
            if dst is None or dst == src or dst not in LAYERS:
                continue
            if _violation(src, dst):
                bad.append(
                    f"{path.relative_to(PROJECT)}:{line} imports {target} "
                    f"({_layer_name(src)} may not import {_layer_name(dst)})"
                )
    assert not bad, "\n".join(bad)


def test_ground_and_the_package_face_import_the_standard_library_only() -> None:
    bad = []
    for path, module in _modules():
        if _unit(module) not in (*GROUND, None):
            continue
        for line, target in _imports(path, module):
            top = target.split(".")[0]
            if top not in sys.stdlib_module_names and top != "__future__":
                bad.append(f"{path.relative_to(PROJECT)}:{line} imports {target} (not stdlib)")
    assert not bad, "\n".join(bad)


def test_every_command_module_exists_below_the_command_line() -> None:
    from nsblab.cli import COMMANDS

    missing = sorted({m for m, _ in COMMANDS.values() if find_spec(m) is None})
    assert not missing, f"nsblab.cli.COMMANDS names modules that do not exist: {missing}"
    misplaced = sorted(
        {m for m, _ in COMMANDS.values() if LAYERS.get(_unit(m) or "", 99) >= LAYERS["cli"]}
    )
    assert not misplaced, f"COMMANDS modules must sit below the command line: {misplaced}"
