"""``nsblab config``: start a lab file from a built-in one, and show what a lab file resolves to.

* ``nsblab config init --from paper lab.yaml`` writes a commented copy of the built-in lab to
  edit (or ``--base``: a short file that says ``base: paper`` and lists what it may change);
* ``nsblab config show lab.yaml [--set FIELD=VALUE …]`` validates the lab file and prints it
  as it resolves: its ``base`` under it, its mission file inlined, its task files absolute.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from nsblab.config.loader import (
    builtin_configs,
    deep_merge,
    parse_set_options,
    read_lab_file,
    resolve_config_path,
    validate_config,
)
from nsblab.errors import UserError

BASE_TEMPLATE = """\
# A lab file on top of the built-in lab {name!r}: every field it does not give is {name}'s.
# Sections merge field by field, a list (robots, cameras, controller.tasks) replaces the base's
# list whole, and a mission given here replaces the base's mission whole.
# See what it resolves to with `nsblab config show {file}`; the fields are in
# nsblab/config/schema.py, the tasks in docs/tasks.md, missions in docs/missions.md.
base: {name}
lab: my-{name}                 # the lab's name (key prefix on the bus, run folders)

# controller:
#   radius_m: 0.35            # a field of a section: the rest of the section stays the base's
#   tasks:                    # a list replaces the base's whole: give every task, in priority
#     - {{type: obstacle_avoidance, safety_distance_m: 0.15}}
#     - {{type: my_task.py:MyTask, robots: [1, 2]}}   # a task file beside this file
# mission: {{file: my-mission.yaml}}                   # a mission file beside this file
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    config = subparsers.add_parser(
        "config",
        help="start a lab file from a built-in one; show what a lab file resolves to",
        description="Write a lab file to start from (init) or print a lab file as it resolves, "
        "its base and mission file included (show).",
    )
    actions = config.add_subparsers(dest="action", metavar="ACTION", required=True)
    init = actions.add_parser(
        "init",
        help="write a lab file to start from: a commented copy of a built-in lab",
        description="Write PATH: a commented copy of the built-in lab --from (default paper), "
        "or with --base a short file that extends it (base: NAME) for you to add fields to.",
    )
    init.add_argument("path", type=Path, help="the lab file to write (not overwritten)")
    known = ", ".join(builtin_configs())
    init.add_argument("--from", dest="source", default="paper", help=f"a built-in lab ({known})")
    init.add_argument(
        "--base", action="store_true", help="write 'base: NAME' and commented examples instead"
    )
    init.set_defaults(func=run_init)
    show = actions.add_parser(
        "show",
        help="validate a lab file and print it as it resolves (base, mission file, task paths)",
    )
    show.add_argument("config", help="lab file: a path or a built-in name")
    show.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE", help="as nsblab sim --set"
    )
    show.set_defaults(func=run_show)


def run_init(args: argparse.Namespace) -> int:
    builtin = builtin_configs().get(args.source)
    if builtin is None:
        known = ", ".join(builtin_configs())
        raise UserError(f"--from {args.source}: not a built-in lab ({known})")
    path: Path = args.path
    if path.exists():
        raise UserError(f"{path}: exists already; not overwritten")
    if args.base:
        text = BASE_TEMPLATE.format(name=args.source, file=path.name)
    else:
        header = (
            f"# Copied from the built-in lab {args.source!r} by `nsblab config init`: edit it.\n"
            "# (Or keep only what you change under `base: "
            f"{args.source}`: `nsblab config init --base`.)\n"
        )
        text = header + builtin.read_text(encoding="utf-8")
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UserError(f"{path}: cannot write: {exc.strerror or exc}") from exc
    print(f"wrote {path} (from {args.source}); try it: nsblab sim --config {path}")
    return 0


def run_show(args: argparse.Namespace) -> int:
    path = resolve_config_path(args.config)
    overrides = parse_set_options(args.set)
    data = deep_merge(read_lab_file(path), overrides)
    source = f"{path.name} (with --set)" if overrides else path.name
    validate_config(data, source=source, base_dir=path.parent)
    print(yaml.safe_dump(data, sort_keys=False, allow_unicode=True), end="")
    return 0
