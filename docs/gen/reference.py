"""Reference pages generated from the code: the CLI (argparse), the site file schema (the msgspec
tables of :mod:`teop_hw.config` and the ``[security]`` spec), the number ranges
(:data:`teop_hw.model.LIMITS`), the event kinds and the invariants (:mod:`teop_hw.checker`), and
the module map. ``hooks.py`` puts them into the pages where a ``<!-- gen:NAME ARG -->`` marker
stands; tests/test_docs.py calls them directly.

What the code does not say (what a field means, where a range applies) is written here, keyed by
the code's own names, and a name without its words is an error, so a new field, range or event
kind cannot reach the docs undocumented.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import pkgutil
import re
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import msgspec

import drivers
from teop_hw import checker, config, events, programs, security_spec
from teop_hw import event_catalogue as catalogue
from teop_hw.cli import build_parser
from teop_hw.model import LIMITS

ROOT = Path(__file__).resolve().parents[2]


class DocsError(Exception):
    """A name of the code that the docs do not cover (or a marker that names nothing)."""


def _cell(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


# -- the command line -------------------------------------------------------------------------------------------


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> Iterable[
        tuple[tuple[str, ...], argparse.ArgumentParser, str]]:
    """(words after ``teop``, parser, one-line help) of every command and sub-command, depth first."""
    for action in parser._actions:  # argparse keeps its sub-commands only here
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield (*path, name), sub, helps.get(name, "")
                yield from _commands(sub, (*path, name))


def command_names() -> list[str]:
    """Every ``teop ...`` command line the parser knows, e.g. ``teop fleet clear``."""
    return [" ".join(("teop", *words)) for words, _, _ in _commands(build_parser())]


def _option_row(action: argparse.Action) -> str | None:
    if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)) or action.help == argparse.SUPPRESS:
        return None
    choices = "{" + ",".join(map(str, action.choices)) + "}" if action.choices else ""
    if action.option_strings:
        name = ", ".join(action.option_strings)
        if action.nargs != 0:
            name += f" {action.metavar or choices or action.dest.upper()}"
    else:
        name = str(action.metavar or choices or action.dest)
    default = action.default
    shown = "" if default in (None, False, [], argparse.SUPPRESS) or action.nargs == 0 else f"`{default}`"
    return f"| `{_cell(name)}` | {shown} | {_cell(action.help or '')} |"


def cli_reference(_: str = "") -> str:
    """A section per command: its description, usage and options, as ``--help`` prints them."""
    out: list[str] = []
    for words, sub, help_ in _commands(build_parser()):
        sub.formatter_class = lambda prog: argparse.HelpFormatter(prog, width=100)
        title = " ".join(("teop", *words))
        out += [f"{'#' * min(2 + len(words), 5)} {title}", ""]  # under the page's "Command reference"
        desc = sub.description or help_
        if desc:
            out += [desc, ""]
        out += ["```text", sub.format_usage().strip(), "```", ""]
        rows = [r for r in map(_option_row, sub._actions) if r]
        if rows:
            out += ["| argument | default | meaning |", "| --- | --- | --- |", *rows, ""]
        if sub.epilog and not words[1:] and sub.epilog != build_parser().epilog:
            out += [sub.epilog, ""]
    return "\n".join(out)


# -- the site file --------------------------------------------------------------------------------------------

# (table as written in a site file, its schema) in the order a site file is read
TABLES: list[tuple[str, type]] = [
    ("[site]", config.SiteTable),
    ("[migration]", config.MigrationTable),
    ("[distributor]", config.DistributorTable),
    ("[world]", config.WorldTable),
    ("[[resources]]", config.ResourceTable),
    ("[[tasks]]", config.TaskTable),
    ("[[nodes]]", config.NodeTable),
    ("[[jobs]]", config.JobTable),
    ("[[script]]", config.ScriptTable),
    ("[security]", security_spec.SecuritySpec),
]

FIELD_DOCS: dict[str, str] = {
    "site.name": "the site's id; names its keys (`teop/<name>`) and its log files",
    "site.prefix": "the key prefix of every Zenoh key of the site (default `teop/<name>`), so two sites on "
                   "one network never mix",
    "site.time_scale": "multiplies every duration (0.1 runs ten times faster)",
    "site.description": "free text",
    "migration.ack_timeout_s": "hand-over acknowledgement timeout",
    "migration.lease_s": "a robot cut off from J_Dist this long stops and holds its task",
    "migration.safety_delay_s": "then J_Dist waits this much more before it re-issues its agents",
    "migration.backoff_base_s": "dwell of an unmatched agent after its first full round without a match",
    "migration.backoff_max_s": "cap of the doubling dwell (>= `backoff_base_s`)",
    "migration.policy": "`guided` (agents head for the robot whose beacon shows their state) or "
                        "`conscientious` (the paper's walk, least recently visited neighbour first)",
    "distributor.neighbours": "the nodes J_Dist releases agents to",
    "distributor.on_task_failure": "`hold` (a failed task's zones stay held until `teop fleet clear`) or "
                                   "`release` (they go back to the ledger at once)",
    "world.layout": "the floor: `paper-testbed` (the paper's Fig. 5a) or `drive-through` (every shipped "
                    "warehouse)",
    "world.seed": "the world's random seed",
    "world.noise": "sensor noise (standard deviation, cm)",
    "world.physics_hz": "physics steps per simulated second",
    "world.items": "items on the shelves",
    "world.charger": "a charger in the bay (robots below their threshold charge there)",
    "resources.id": "the resource's id",
    "resources.description": "free text",
    "resources.handoff": "a spot where one task ends and the next begins: held by both, released mid-task "
                         "by the second",
    "resources.physical": "a place on the floor (kept held while a robot lost in it may stand there); "
                          "`false` for a data lock",
    "tasks.id": "the task's id",
    "tasks.resources": "the resources the task needs (at least one)",
    "tasks.duration_s": "nominal duration",
    "tasks.program": "the task program: a list of steps of the step language",
    "tasks.description": "free text",
    "tasks.idempotent": "safe to run again on another robot if its robot is lost mid-task",
    "nodes.id": "the node's id",
    "nodes.kind": "`robot`, `resource` or `relay`",
    "nodes.neighbours": "the nodes it links to (links are two-way)",
    "nodes.driver": "robot nodes only: `timed`, `sim`, `world`, `nxt`, `serial`, `ble`, `ros2`",
    "nodes.options": "the driver's own options (see Drivers and robots)",
    "nodes.resource": "the resource this node embodies (resource nodes)",
    "nodes.description": "free text",
    "nodes.battery_threshold_mv": "never start a job below this battery level",
    "nodes.rejoin_mv": "rejoin the pool once charged to this level (>= the threshold)",
    "jobs.id": "the job's id (with `count`: `<id>-1` .. `<id>-N`)",
    "jobs.count": "copies of the job",
    "jobs.sequences": "one or more independent sequences of task ids",
    "jobs.tasks": "instead of `sequences`: the job's tasks, ordered by `after`",
    "jobs.after": "with `tasks`: each task's predecessors (Kahn's algorithm; one predecessor at most)",
    "jobs.description": "free text",
    "script.when": "fire on an event: its `kind` and any fields it must carry",
    "script.at_s": "or fire this many seconds after the start",
    "script.delay_s": "wait this much after the event",
    "script.edit": "action: an on-the-fly edit (`kind`, `task`, `after`, ...)",
    "script.drain": "action: this robot leaves the pool once its job is done",
    "script.resume": "action: this robot comes back into the pool",
    "script.start": "action: this robot's host comes up (a robot joining)",
    "script.description": "free text",
    "security.mode": "`off` (default), `sign` (Ed25519 under the site CA) or `hmac` (the site's shared secret)",
    "security.keys": "this PC's key directory (`TEOP_KEYS=DIR` overrides it)",
    "security.tls": "Zenoh over TLS with mutual authentication (endpoints `tls/HOST:PORT`)",
    "security.acl": "the routers' access control by certificate name (default deny)",
    "security.pcs": "the nodes of each PC not named after its node (`{ pc1 = [\"R1\", \"R2\"] }`)",
    "security.routers": "certificate names that may be a router of the site",
    "security.max_payload": "largest message payload, bytes",
    "security.max_depth": "deepest JSON nesting of a payload",
    "security.skew_s": "how far a message's timestamp may be from the receiver's clock",
    "security.rate_per_s": "messages a second per (signer, incarnation)",
    "security.burst": "burst allowance of `rate_per_s`",
    "security.fresh_per_s": "a second per signer, times its nodes: messages of incarnations not seen yet",
    "security.fresh_burst": "burst allowance of `fresh_per_s`",
    "security.signer_windows": "incarnations kept per signer (least recently used dropped)",
    "security.start_grace_s": "clock lag a just-restarted receiver forgives",
}


@dataclass(frozen=True)
class Field:
    table: str
    name: str
    type: str
    default: str
    meaning: str


def _type_name(tp: Any) -> tuple[str, str]:
    """(TOML type, range or pattern) of an annotation."""
    rng = ""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        base, *metas = typing.get_args(tp)
        for m in metas:
            limit = (getattr(m, "extra", None) or {}).get("limit")
            if limit is not None:
                rng = limit.describe()
            elif any(getattr(m, b, None) is not None for b in ("ge", "gt", "le", "lt")):
                lo = f">= {m.ge}" if m.ge is not None else f"> {m.gt}" if m.gt is not None else ""
                hi = f"<= {m.le}" if m.le is not None else f"< {m.lt}" if m.lt is not None else ""
                rng = " and ".join(x for x in (lo, hi) if x)
            elif getattr(m, "pattern", None):
                rng = "an id" if m.pattern == config.ID_PATTERN else f"pattern `{m.pattern}`"
            elif getattr(m, "max_length", None) and not rng:
                rng = f"at most {m.max_length}"
        return _type_name(base)[0], rng
    if origin in (typing.Union, types.UnionType):
        parts = [_type_name(a) for a in typing.get_args(tp) if a is not type(None)]
        return " or ".join(p[0] for p in parts), next((p[1] for p in parts if p[1]), "")
    if origin is typing.Literal:
        return "one of " + ", ".join(f"`{a!r}`" if isinstance(a, str) else str(a) for a in typing.get_args(tp)), ""
    if origin in (list, tuple):
        inner = _type_name(typing.get_args(tp)[0])
        return f"list of {inner[0]}", inner[1]
    if origin in (dict, Mapping) or tp is dict:
        return "table", ""
    names = {str: "string", int: "integer", float: "number", bool: "boolean", Path: "path", Any: "any"}
    return names.get(tp, getattr(tp, "__name__", str(tp))), rng


def _fields_of(schema: type) -> list[tuple[str, Any, Any]]:
    """(name, annotation, default or NODEFAULT) of a msgspec Struct or a dataclass; a nested dataclass
    (the ``[security]`` bounds) is flattened, as its fields are written in the same table."""
    if isinstance(schema, type) and issubclass(schema, msgspec.Struct):
        hints = typing.get_type_hints(schema, include_extras=True)
        return [(f.name, hints[f.name], f.default) for f in msgspec.structs.fields(schema)]
    hints = typing.get_type_hints(schema, include_extras=True)
    out: list[tuple[str, Any, Any]] = []
    for f in dataclasses.fields(schema):
        if dataclasses.is_dataclass(hints[f.name]):  # the bounds a [security] table may set (keys.parse_security)
            out += [row for row in _fields_of(hints[f.name]) if row[0] in security_spec.LIMIT_FIELDS]
        else:
            out.append((f.name, hints[f.name], f.default))
    return out


def site_fields() -> list[Field]:
    """Every field of every site file table, with its type, default and meaning."""
    out, missing = [], []
    for table, schema in TABLES:
        key = table.strip("[]")
        for name, tp, default in _fields_of(schema):
            tname, rng = _type_name(tp)
            if default is msgspec.NODEFAULT or default is dataclasses.MISSING:
                shown = "required"
            elif default is None:
                shown = "none"
            elif default == "":
                shown = '`""`'
            else:
                shown = f"`{str(default).lower() if isinstance(default, bool) else default}`"
            meaning = FIELD_DOCS.get(f"{key}.{name}")
            if meaning is None:
                missing.append(f"{key}.{name}")
                continue
            out.append(Field(table, name, tname + (f" ({rng})" if rng else ""), shown, meaning))
    if missing:
        raise DocsError(f"docs/gen/reference.py FIELD_DOCS: no meaning for {', '.join(missing)}")
    return out


def site_reference(_: str = "") -> str:
    out: list[str] = []
    fields = site_fields()
    for table, _schema in TABLES:
        out += [f"## `{table}`", "", "| field | type | default | meaning |", "| --- | --- | --- | --- |"]
        out += [f"| `{f.name}` | {_cell(f.type)} | {_cell(f.default)} | {_cell(f.meaning)} |"
                for f in fields if f.table == table]
        out.append("")
    return "\n".join(out)


# -- driver options ------------------------------------------------------------------------------------------


def _attribute_docs(cls: type) -> dict[str, str]:
    """The docstrings written under the fields of ``cls`` and its bases (the string after a field), read
    from their source: what the field means, in the code's own words."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        module = getattr(klass, "__module__", "")
        if not module.startswith("drivers"):
            continue
        tree = ast.parse((ROOT / Path(*module.split("."))).with_suffix(".py").read_text(encoding="utf-8"))
        node = next((n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == klass.__name__), None)
        body = node.body if node else []
        for field, doc in zip(body, body[1:]):
            if (isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name)
                    and isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant)
                    and isinstance(doc.value.value, str)):
                docs[field.target.id] = re.sub(r"\s+", " ", doc.value.value.strip())
    return docs


# What an option means where the options model has no docstring under it (the drivers' own words where
# they say it elsewhere: a class docstring, the README's driver list)
OPTION_DOCS: dict[str, str] = {
    "bay_count": "a program parameter: `count = \"$bay_count\"` parks each robot in its own slot",
    "data_size": "elements of the emulation tasks' data",
    "seed": "the emulation tasks' random seed (default: the robot's id)",
    "battery_mv": "the battery's level (a `timed` robot's stays fixed; an emulated or simulated one starts there)",
    "fail_op": "an op that always fails on this robot: fault injection for drills and tests",
    "slot": "the robot's bay slot in the world (1, 2, ...)",
    "drain_mv_per_s": "how fast the battery drains while the robot works",
    "call_timeout_s": "longest wait for one reply before the link counts as lost",
    "link_timeout_s": "how long a call waits for a lost link to come back before the task fails",
    "reconnect_max_s": "ceiling of the reconnect back-off (it starts at 0.1 s and doubles)",
    "cmd_vel": "the velocity topic (geometry_msgs/Twist)",
    "odom": "the odometry topic (nav_msgs/Odometry)",
    "scan": "the laser scan topic (sensor_msgs/LaserScan)",
    "battery_state": "the battery topic (sensor_msgs/BatteryState, V to mV)",
    "left_deg": "scan angle read as the range to the left",
    "right_deg": "scan angle read as the range to the right",
    "home_y": "see `home_x`",
    "home_heading": "see `home_x`",
    "backend": "how the brick is reached: `devfile` (an rfcomm binding, recommended), `usb`, or `bluetooth` "
               "(Python's own RFCOMM socket; needs `host`)",
    "left_motor": "the left wheel's motor port",
    "right_motor": "the right wheel's motor port",
    "claw_motor": "the claw's motor port (none: no claw)",
    "claw_power": "the claw motor's power, %",
    "claw_deg": "how far the claw motor turns to open or close",
    "ultrasonic_port": "the ultrasonic looking ahead (none: no range ahead)",
    "side": "the side the side range sensor looks to",
    "touch_port": "the touch sensor's input port",
    "light_left_port": "see `light_right_port`",
    "baud": "the serial port's speed",
    "address": "the peripheral's Bluetooth address",
    "scan_timeout_s": "how long to scan for the advertised `name`",
}


def driver_options(_: str = "") -> str:
    """A table per driver of ``drivers.REGISTRY``: each option of its typed model, with its type and
    range, default and (where the code says it) meaning."""
    out: list[str] = []
    for name, entry in drivers.REGISTRY.items():
        docs = _attribute_docs(entry.options)
        extra = f" (extra `[{entry.extra}]`)" if entry.extra else ""
        out += [f"### `driver = \"{name}\"`{extra}", "", f"Options model: `{entry.options.__name__}`.", "",
                "| option | type | default | meaning |", "| --- | --- | --- | --- |"]
        for field, tp, default in _fields_of(entry.options):
            tname, rng = _type_name(tp)
            shown = ("required" if default is msgspec.NODEFAULT else "none" if default is None
                     else f"`{str(default).lower() if isinstance(default, bool) else default}`")
            out.append(f"| `{field}` | {_cell(tname + (f' ({rng})' if rng else ''))} | {_cell(shown)} | "
                       f"{_cell(docs.get(field) or OPTION_DOCS.get(field, ''))} |")
        out.append("")
    return "\n".join(out)


# -- the step language ---------------------------------------------------------------------------------------


def step_arguments(_: str = "") -> str:
    """Every op of ``teop_hw.programs.OPS`` and each argument the loader takes, with its type, choices or
    range and whether it is required."""
    names = {str: "string", bool: "boolean", list: "list", int: "integer", float: "number"}
    rows = []
    for op, args in programs.OPS.items():
        if not args:
            rows.append(f"| `{op}` | (none) | | |")
        for arg, spec in args.items():
            kinds = spec.kind if isinstance(spec.kind, tuple) else (spec.kind,)
            option = str in kinds and len(kinds) > 1  # a number, or "$name" of a robot option
            kind = " or ".join(dict.fromkeys("number" if k in (int, float) and int in kinds and float in kinds
                                             else names.get(k, k.__name__) for k in kinds if not (option and k is str)))
            if option:
                kind += " or `\"$option\"` (a robot option)"
            what = ", ".join(f"`{c}`" for c in spec.choices) if spec.choices else \
                spec.limit.describe() if spec.limit else ""
            rows.append(f"| `{op}` | `{arg}` | {_cell(kind + (f': {what}' if what else ''))} | "
                        f"{'required' if spec.required else ''} |")
    return "\n".join(["| op | argument | type and range | required |", "| --- | --- | --- | --- |", *rows])


# -- number ranges -------------------------------------------------------------------------------------------

LIMIT_WHERE: dict[str, str] = {
    "time_scale": "`[site] time_scale`; `--time-scale` (run, tui, host, bench sequence)",
    "duration_s": "`[[tasks]] duration_s`; `teop edit --duration`",
    "ack_timeout_s": "`[migration] ack_timeout_s`",
    "lease_s": "`[migration] lease_s`",
    "safety_delay_s": "`[migration] safety_delay_s`",
    "backoff_base_s": "`[migration] backoff_base_s`",
    "backoff_max_s": "`[migration] backoff_max_s` (and >= `backoff_base_s`)",
    "seed": "`[world] seed`",
    "noise": "`[world] noise` (sensor noise, standard deviation)",
    "physics_hz": "`[world] physics_hz`",
    "items": "`[world] items`",
    "battery_mv": "`battery_threshold_mv`, `rejoin_mv` of robot nodes (`rejoin_mv` >= the threshold)",
    "count": "`[[jobs]] count` (and at most 10000 jobs in a file)",
    "at_s": "`[[script]] at_s`",
    "delay_s": "`[[script]] delay_s`",
    "seconds": "`wait` step: `seconds`",
    "value": "`add`, `sub`, `div` steps: `value` (`div`: not 0)",
    "distance_cm": "`drive`, `follow_wall` steps: `distance_cm`",
    "cm": "`drive` step: `cm`",
    "speed_pct": "motion steps: `speed_pct`",
    "angle_deg": "`turn` step: `angle_deg`",
    "timeout_s": "motion steps: `timeout_s`",
    "step_count": "motion steps: `count` (or `\"$option\"`)",
    "run_timeout_s": "`teop run --timeout`, `teop submit --timeout`",
    "snapshot_at_s": "`teop run --snapshot-at`",
    "tolerance_s": "`teop check --tolerance`",
    "processes": "`--processes`",
    "robots": "`teop run --robots`",
    "port": "`teop run --port`, `teop tui --port`",
    "bench_seconds": "`teop bench`: `--task-seconds`, `--interval`, `--seconds`",
    "bench_count": "`teop bench`: `--jobs`, `--tasks`, `--edits`, `--agents`",
    "relays": "`teop bench idle --relays`",
}


def limits_table(_: str = "") -> str:
    missing = [name for name in LIMITS if name not in LIMIT_WHERE]
    if missing:
        raise DocsError(f"docs/gen/reference.py LIMIT_WHERE: no place given for {', '.join(missing)}")
    rows = [f"| `{name}` | {_cell(LIMIT_WHERE[name])} | {_cell(limit.describe())} |" for name, limit in LIMITS.items()]
    return "\n".join(["| schema name | where | range |", "| --- | --- | --- |", *rows])


# -- event kinds ----------------------------------------------------------------------------------------------


def event_catalogue() -> list[events.EventKind]:
    """Every event kind, from the one catalogue (``teop_hw.events.CATALOGUE``)."""
    return sorted(events.CATALOGUE.values(), key=lambda e: e.kind)


_WRITER_NAMES = {catalogue.JDIST: "J_Dist", catalogue.WORLD: "the world", catalogue.LOG: "the event log",
                 catalogue.HOST: "any host, for its own nodes"}


def _fields_text(fields: Mapping[str, str]) -> str:
    """A kind's fields and their types (``?``: may be absent), as the catalogue gives them."""
    return ", ".join(f"`{k}` ({v.lstrip('?')}{', optional' if v.startswith('?') else ''})" for k, v in fields.items())


def events_table(_: str = "") -> str:
    rows = []
    for e in event_catalogue():
        who = ", ".join(_WRITER_NAMES.get(w, str(w)) for w in e.writers)
        rows.append(f"| `{e.kind}` | {_cell(_fields_text(e.fields))} | {_cell(who)} | {_cell(e.doc)} |")
    return "\n".join(["| kind | fields | written by | meaning |", "| --- | --- | --- | --- |", *rows])


def event_kinds() -> list[str]:
    return [e.kind for e in event_catalogue()]


def invariants_table(_: str = "") -> str:
    rows = [f"| {n} | {name} |" for n, name in sorted(checker.NAMES.items()) if n]
    if len(rows) != checker.INVARIANTS:
        raise DocsError(f"teop_hw.checker.NAMES names {len(rows)} invariants, INVARIANTS says {checker.INVARIANTS}")
    return "\n".join(["| # | invariant (as `teop check` names it) |", "| --- | --- |", *rows])


# -- the module map and files --------------------------------------------------------------------------------

PACKAGES = ("teop_hw", "drivers", "sim_backend", "tui")


def module_map(_: str = "") -> str:
    """A row per module of the project's packages: its path and the first line of its docstring."""
    rows = []
    for pkg_name in PACKAGES:
        pkg = importlib.import_module(pkg_name)
        names = [pkg_name] + sorted(m.name for m in pkgutil.walk_packages(pkg.__path__, f"{pkg_name}."))
        for name in names:
            path = Path(*name.split("."))
            file = path / "__init__.py" if (ROOT / path).is_dir() else path.with_suffix(".py")
            if not (ROOT / file).is_file():
                continue
            doc = _docstring(ROOT / file)
            rows.append(f"| `{file}` | {_cell(doc)} |")
    return "\n".join(["| module | what it holds (its docstring's first line) |", "| --- | --- |", *rows])


def _docstring(file: Path) -> str:
    """A module's first docstring line, read without importing it (optional dependencies stay optional)."""
    doc = ast.get_docstring(ast.parse(file.read_text(encoding="utf-8"))) or ""
    first = doc.strip().split("\n\n")[0]
    return re.sub(r"\s+", " ", first)


def include(arg: str) -> str:
    """``configs/x.toml [from TEXT]``: a file of the repository in a code block, from the first line
    that begins with TEXT."""
    path, _, start = arg.partition(" from ")
    text = (ROOT / path.strip()).read_text(encoding="utf-8")
    if start:
        at = text.find(start.strip())
        if at < 0:
            raise DocsError(f"{path}: no {start.strip()!r} to start from")
        text = text[at:]
    lang = {".toml": "toml", ".py": "python", ".sh": "sh"}.get(Path(path.strip()).suffix, "text")
    return f"```{lang}\n{text.rstrip()}\n```"


GENERATORS: dict[str, Callable[[str], str]] = {
    "cli": cli_reference,
    "site": site_reference,
    "limits": limits_table,
    "events": events_table,
    "invariants": invariants_table,
    "modules": module_map,
    "drivers": driver_options,
    "steps": step_arguments,
    "include": include,
}

MARKER = re.compile(r"^<!-- gen:(\w+)(?: ([^>]*?))? -->$", re.M)  # a marker is a line of its own


def expand(markdown: str, where: str = "") -> str:
    """``markdown`` with every ``<!-- gen:NAME ARG -->`` marker replaced by its generated text."""
    def one(m: re.Match[str]) -> str:
        gen = GENERATORS.get(m.group(1))
        if gen is None:
            raise DocsError(f"{where}: unknown generator {m.group(1)!r} (known: {', '.join(GENERATORS)})")
        return gen(m.group(2) or "")
    return MARKER.sub(one, markdown)

