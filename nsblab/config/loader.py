"""Loading a lab file: YAML → the typed schema, with errors that name the file and the field."""

from __future__ import annotations

import re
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


def load_config(
    name_or_path: str | Path = "paper",
    overrides: dict[str, Any] | None = None,
    mission: str | Path | None = None,
    overrides_source: str = "overrides",
) -> Lab:
    """Read and validate a lab file (a path or a built-in name): its ``base`` under it, then
    ``mission`` (a mission file) in place of its own mission, then any ``overrides``
    deep-merged (``overrides_source`` names them in errors, as ``--set``)."""
    path = resolve_config_path(name_or_path)
    data = read_lab_file(path)
    sources: dict[str, str] = {}
    if mission is not None:
        data = {**data, "mission": read_mission_file(Path(mission))}
        sources["mission"] = Path(mission).name
    source = path.name
    if overrides:
        data = deep_merge(data, overrides)
        source = f"{path.name} (with {overrides_source})"
    return validate_config(data, source=source, base_dir=path.parent, sources=sources)


def read_lab_file(path: Path, _bases: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A lab file's data as the schema reads it: its ``base`` lab (a built-in name or a path
    relative to it) with the file's own fields deep-merged on top, its ``mission: {file: …}``
    inlined, and every relative task file (``type: tasks.py:Class``) made absolute against the
    folder of the file that names it, so a copy of the data read elsewhere finds the same file.

    Sections merge key by key, a list replaces the base's list whole, and a ``mission`` given
    replaces the base's mission whole (its phases and route belong together)."""
    data = _read_yaml_mapping(path)
    data = inline_mission_file(data, path.parent, path.name)
    data = absolute_task_paths(data, path.parent)
    if "base" not in data:
        return data
    base = data.pop("base")
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path.name}: base: must be a built-in lab name or a lab file path")
    base_path = path.parent / base
    if not (base_path.suffix in (".yaml", ".yml") and base_path.is_file()):
        base_path = builtin_configs().get(base, base_path)
    if not base_path.is_file():
        known = ", ".join(builtin_configs())
        raise ConfigError(
            f"{path.name}: base: {base!r} is neither a lab file beside it nor a built-in lab "
            f"({known})"
        )
    resolved = base_path.resolve()
    if resolved in _bases or resolved == path.resolve():
        raise ConfigError(f"{path.name}: base: {base!r} leads back to itself")
    under = read_lab_file(base_path, (*_bases, path.resolve()))
    if "mission" in data:
        under.pop("mission", None)
    return deep_merge(under, data)


def _read_yaml_mapping(path: Path) -> dict[str, Any]:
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
    return data


def absolute_task_paths(data: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    """``data`` with the relative ``path/file.py:Class`` task types of ``controller.tasks`` and
    of ``mission.phases[*].tasks`` made absolute against ``base_dir``; the rest as it was."""
    out = dict(data)
    controller = out.get("controller")
    if isinstance(controller, dict) and isinstance(controller.get("tasks"), list):
        out["controller"] = {**controller, "tasks": _absolute(controller["tasks"], base_dir)}
    mission = out.get("mission")
    if isinstance(mission, dict) and isinstance(mission.get("phases"), list):
        out["mission"] = absolute_phase_task_paths(mission, base_dir)
    return out


def absolute_phase_task_paths(mission: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    """A mission mapping with its phases' relative task files made absolute (``base_dir``)."""
    phases = mission.get("phases")
    if not isinstance(phases, list):
        return mission
    fixed = [
        {**p, "tasks": _absolute(p["tasks"], base_dir)}
        if isinstance(p, dict) and isinstance(p.get("tasks"), list)
        else p
        for p in phases
    ]
    return {**mission, "phases": fixed}


def _absolute(tasks: list[Any], base_dir: Path) -> list[Any]:
    return [
        {**t, "type": absolute_task_type(t["type"], base_dir)}
        if isinstance(t, dict) and isinstance(t.get("type"), str)
        else t
        for t in tasks
    ]


def absolute_task_type(type_name: str, base_dir: Path) -> str:
    """``tasks.py:Class`` → ``/abs/dir/tasks.py:Class``; built-in names and ``package.module:
    Class`` unchanged."""
    module, colon, cls = type_name.partition(":")
    if not colon or not module.endswith(".py") or Path(module).is_absolute():
        return type_name
    return f"{(base_dir / module).resolve()}:{cls}"


def inline_mission_file(data: dict[str, Any], base_dir: Path, source: str) -> dict[str, Any]:
    """``mission: {file: PATH}`` replaced by that file's mission (PATH relative to base_dir, else
    to the built-in configs' folder, as ``missions/paper-escort.yaml``).

    The mission file is a mapping of mission fields, or of a ``mission:`` section; fields
    written beside ``file`` override it. Its tasks' relative files are relative to it.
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
    """A mission file: a mapping of mission fields, or of a ``mission:`` section; its phases'
    relative task files made absolute against its folder."""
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
    return absolute_phase_task_paths(spec, path.parent)


def validate_config(
    data: dict[str, Any],
    source: str = "<config>",
    base_dir: Path | None = None,
    sources: dict[str, str] | None = None,
) -> Lab:
    """Validate a mapping against the schema; the first error becomes one clear line.

    ``base_dir``: where a task's relative ``path/file.py:Class`` still in ``data`` is looked
    for (the lab file's folder; None: the working directory). ``sources`` names the file a
    top-level section came from when it is not ``source`` (``{"mission": "mission.yaml"}``)."""
    try:
        return Lab.model_validate(data, context={"base_dir": base_dir})
    except ValidationError as exc:
        raise ConfigError(_first_error(exc, source, sources or {})) from exc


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


def _first_error(exc: ValidationError, source: str, sources: dict[str, str]) -> str:
    err = exc.errors(include_url=False)[0]
    loc, reason = tuple(err["loc"]), _reason(err)
    qualified = not loc and _NAMES_A_FIELD.match(reason)  # a whole-file check naming its field
    section = str(loc[0]) if loc else (qualified.group(1) if qualified else "")
    where = sources.get(section, source)
    return f"{where}: {reason}" if qualified else f"{where}: {field_path(loc)}: {reason}"


_NAMES_A_FIELD = re.compile(r"([a-z_]+)[.\[][^ ]*: ")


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


def parse_set_options(items: list[str]) -> dict[str, Any]:
    """``--set`` options (``controller.radius_m=0.35``, a dotted field and a YAML value) as one
    overrides mapping; ConfigError naming a malformed option."""
    overrides: dict[str, Any] = {}
    for item in items:
        field, equals, text = item.partition("=")
        keys = field.strip().split(".")
        if not equals or not all(k.strip() for k in keys):
            raise ConfigError(f"--set {item!r}: write FIELD=VALUE, e.g. controller.radius_m=0.35")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML: {exc}") from exc
        for key in reversed(keys):
            value = {key.strip(): value}
        overrides = deep_merge(overrides, value)
    return overrides
