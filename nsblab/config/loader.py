"""Loading a lab file: YAML → the typed schema, with errors that name the file and the field."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from nsblab.config.schema import Lab
from nsblab.errors import UserError

BUILTIN_DIR = Path(__file__).parent / "builtin"


class ConfigError(UserError, ValueError):
    """A lab file that cannot be read or does not validate; the message names file and field."""


def builtin_configs() -> dict[str, Path]:
    """The configs shipped with nsblab, by name (``paper``, ``demo``, …)."""
    return {p.stem: p for p in sorted(BUILTIN_DIR.glob("*.yaml"))}


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A path as given, or the built-in config of that name."""
    path = Path(name_or_path)
    if path.exists():
        return path
    builtin = builtin_configs().get(str(name_or_path))
    if builtin is not None:
        return builtin
    known = ", ".join(builtin_configs())
    raise ConfigError(f"{name_or_path}: no such file, and not a built-in config ({known})")


def load_config(name_or_path: str | Path = "paper", overrides: dict[str, Any] | None = None) -> Lab:
    """Read and validate a lab file (a path or a built-in name), deep-merging any overrides."""
    path = resolve_config_path(name_or_path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        line = f" (line {where.line + 1})" if where is not None else ""
        raise ConfigError(
            f"{path.name}: not valid YAML{line}: {getattr(exc, 'problem', exc)}"
        ) from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path.name}: the top level must be a mapping of sections")
    data = inline_mission_file(data, path.parent, path.name)
    if overrides:
        data = deep_merge(data, overrides)
    return validate_config(data, source=path.name, base_dir=path.parent)


def inline_mission_file(data: dict[str, Any], base_dir: Path, source: str) -> dict[str, Any]:
    """``mission: {file: PATH}`` replaced by that file's mission (PATH relative to base_dir, else
    to the built-in configs' folder, as ``missions/paper-escort.yaml``).

    The mission file is a mapping of mission fields, or of a ``mission:`` section; fields
    written beside ``file`` override it.
    """
    mission = data.get("mission")
    if not isinstance(mission, dict) or "file" not in mission:
        return data
    name = mission["file"]
    path = base_dir / str(name)
    if not path.is_file():  # a copy of a built-in lab still finds the built-in mission
        path = BUILTIN_DIR / str(name) if (BUILTIN_DIR / str(name)).is_file() else path
    if not isinstance(name, str) or not path.is_file():
        raise ConfigError(f"{source}: mission.file: no such mission file {str(path)!r}")
    spec = read_mission_file(path)
    rest = {k: v for k, v in mission.items() if k != "file"}
    return {**data, "mission": deep_merge(spec, rest)}


def read_mission_file(path: Path) -> dict[str, Any]:
    """A mission file: a mapping of mission fields, or of a ``mission:`` section."""
    if not path.is_file():
        raise ConfigError(f"{path}: no such mission file")
    try:
        spec = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path.name}: cannot read the mission file: {exc}") from exc
    if isinstance(spec, dict) and isinstance(spec.get("mission"), dict):
        spec = spec["mission"]
    if not isinstance(spec, dict):
        raise ConfigError(f"{path.name}: a mission file is a mapping of mission fields")
    return spec


def with_mission(lab: Lab, mission: dict[str, Any], source: str) -> Lab:
    """``lab`` with ``mission`` in place of its own mission section (not merged into it)."""
    data = lab.model_dump(mode="python")
    data["robot_defaults"] = dict(lab.robot_defaults)
    data["mission"] = mission
    return validate_config(data, source=source)


def validate_config(
    data: dict[str, Any], source: str = "<config>", base_dir: Path | None = None
) -> Lab:
    """Validate a mapping against the schema; the first error becomes one clear line.

    ``base_dir``: where a task's ``path/file.py:Class`` is looked for (the lab file's folder;
    None: the working directory)."""
    try:
        return Lab.model_validate(data, context={"base_dir": base_dir})
    except ValidationError as exc:
        raise ConfigError(_first_error(exc, source)) from exc


def deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra`` merged in: nested mappings merge, everything else replaces."""
    merged = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def field_path(loc: tuple[str | int, ...]) -> str:
    """``('controller', 'tasks', 2, 'gain')`` → ``controller.tasks[2].gain``.

    Pydantic also names the union member it tried (``goal.XY.y``, ``list[XY]``,
    ``literal['target']``); the user never wrote those parts, so they are dropped."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif not _union_member(part):
            out += f".{part}" if out else part
    return out or "(top level)"


def _union_member(part: str) -> bool:
    return part[:1].isupper() or "[" in part or part.startswith("literal")


def _first_error(exc: ValidationError, source: str) -> str:
    err = exc.errors(include_url=False)[0]
    return f"{source}: {field_path(tuple(err['loc']))}: {_reason(err)}"


def _reason(err: dict[str, Any]) -> str:
    ctx = err.get("ctx") or {}
    kind = err["type"]
    simple = {
        "greater_than": "must be > {gt}",
        "greater_than_equal": "must be >= {ge}",
        "less_than": "must be < {lt}",
        "less_than_equal": "must be <= {le}",
        "extra_forbidden": "unknown field",
        "missing": "required field is missing",
        "too_short": "must have at least {min_length} item(s)",
        "string_too_short": "must not be empty",
    }
    if kind in simple:
        return simple[kind].format(**ctx)
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected')} (got {err.get('input')!r})"
    if kind == "union_tag_invalid":
        return f"unknown task type {ctx.get('tag')!r}; expected one of {ctx.get('expected_tags')}"
    message = str(err["msg"])
    return message.removeprefix("Value error, ")
