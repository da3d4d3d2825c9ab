"""Load and validate site and job files, once, into the typed objects of :mod:`model`.

Every problem is a :class:`~teop_hw.errors.ConfigError` naming the file, the field (a
dotted path such as ``tasks.T3.resources[0]``) and the reason, on one line. The shape of
each table (types, unknown keys, every number's range from :data:`teop_hw.model.LIMITS`)
is a msgspec Struct with extra fields forbidden; the cross-checks (references,
reachability, Kahn's algorithm, the fleet, driver capabilities, script events that could
never fire) are code below.

Files are read with a size limit and only if they are regular files (a FIFO or
``/dev/zero`` is refused at once); a UTF-8 byte order mark is dropped; nesting deeper than
:data:`~teop_hw.model.MAX_DEPTH` is refused.

Driver capabilities: :func:`driver_capabilities` asks ``drivers.capabilities(name)`` (the
hook: the names of the optional :class:`drivers.base.RobotDriver` methods the driver
implements, or None if unknown); without that hook it inspects the class named in
``drivers.REGISTRY``.
"""

from __future__ import annotations

import dataclasses
import importlib
import ipaddress
import os
import re
import stat
import tomllib
from collections import deque
from pathlib import Path
from typing import Annotated, Any, Iterable, Mapping, TypeVar

import msgspec

import drivers
from drivers import DRIVERS, NEEDS_WORLD, check_fleet, check_options
from sim_backend.layout import LAYOUTS

from .errors import ConfigError
from .model import (
    DISTRIBUTOR,
    ID_PATTERN,
    LIMITS,
    MAX_DEPTH,
    MAX_FILE_BYTES,
    MAX_ITEMS,
    MAX_TEXT,
    PREFIX_PATTERN,
    Job,
    MigrationSpec,
    NodeKind,
    NodeSpec,
    Resource,
    RobotSpec,
    ScriptStep,
    ShapeError,
    Site,
    Task,
    WorldSpec,
    shape,
    show_id,
    too_deep,
    type_name,
)
from .programs import parse_program, step_needs
from .security_spec import parse_security
from .sequence import EDIT_KINDS, MalformedEdit, check_edit

_ID = re.compile(ID_PATTERN)
_KEY = re.compile(r"[A-Za-z0-9_.\-\[\]]+")
MAX_COUNT = MAX_ITEMS
_S = TypeVar("_S")

# -- shapes of the tables (msgspec; unknown keys are errors) --------------------------------

Id = Annotated[str, msgspec.Meta(pattern=ID_PATTERN)]
Ids = Annotated[list[Id], msgspec.Meta(max_length=MAX_ITEMS)]
Text = Annotated[str, msgspec.Meta(max_length=MAX_TEXT)]
Prefix = Annotated[str, msgspec.Meta(pattern=PREFIX_PATTERN, max_length=200)]
Table = dict[str, Any]


class SiteTable(msgspec.Struct, forbid_unknown_fields=True):
    name: Id
    prefix: Prefix | None = None
    time_scale: Annotated[float, LIMITS["time_scale"].meta()] = 1.0
    description: Text = ""


class MigrationTable(msgspec.Struct, forbid_unknown_fields=True):
    ack_timeout_s: Annotated[float, LIMITS["ack_timeout_s"].meta()] = MigrationSpec.ack_timeout_s
    lease_s: Annotated[float, LIMITS["lease_s"].meta()] = MigrationSpec.lease_s
    safety_delay_s: Annotated[float, LIMITS["safety_delay_s"].meta()] = MigrationSpec.safety_delay_s
    backoff_base_s: Annotated[float, LIMITS["backoff_base_s"].meta()] = MigrationSpec.backoff_base_s
    backoff_max_s: Annotated[float, LIMITS["backoff_max_s"].meta()] = MigrationSpec.backoff_max_s
    policy: str = "guided"


class WorldTable(msgspec.Struct, forbid_unknown_fields=True):
    layout: str = "paper-testbed"
    seed: Annotated[int, LIMITS["seed"].meta()] = 0
    noise: Annotated[float, LIMITS["noise"].meta()] = 0.0
    physics_hz: Annotated[int, LIMITS["physics_hz"].meta()] = 100
    items: Annotated[int, LIMITS["items"].meta()] = 4
    charger: bool = True


class DistributorTable(msgspec.Struct, forbid_unknown_fields=True):
    neighbours: Ids
    on_task_failure: str = "hold"


class ResourceTable(msgspec.Struct, forbid_unknown_fields=True):
    id: Id
    description: Text = ""
    handoff: bool = False
    physical: bool = True


class TaskTable(msgspec.Struct, forbid_unknown_fields=True):
    id: Id
    resources: Ids
    duration_s: Annotated[float, LIMITS["duration_s"].meta()]
    program: Annotated[list[Any], msgspec.Meta(max_length=1000)]
    description: Text = ""
    idempotent: bool = False


class NodeTable(msgspec.Struct, forbid_unknown_fields=True):
    id: Id
    kind: str
    neighbours: Ids
    driver: str | None = None
    options: Table | None = None
    resource: Id | None = None
    description: Text = ""
    battery_threshold_mv: Annotated[float, LIMITS["battery_mv"].meta()] | None = None
    rejoin_mv: Annotated[float, LIMITS["battery_mv"].meta()] | None = None


class JobTable(msgspec.Struct, forbid_unknown_fields=True):
    id: Id
    count: Annotated[int, LIMITS["count"].meta()] = 1
    sequences: Annotated[list[Annotated[list[Id], msgspec.Meta(max_length=MAX_ITEMS)]],
                         msgspec.Meta(max_length=1000)] | None = None
    tasks: Ids | None = None
    after: Table | None = None
    description: Text = ""


class ScriptTable(msgspec.Struct, forbid_unknown_fields=True):
    when: Table | None = None
    at_s: Annotated[float, LIMITS["at_s"].meta()] | None = None
    delay_s: Annotated[float, LIMITS["delay_s"].meta()] = 0.0
    edit: Table | None = None
    drain: Id | None = None
    resume: Id | None = None
    start: Id | None = None
    description: Text = ""


class _Reader:
    """Typed access to one TOML table, raising ConfigError with file and dotted field."""

    def __init__(self, file: str, data: Any, where: str) -> None:
        self.file, self.where = file, where
        if not isinstance(data, Mapping):
            self.fail("", f"must be a table, not {_tname(data)}")
        self.data: Mapping[str, Any] = data

    def path(self, key: str) -> str:
        if key and not _KEY.fullmatch(key):
            key = show_id(key)  # a quoted TOML key may hold anything, newlines included
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, reason: str) -> None:
        raise ConfigError(self.file, self.path(key) if key else self.where, reason)

    def shape(self, cls: type[_S]) -> _S:
        """This table as the Struct ``cls`` (types, ranges, unknown keys), or ConfigError."""
        try:
            return shape(self.data, cls)
        except ShapeError as exc:
            sub = exc.field
            field = (self.where + ("" if sub.startswith("[") else ".") + sub if self.where else sub) \
                if sub else self.where
            raise ConfigError(self.file, field, exc.reason) from None

    def allow(self, *keys: str) -> None:
        for key in self.data:
            if key not in keys:
                self.fail(key, f"unknown key (allowed: {', '.join(keys)})")

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = ..., *, what: str = "") -> Any:
        if key not in self.data:
            if default is ...:
                self.fail(key, "missing")
            return default
        value = self.data[key]
        if isinstance(value, bool) and kind is not bool and bool not in _as_tuple(kind):
            self.fail(key, f"must be {what or _kname(kind)}, not a boolean")
        if kind is float and isinstance(value, int):
            value = float(value)
        if not isinstance(value, kind):
            self.fail(key, f"must be {what or _kname(kind)}, not {_tname(value)}")
        return value

    def ident(self, key: str, default: Any = ...) -> str:
        value = self.get(key, str, default, what="an identifier")
        if value is not default and not _ID.fullmatch(value):
            self.fail(key, f"{show_id(value)} is not a valid id (letters, digits, _ . -; 1 to 64 characters)")
        return value

    def id_list(self, key: str, default: Any = ..., *, allow_empty: bool = True) -> list[str]:
        value = self.get(key, list, default, what="a list of ids")
        if value is default:
            return value
        return self.check_ids(key, value, allow_empty=allow_empty)

    def check_ids(self, key: str, value: list[Any], *, allow_empty: bool = True) -> list[str]:
        if not allow_empty and not value:
            self.fail(key, "must not be empty")
        if len(value) > MAX_ITEMS:
            self.fail(key, f"at most {MAX_ITEMS} entries, got {len(value)}")
        for i, item in enumerate(value):
            if not isinstance(item, str) or not _ID.fullmatch(item):
                self.fail(f"{key}[{i}]", f"{show_id(item)} is not a valid id")
        if len(set(value)) != len(value):
            dup = next(v for v in value if value.count(v) > 1)
            self.fail(key, f"{show_id(dup)} is listed twice")
        return value

    def tables(self, key: str) -> list["_Reader"]:
        value = self.get(key, list, [], what="an array of tables ([[" + key + "]])")
        if len(value) > MAX_ITEMS:
            self.fail(key, f"at most {MAX_ITEMS} tables, got {len(value)}")
        return [_Reader(self.file, item, f"{key}[{i}]") for i, item in enumerate(value)]


def _as_tuple(kind: type | tuple[type, ...]) -> tuple[type, ...]:
    return kind if isinstance(kind, tuple) else (kind,)


def _kname(kind: type | tuple[type, ...]) -> str:
    names = {str: "a string", int: "an integer", float: "a number", bool: "a boolean",
             list: "a list", dict: "a table"}
    return " or ".join(names.get(k, k.__name__) for k in _as_tuple(kind))


def _tname(value: Any) -> str:
    return type_name(value)


# -- reading files --------------------------------------------------------------------------


def read_text(path: str | Path, *, limit: int = MAX_FILE_BYTES) -> str:
    """A text file's contents: a regular file of at most ``limit`` bytes, UTF-8 (a byte order
    mark is dropped). Anything else is a one-line ConfigError, raised without blocking."""
    name = str(path)
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ConfigError(name, "", "no such file") from None
    except IsADirectoryError:
        raise ConfigError(name, "", "is a directory, not a file") from None
    except OSError as exc:
        raise ConfigError(name, "", (exc.strerror or str(exc)).lower()) from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(name, "", "is a directory, not a file")
        what = "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode) \
            else "a device"
        raise ConfigError(name, "", f"is {what}, not a regular file")
    with os.fdopen(fd, "rb") as fh:
        if st.st_size > limit:
            raise ConfigError(name, "", f"is {st.st_size} bytes, larger than the {limit} allowed")
        try:
            data = fh.read(limit + 1)
        except OSError as exc:
            raise ConfigError(name, "", (exc.strerror or str(exc)).lower()) from None
    if len(data) > limit:
        raise ConfigError(name, "", f"is larger than the {limit} bytes allowed")
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise ConfigError(name, "", "is UTF-16 text (a UTF-16 byte order mark); save it as UTF-8")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(name, "", f"not UTF-8 text (byte {exc.start})") from None
    return text.removeprefix("\ufeff")


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; any I/O, size, depth or syntax problem is a one-line ConfigError."""
    name = str(path)
    text = read_text(path)
    if not text.strip():
        raise ConfigError(name, "", "file is empty")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(name, "", f"not valid TOML: {' '.join(str(exc).split())}") from None
    except RecursionError:
        raise ConfigError(name, "", f"nested deeper than {MAX_DEPTH} levels") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise ConfigError(name, "", f"not valid TOML: {' '.join(str(exc).split())[:200]}") from None
    if too_deep(data):
        raise ConfigError(name, "", f"nested deeper than {MAX_DEPTH} levels")
    return data


# -- the site -------------------------------------------------------------------------------


def load_site(path: str | Path) -> Site:
    """Load and validate a site file."""
    return site_from_dict(read_toml(path), path)


def _tasks(top: _Reader, resources: Mapping[str, Resource]) -> dict[str, Task]:
    """The ``[[tasks]]`` tables: ids, resources of the site, programs that release only their own."""
    tasks: dict[str, Task] = {}
    for t in top.tables("tasks"):
        tid = t.ident("id")
        if tid in tasks:
            t.fail("id", f"duplicate task id {show_id(tid)}")
        t.where = f"tasks.{tid}"
        tt = t.shape(TaskTable)
        res = t.check_ids("resources", tt.resources)
        if not res:
            t.fail("resources", "a task must hold at least one resource")
        for i, rid in enumerate(res):
            if rid not in resources:
                t.fail(f"resources[{i}]", f"unknown resource {show_id(rid)}")
        program, sub, reason = parse_program(tt.program)
        if program is None:
            t.fail("program" + sub, reason)
        assert program is not None
        for i, step in enumerate(program):
            for j, rid in enumerate(step.arg("resources") or () if step.op == "release" else ()):
                if rid not in res:
                    t.fail(f"program[{i}].resources[{j}]", f"{show_id(rid)} is not a resource of this task")
        tasks[tid] = Task(tid, frozenset(res), program, tt.duration_s, tt.description, tt.idempotent)
    return tasks


def site_from_dict(data: Mapping[str, Any], path: str | Path = "<site>") -> Site:
    """Validate an already-parsed site (benchmarks build sites this way)."""
    file = str(path)
    if too_deep(data):
        raise ConfigError(file, "", f"nested deeper than {MAX_DEPTH} levels")
    top = _Reader(file, data, "")
    top.allow("site", "migration", "distributor", "resources", "tasks", "nodes", "jobs", "world",
              "script", "security")
    if "security" in data:  # validated here; teop_hw.keys.site_security reads it for the sessions
        parse_security(data["security"], file)
    site_t = _Reader(file, top.get("site", dict), "site").shape(SiteTable)
    name = site_t.name
    prefix = site_t.prefix if site_t.prefix is not None else f"teop/{name}"
    if site_t.prefix is None and len(prefix) > 200:  # pragma: no cover - ids are at most 64
        raise ConfigError(file, "site.prefix", "too long")

    migration = MigrationSpec()
    if "migration" in data:
        mr = _Reader(file, top.get("migration", dict), "migration")
        m = mr.shape(MigrationTable)
        if m.policy not in ("conscientious", "guided"):
            mr.fail("policy", f"unknown policy {show_id(m.policy)} (conscientious or guided)")
        if m.backoff_max_s < m.backoff_base_s:
            mr.fail("backoff_max_s", "must be >= backoff_base_s")
        given = {f: getattr(m, f) for f in m.__struct_fields__ if f in data["migration"]}
        migration = dataclasses.replace(migration, **given)

    world = _world(top, file) if "world" in data else None

    resources: dict[str, Resource] = {}
    for r in top.tables("resources"):
        rid = r.ident("id")
        if rid in resources:
            r.fail("id", f"duplicate resource id {show_id(rid)}")
        r.where = f"resources.{rid}"
        rt = r.shape(ResourceTable)
        resources[rid] = Resource(rid, rt.description, rt.handoff, rt.physical)

    tasks = _tasks(top, resources)

    nodes = _nodes(top, file, resources)
    dist = _Reader(file, top.get("distributor", dict), "distributor")
    dist_t = dist.shape(DistributorTable)
    entries = dist.check_ids("neighbours", dist_t.neighbours, allow_empty=False)
    if dist_t.on_task_failure not in ("hold", "release"):
        dist.fail("on_task_failure", f"unknown choice {show_id(dist_t.on_task_failure)} (hold or release)")
    for i, nid in enumerate(entries):
        if nid not in nodes:
            dist.fail(f"neighbours[{i}]", f"unknown node {show_id(nid)}")
    _check_reachable(file, nodes, entries)
    if not any(n.kind is NodeKind.ROBOT for n in nodes.values()):
        top.fail("nodes", "the site has no robot node, so no task could ever run")

    _check_fleet(file, nodes, world)
    _check_programs(file, tasks, nodes, world)
    _check_capabilities(file, tasks, nodes)
    jobs = jobs_from_tables(top.tables("jobs"), file, tasks)
    script, deferred = _script(top, file, tasks, nodes, resources, jobs)
    return Site(name, prefix, Path(path), resources, tasks, nodes, tuple(jobs), tuple(entries),
                site_t.time_scale, migration, world, script, deferred, dist_t.on_task_failure)


_WHEN_KEYS = ("kind", "job", "task", "robot", "agent")
_ACTIONS = ("edit", "drain", "resume", "start")
EVENT_FIELDS: dict[str, frozenset[str]] = {
    "job_submitted": frozenset({"job"}),
    "agent_released": frozenset({"agent", "job"}),
    "agent_hop": frozenset({"agent"}),
    "task_start": frozenset({"robot", "job", "task", "agent"}),
    "task_end": frozenset({"robot", "job", "task", "agent"}),
    "agent_returned": frozenset({"agent", "job"}),
    "job_done": frozenset({"job"}),
    "job_failed": frozenset({"job"}),
    "robot_joined": frozenset({"robot"}),
    "robot_left": frozenset({"robot"}),
    "sequence_updated": frozenset({"robot"}),
    "sequence_edit": frozenset(),
    "sequence_released": frozenset(),
    "sequence_done": frozenset(),
    "job_replanned": frozenset({"job"}),
    "task_skipped": frozenset({"job", "task"}),
    "resource_released": frozenset({"agent", "job", "robot"}),
    "resources_held": frozenset({"robot", "job", "agent"}),
    "resources_cleared": frozenset({"robot"}),
    "agent_rejected": frozenset(),
    "collision": frozenset(),
    "zone_shared": frozenset(),
}
"""Event kinds a script may wait for, and which of ``job task robot agent`` each carries
(the event log table of the README)."""


def _script(top: _Reader, file: str, tasks: Mapping[str, Task], nodes: Mapping[str, NodeSpec],
            resources: Mapping[str, Resource], jobs: list[Job]
            ) -> tuple[tuple[ScriptStep, ...], tuple[str, ...]]:
    steps: list[ScriptStep] = []
    deferred: list[str] = []
    readers = top.tables("script")
    shapes = [sr.shape(ScriptTable) for sr in readers]
    # tasks a script edit brings in or moves: a `when` may wait for them in any job
    edited = {str(s.edit.get("task")) for s in shapes if s.edit is not None}
    for sr, st in zip(readers, shapes):
        if (st.when is None) == (st.at_s is None):
            sr.fail("", "give either 'when' (an event to wait for) or 'at_s'")
        when: dict[str, Any] = {}
        if st.when is not None:
            w = _Reader(file, st.when, sr.path("when"))
            w.allow(*_WHEN_KEYS)
            when = {k: w.get(k, str) for k in w.data}
            if "kind" not in when:
                w.fail("kind", "missing (an event kind such as task_start or job_done)")
            _check_when(w, when, tasks, nodes, jobs, edited)
        actions = [a for a in _ACTIONS if getattr(st, a) is not None]
        if len(actions) != 1:
            sr.fail("", f"give exactly one action of {', '.join(_ACTIONS)}")
        action = actions[0]
        if action == "edit":
            assert st.edit is not None
            e = _Reader(file, st.edit, sr.path("edit"))
            try:
                edit = check_edit(st.edit)
            except MalformedEdit as exc:
                e.fail(exc.field, exc.reason) if exc.field else e.fail("", exc.reason)
                raise  # pragma: no cover - fail() raised
            if edit.program is None and edit.task not in tasks:
                e.fail("task", f"unknown task {show_id(edit.task)} (define it in [[tasks]] or give its program)")
            if edit.after is not None and edit.after not in tasks and edit.after not in edited:
                e.fail("after", f"unknown task {show_id(edit.after)}")
            for i, rid in enumerate(edit.resources or ()):
                if rid not in resources:
                    e.fail(f"resources[{i}]", f"unknown resource {show_id(rid)}")
            args: dict[str, Any] = dict(st.edit)
        else:
            robot = getattr(st, action)
            if robot not in nodes or nodes[robot].robot is None:
                sr.fail(action, f"no robot node {show_id(robot)}")
            if action == "start":
                deferred.append(robot)
            args = {"robot": robot}
        steps.append(ScriptStep(when, action, args, st.at_s, st.delay_s))
    return tuple(steps), tuple(deferred)


def _check_when(w: _Reader, when: Mapping[str, str], tasks: Mapping[str, Task],
                nodes: Mapping[str, NodeSpec], jobs: list[Job], edited: set[str]) -> None:
    """Refuse a ``when`` no event of a run can ever match (it would wait silently)."""
    kind = when["kind"]
    if kind not in EVENT_FIELDS:
        w.fail("kind", f"unknown event kind {show_id(kind)} (one of {', '.join(EVENT_FIELDS)})")
    for key in when:
        if key != "kind" and key not in EVENT_FIELDS[kind]:
            w.fail(key, f"{kind} events have no {key!r}, so this step could never fire")
    by_id = {j.id: j for j in jobs}
    if "job" in when and when["job"] not in by_id:
        w.fail("job", f"no job {show_id(when['job'])} among the site's jobs, so this step could never fire")
    if "task" in when:
        tid = when["task"]
        if tid not in tasks and tid not in edited:
            w.fail("task", f"unknown task {show_id(tid)}, so this step could never fire")
        if "job" in when and tid not in by_id[when["job"]].tasks and tid not in edited:
            w.fail("task", f"job {show_id(when['job'])} has no task {show_id(tid)}, so this step could never fire")
    if "robot" in when and (when["robot"] not in nodes or nodes[when["robot"]].robot is None):
        w.fail("robot", f"no robot node {show_id(when['robot'])}, so this step could never fire")


def _world(top: _Reader, file: str) -> WorldSpec:
    w = _Reader(file, top.get("world", dict), "world")
    wt = w.shape(WorldTable)
    if wt.layout not in LAYOUTS:
        w.fail("layout", f"unknown layout {show_id(wt.layout)} (known: {', '.join(LAYOUTS)})")
    return WorldSpec(wt.layout, wt.seed, wt.noise, wt.physics_hz, wt.items, wt.charger)


def _lives_in_world(driver: str, options: Mapping[str, Any]) -> bool:
    hook = getattr(drivers, "needs_world", None)
    return bool(hook(driver, options)) if callable(hook) else driver in NEEDS_WORLD


def _check_fleet(file: str, nodes: Mapping[str, NodeSpec], world: WorldSpec | None) -> None:
    by_driver: dict[str, dict[str, Mapping[str, Any]]] = {}
    for n in nodes.values():
        if n.robot is not None:
            by_driver.setdefault(n.robot.driver, {})[n.id] = n.robot.options
            if _lives_in_world(n.robot.driver, n.robot.options) and world is None:
                raise ConfigError(file, f"nodes.{n.id}.driver",
                                  f"{n.robot.driver!r} robots live in a simulated world: add a [world] table")
    for driver, robots in by_driver.items():
        slots = None
        if world is not None and driver in NEEDS_WORLD:
            slots = len(LAYOUTS[world.layout]().slots)
        problem = check_fleet(driver, robots, slots)
        if problem:
            raise ConfigError(file, f"nodes.{problem[0]}.options.{problem[1]}", problem[2])


def restrict_robots(site: Site, count: int) -> Site:
    """The site with only its first ``count`` robot nodes (``teop run --robots K``)."""
    robots = [n.id for n in site.robot_nodes]
    if not 1 <= count <= len(robots):
        raise ConfigError(str(site.path), "nodes", f"--robots {count}: the site has {len(robots)} robots")
    dropped = set(robots[count:])
    nodes = {nid: dataclasses.replace(n, neighbours=tuple(x for x in n.neighbours if x not in dropped))
             for nid, n in site.nodes.items() if nid not in dropped}
    entries = tuple(e for e in site.distributor_neighbours if e not in dropped)
    for n in nodes.values():
        if not n.neighbours:
            raise ConfigError(str(site.path), f"nodes.{n.id}",
                              f"--robots {count} leaves this node without neighbours")
    if not entries:
        raise ConfigError(str(site.path), "distributor.neighbours", f"--robots {count} removes them all")
    _check_reachable(str(site.path), nodes, entries)
    return dataclasses.replace(site, nodes=nodes, distributor_neighbours=entries)


WORLD_KEEP = ("slot", "bay_count", "battery_mv", "drain_mv_per_s")


def world_robots(site: Site, socket: str | Path) -> Site:
    """The site with each robot that lives in its simulated world driven through the world
    server on ``socket`` instead (``teop host --world``: the ``world`` driver)."""
    nodes = dict(site.nodes)
    for n in site.robot_nodes:
        if n.robot is not None and _lives_in_world(n.robot.driver, n.robot.options):
            options = {k: v for k, v in n.robot.options.items() if k in WORLD_KEEP}
            nodes[n.id] = dataclasses.replace(n, robot=RobotSpec("world", {**options, "socket": str(socket)}))
    return dataclasses.replace(site, nodes=nodes)


def _check_programs(file: str, tasks: Mapping[str, Task], nodes: Mapping[str, NodeSpec],
                    world: WorldSpec | None) -> None:
    """Conditions a program waits for must be reachable; robot options it names must exist."""
    colours = None
    if world is not None:
        colours = {c.value for c in LAYOUTS[world.layout]().colours}
    robots = [n for n in nodes.values() if n.robot is not None]
    for task in tasks.values():
        for i, step in enumerate(task.program):
            args = dict(step.args)
            colour = args.get("colour") if step.op == "drive" else args.get("until")
            if colours is not None and world is not None and step.op in ("drive", "follow_line", "follow_wall") \
                    and colour in {"red", "green", "blue", "yellow", "black", "white"} \
                    and colour not in colours:
                raise ConfigError(file, f"tasks.{task.id}.program[{i}]",
                                  f"waits for {colour!r}, which the {world.layout} floor does not have")
            for name in ("count", "x_cm", "y_cm", "heading_deg"):
                ref = args.get(name)
                if isinstance(ref, str):
                    for n in robots:
                        assert n.robot is not None
                        if ref[1:] not in n.robot.options:
                            raise ConfigError(file, f"tasks.{task.id}.program[{i}].{name}",
                                              f"robot {n.id} has no option {show_id(ref[1:])}")


_OPTIONAL = ("set_wheel_speeds", "set_claw", "distance_cm", "side_distance_cm", "wheel_odometry_deg",
             "floor_colour", "line_reflect_pct", "touch_pressed", "compute", "floor_pose")
_CAN = {"set_wheel_speeds": "drive its wheels", "set_claw": "move a claw", "distance_cm": "measure distance",
        "side_distance_cm": "measure distance to the side", "wheel_odometry_deg": "count wheel rotations",
        "floor_colour": "see colours", "line_reflect_pct": "see lines", "touch_pressed": "feel touch",
        "compute": "compute", "floor_pose": "know its pose on the floor"}


def driver_capabilities(driver: str) -> frozenset[str] | None:
    """Names of the optional RobotDriver methods driver ``driver`` implements; None if unknown.

    Asks the hook ``drivers.capabilities(name)`` if the drivers package has it, else looks
    at the class ``drivers.REGISTRY`` names (without building a driver)."""
    hook = getattr(drivers, "capabilities", None)
    if callable(hook):
        caps = hook(driver)
        return None if caps is None else frozenset(caps)
    entry = getattr(drivers, "REGISTRY", {}).get(driver)
    if entry is None:
        return None
    try:
        cls = getattr(importlib.import_module(entry.module), entry.cls)
    except (ImportError, AttributeError):  # an optional backend's library is not installed
        return None
    base = drivers.RobotDriver
    return frozenset(m for m in _OPTIONAL if getattr(cls, m, None) is not getattr(base, m))


def _check_capabilities(file: str, tasks: Mapping[str, Task], nodes: Mapping[str, NodeSpec]) -> None:
    """Any robot may be the one that runs a task: each must be able to run every step."""
    caps = {n.id: driver_capabilities(n.robot.driver) for n in nodes.values() if n.robot is not None}
    for task in tasks.values():
        for i, step in enumerate(task.program):
            needs = step_needs(step)
            for rid, have in caps.items():
                if have is None:
                    continue
                missing = [c for c in _OPTIONAL if c in needs and c not in have]
                if missing:
                    driver = nodes[rid].robot.driver  # type: ignore[union-attr]
                    raise ConfigError(file, f"tasks.{task.id}.program[{i}]",
                                      f"{step.op!r} needs a robot that can {_CAN[missing[0]]}, but robot "
                                      f"{rid}'s {driver} driver cannot (any robot may get any task)")


def _nodes(top: _Reader, file: str, resources: Mapping[str, Resource]) -> dict[str, NodeSpec]:
    raw: list[tuple[_Reader, str, NodeKind, list[str], NodeTable]] = []
    seen: set[str] = set()
    for n in top.tables("nodes"):
        nid = n.ident("id")
        if nid == DISTRIBUTOR:
            n.fail("id", f"{DISTRIBUTOR!r} is reserved for the Job Distributor")
        if nid in seen:
            n.fail("id", f"duplicate node id {show_id(nid)}")
        seen.add(nid)
        n.where = f"nodes.{nid}"
        nt = n.shape(NodeTable)
        try:
            kind = NodeKind(nt.kind)
        except ValueError:
            n.fail("kind", f"unknown kind {show_id(nt.kind)} (robot, resource or relay)")
        raw.append((n, nid, kind, n.check_ids("neighbours", nt.neighbours, allow_empty=False), nt))
    if not raw:
        top.fail("nodes", "a site needs at least one node")
    adjacency: dict[str, set[str]] = {nid: set() for _, nid, _, _, _ in raw}
    for n, nid, _, neigh, _ in raw:
        for i, other in enumerate(neigh):
            if other not in adjacency:
                n.fail(f"neighbours[{i}]", f"unknown node {show_id(other)}")
            if other == nid:
                n.fail(f"neighbours[{i}]", "a node cannot be its own neighbour")
            adjacency[nid].add(other)
            adjacency[other].add(nid)  # links are two-way
    nodes: dict[str, NodeSpec] = {}
    for n, nid, kind, neigh, nt in raw:
        robot = None
        for key in ("battery_threshold_mv", "rejoin_mv"):
            if getattr(nt, key) is not None and kind is not NodeKind.ROBOT:
                n.fail(key, "only robot nodes have a battery")
        if kind is NodeKind.ROBOT:
            if nt.driver is None:
                n.fail("driver", "missing")
            driver = str(nt.driver)
            if driver not in DRIVERS:
                n.fail("driver", f"unknown driver {show_id(driver)} (known: {', '.join(DRIVERS)})")
            robot = RobotSpec(driver, dict(nt.options or {}))
            problem = check_options(driver, robot.options)
            if problem:
                n.fail(f"options.{problem[0]}" if problem[0] else "options", problem[1])
            _check_battery(n, nt, robot)
        else:
            for key in ("driver", "options"):
                if getattr(nt, key) is not None:
                    n.fail(key, f"only robot nodes have a {key}")
        if nt.resource is not None:
            if kind is not NodeKind.RESOURCE:
                n.fail("resource", "only resource nodes embody a resource")
            if nt.resource not in resources:
                n.fail("resource", f"unknown resource {show_id(nt.resource)}")
        ordered = tuple(neigh) + tuple(sorted(adjacency[nid] - set(neigh)))
        nodes[nid] = NodeSpec(nid, kind, ordered, robot, nt.resource, nt.battery_threshold_mv, nt.rejoin_mv)
    return nodes


def _check_battery(n: _Reader, nt: NodeTable, robot: RobotSpec) -> None:
    threshold, rejoin = nt.battery_threshold_mv, nt.rejoin_mv
    if threshold is not None and rejoin is not None and rejoin < threshold:
        n.fail("rejoin_mv", f"must be >= battery_threshold_mv ({threshold:g}), got {rejoin:g}: "
                            "the robot would rejoin below the level it leaves at")
    fixed = robot.options.get("battery_mv")
    if threshold is not None and isinstance(fixed, (int, float)) and not isinstance(fixed, bool) \
            and robot.options.get("drain_mv_per_s") in (None, 0) and fixed < threshold:
        n.fail("battery_threshold_mv", f"{threshold:g} is above the robot's battery_mv option ({fixed:g}): "
                                       "it would never take a job")


def _check_reachable(file: str, nodes: Mapping[str, NodeSpec], entries: Iterable[str]) -> None:
    seen = set(entries)
    queue = deque(seen)
    while queue:
        for other in nodes[queue.popleft()].neighbours:
            if other not in seen:
                seen.add(other)
                queue.append(other)
    missing = [nid for nid in nodes if nid not in seen]
    if missing:
        raise ConfigError(file, f"nodes.{missing[0]}",
                          "unreachable from the distributor's neighbours: agents could never get there")


# -- jobs -----------------------------------------------------------------------------------


def jobs_from_tables(tables: list[_Reader], file: str, tasks: Mapping[str, Task],
                     taken: Iterable[str] = ()) -> list[Job]:
    jobs: list[Job] = []
    ids = set(taken)
    for j in tables:
        jid = j.ident("id")
        j.where = f"jobs.{jid}"
        jt = j.shape(JobTable)
        if len(jobs) + jt.count > MAX_ITEMS:
            j.fail("count", f"more than {MAX_ITEMS} jobs in all")
        sequences = _sequences(j, jt, tasks)
        names = [jid] if jt.count == 1 else [f"{jid}-{k}" for k in range(1, jt.count + 1)]
        for name in names:
            if name in ids:
                j.fail("id", f"duplicate job id {show_id(name)}")
            ids.add(name)
            jobs.append(Job(name, sequences))
    return jobs


def load_jobs(path: str | Path, site: Site, taken: Iterable[str] = ()) -> list[Job]:
    """Load a jobs file (``[[jobs]]`` tables) against the tasks of ``site``."""
    data = read_toml(path)
    top = _Reader(str(path), data, "")
    top.allow("jobs")
    jobs = jobs_from_tables(top.tables("jobs"), str(path), site.tasks, taken)
    if not jobs:
        raise ConfigError(str(path), "jobs", "no [[jobs]] in the file")
    return jobs


def jobs_from_json(data: Any, source: str, site: Site, taken: Iterable[str] = ()) -> list[Job]:
    """Validate jobs that arrived over the network (``teop submit``)."""
    if too_deep(data):
        raise ConfigError(source, "jobs", f"nested deeper than {MAX_DEPTH} levels")
    top = _Reader(source, {"jobs": data} if isinstance(data, list) else data, "")
    top.allow("jobs")
    return jobs_from_tables(top.tables("jobs"), source, site.tasks, taken)


def _sequences(j: _Reader, jt: JobTable, tasks: Mapping[str, Task]) -> tuple[tuple[str, ...], ...]:
    """Turn a job's tasks and precedences into independent sequences (Kahn's algorithm)."""
    if (jt.sequences is None) == (jt.tasks is None):
        j.fail("", "give either 'sequences' or 'tasks' (with 'after')")
    edges: list[tuple[str, str]] = []
    if jt.sequences is not None:
        if jt.after is not None:
            j.fail("after", "'after' goes with 'tasks', not with 'sequences'")
        raw = jt.sequences
        if not raw:
            j.fail("sequences", "a job needs at least one sequence")
        chains: list[tuple[str, ...]] = []
        for s, seq in enumerate(raw):
            if not seq:
                j.fail(f"sequences[{s}]", "must be a non-empty list of task ids")
            seen: dict[str, int] = {}
            for i, tid in enumerate(seq):
                if tid not in tasks:
                    j.fail(f"sequences[{s}][{i}]", f"unknown task {show_id(tid)}")
                if tid in seen:
                    j.fail(f"sequences[{s}][{i}]", f"task {show_id(tid)} is already step {seen[tid]} of this "
                                                   "sequence; a sequence runs each task once (other sequences "
                                                   "of the job may use it again)")
                seen[tid] = i
            chains.append(tuple(seq))
        # Each sequence is an instance of its task templates: (job, sequence, task) names a step.
        return tuple(chains)
    else:
        assert jt.tasks is not None
        order = j.check_ids("tasks", jt.tasks, allow_empty=False)
        for i, tid in enumerate(order):
            if tid not in tasks:
                j.fail(f"tasks[{i}]", f"unknown task {show_id(tid)}")
        after = _Reader(j.file, jt.after or {}, j.path("after"))
        for tid in after.data:
            if tid not in order:
                after.fail(tid, f"{show_id(tid)} is not one of the job's tasks")
            for i, pred in enumerate(after.id_list(tid)):
                if pred not in order:
                    after.fail(f"{tid}[{i}]", f"{show_id(pred)} is not one of the job's tasks")
                edges.append((pred, tid))
    return _kahn_chains(j, order, edges)


def _kahn_chains(j: _Reader, order: list[str], edges: list[tuple[str, str]]) -> tuple[tuple[str, ...], ...]:
    succ: dict[str, list[str]] = {t: [] for t in order}
    pred: dict[str, list[str]] = {t: [] for t in order}
    for a, b in edges:
        succ[a].append(b)
        pred[b].append(a)
    indeg = {t: len(pred[t]) for t in order}
    ready = deque(t for t in order if indeg[t] == 0)
    done: list[str] = []
    while ready:
        t = ready.popleft()
        done.append(t)
        for nxt in succ[t]:
            indeg[nxt] -= 1
            if indeg[nxt] == 0:
                ready.append(nxt)
    if len(done) != len(order):
        cyclic = [t for t in order if indeg[t] > 0]
        j.fail("", f"cyclic job: tasks {', '.join(cyclic[:10])} depend on each other in a circle "
                   "(a task may appear once per job)")
    for t in order:
        if len(pred[t]) > 1:
            j.fail("", f"task {t} waits for {len(pred[t])} tasks ({', '.join(pred[t][:10])}); "
                       "a job is a set of independent sequences, so each task follows at most one")
        if len(succ[t]) > 1:
            j.fail("", f"task {t} is followed by {len(succ[t])} tasks ({', '.join(succ[t][:10])}); "
                       "each task has at most one successor in its sequence")
    chains = []
    for head in (t for t in done if not pred[t]):
        chain = [head]
        while succ[chain[-1]]:
            chain.append(succ[chain[-1]][0])
        chains.append(tuple(chain))
    return tuple(chains)


# -- Zenoh endpoints (command-line flags) ---------------------------------------------------

ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_HOSTNAME = re.compile(r"(?=.{1,253}\Z)[A-Za-z0-9]([A-Za-z0-9\-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9\-]{0,61}[A-Za-z0-9])?)*\.?")


def check_endpoint(text: str, *, listen: bool = False) -> str | None:
    """Why ``text`` is not a Zenoh endpoint (``tcp/192.0.2.10:7447``), or None if it is one."""
    if not text or len(text) > 512 or not text.isprintable() or any(c.isspace() for c in text):
        return f"{show_id(text)} is not an endpoint like tcp/192.0.2.10:7447"
    proto, sep, rest = text.partition("/")
    if not sep:
        return f"{show_id(text)} has no protocol: write it like tcp/192.0.2.10:7447"
    if proto not in ENDPOINT_PROTOCOLS:
        return f"unknown protocol {show_id(proto)} (one of {', '.join(ENDPOINT_PROTOCOLS)})"
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not address:
        return f"{show_id(text)} has no address after {proto}/"
    if proto not in _IP_PROTOCOLS:
        return None
    host, colon, port = address.rpartition(":")
    if not colon or not port.isdigit() or not host:
        return f"{show_id(address)} is not HOST:PORT (e.g. 192.0.2.10:7447)"
    if not (0 if listen else 1) <= int(port) <= 65535:
        return f"port {port} is not {'0' if listen else '1'} to 65535"
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            return f"{show_id(host)} is not an IPv6 address"
        return None
    if re.fullmatch(r"[\d.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            return f"{show_id(host)} is not an IPv4 address"
        return None
    if not _HOSTNAME.fullmatch(host):
        return f"{show_id(host)} is not a host name or address"
    return None


__all__ = ["EDIT_KINDS", "check_endpoint", "driver_capabilities", "jobs_from_json", "jobs_from_tables",
           "load_jobs", "load_site", "read_text", "read_toml", "restrict_robots", "site_from_dict"]
