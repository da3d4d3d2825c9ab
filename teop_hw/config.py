"""Load and validate site and job files, once, into the typed objects of :mod:`model`.

Every problem is a :class:`~teop_hw.errors.ConfigError` naming the file, the field (a
dotted path such as ``tasks.T3.resources[0]``) and the reason. Unknown keys are errors
too, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from collections import deque
from pathlib import Path
from typing import Any, Iterable, Mapping

from drivers import DRIVERS, NEEDS_WORLD, check_fleet, check_options

from .errors import ConfigError
from .model import (
    DISTRIBUTOR,
    Job,
    MigrationSpec,
    NodeKind,
    NodeSpec,
    Resource,
    RobotSpec,
    Site,
    ScriptStep,
    Task,
    WorldSpec,
)
from .programs import parse_program  # noqa: E402  (also used by _script)

_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")
_PREFIX = re.compile(r"[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*")
_KEY = re.compile(r"[A-Za-z0-9_.\-\[\]]+")
MAX_COUNT = 10_000


class _Reader:
    """Typed access to one TOML table, raising ConfigError with file and dotted field."""

    def __init__(self, file: str, data: Any, where: str) -> None:
        self.file, self.where = file, where
        if not isinstance(data, Mapping):
            self.fail("", f"must be a table, not {_tname(data)}")
        self.data: Mapping[str, Any] = data

    def path(self, key: str) -> str:
        if key and not _KEY.fullmatch(key):
            key = repr(key)  # a quoted TOML key may hold anything, newlines included
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, reason: str) -> None:
        raise ConfigError(self.file, self.path(key) if key else self.where, reason)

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
            self.fail(key, f"{value!r} is not a valid id (letters, digits, _ . -; at most 64)")
        return value

    def number(self, key: str, default: Any = ..., *, minimum: float | None = None, positive: bool = False) -> float:
        value = self.get(key, (int, float), default, what="a number")
        if value is default:
            return value
        value = float(value)
        if not math.isfinite(value):
            self.fail(key, f"must be a finite number, got {value}")
        if positive and value <= 0:
            self.fail(key, f"must be > 0, got {value:g}")
        if minimum is not None and value < minimum:
            self.fail(key, f"must be >= {minimum:g}, got {value:g}")
        return value

    def id_list(self, key: str, default: Any = ..., *, allow_empty: bool = True) -> list[str]:
        value = self.get(key, list, default, what="a list of ids")
        if value is default:
            return value
        if not allow_empty and not value:
            self.fail(key, "must not be empty")
        for i, item in enumerate(value):
            if not isinstance(item, str) or not _ID.fullmatch(item):
                self.fail(f"{key}[{i}]", f"{item!r} is not a valid id")
        if len(set(value)) != len(value):
            dup = next(v for v in value if value.count(v) > 1)
            self.fail(key, f"{dup!r} is listed twice")
        return value

    def tables(self, key: str) -> list["_Reader"]:
        value = self.get(key, list, [], what="an array of tables ([[" + key + "]])")
        return [_Reader(self.file, item, f"{key}[{i}]") for i, item in enumerate(value)]


def _as_tuple(kind: type | tuple[type, ...]) -> tuple[type, ...]:
    return kind if isinstance(kind, tuple) else (kind,)


def _kname(kind: type | tuple[type, ...]) -> str:
    names = {str: "a string", int: "an integer", float: "a number", bool: "a boolean",
             list: "a list", dict: "a table"}
    return " or ".join(names.get(k, k.__name__) for k in _as_tuple(kind))


def _tname(value: Any) -> str:
    names = {str: "a string", int: "an integer", float: "a number", bool: "a boolean",
             list: "a list", dict: "a table"}
    return names.get(type(value), type(value).__name__)


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; any I/O or syntax problem is a one-line ConfigError."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(str(path), "", "no such file") from None
    except IsADirectoryError:
        raise ConfigError(str(path), "", "is a directory, not a file") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), "", f"not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise ConfigError(str(path), "", exc.strerror or str(exc)) from None
    if not text.strip():
        raise ConfigError(str(path), "", "file is empty")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "", f"not valid TOML: {exc}") from None


def load_site(path: str | Path) -> Site:
    """Load and validate a site file."""
    return site_from_dict(read_toml(path), path)


def site_from_dict(data: Mapping[str, Any], path: str | Path = "<site>") -> Site:
    """Validate an already-parsed site (benchmarks build sites this way)."""
    file = str(path)
    top = _Reader(file, data, "")
    top.allow("site", "migration", "distributor", "resources", "tasks", "nodes", "jobs", "world",
              "script")
    site_t = _Reader(file, top.get("site", dict), "site")
    site_t.allow("name", "prefix", "time_scale", "description")
    name = site_t.ident("name")
    prefix = site_t.get("prefix", str, f"teop/{name}")
    if not _PREFIX.fullmatch(prefix):
        site_t.fail("prefix", f"{prefix!r} is not a Zenoh key prefix like 'teop/site-a'")
    time_scale = site_t.number("time_scale", 1.0, positive=True)

    migration = MigrationSpec()
    if "migration" in data:
        m = _Reader(file, top.get("migration", dict), "migration")
        m.allow("ack_timeout_s", "lease_s", "safety_delay_s", "backoff_base_s", "backoff_max_s", "policy")
        policy = m.get("policy", str, "conscientious")
        if policy not in ("conscientious", "guided"):
            m.fail("policy", f"unknown policy {policy!r} (conscientious or guided)")
        migration = MigrationSpec(
            ack_timeout_s=m.number("ack_timeout_s", migration.ack_timeout_s, positive=True),
            lease_s=m.number("lease_s", migration.lease_s, positive=True),
            safety_delay_s=m.number("safety_delay_s", migration.safety_delay_s, positive=True),
            backoff_base_s=m.number("backoff_base_s", migration.backoff_base_s, positive=True),
            backoff_max_s=m.number("backoff_max_s", migration.backoff_max_s, positive=True),
            policy=policy,
        )
        if migration.backoff_max_s < migration.backoff_base_s:
            m.fail("backoff_max_s", "must be >= backoff_base_s")

    world = _world(top, file) if "world" in data else None

    resources: dict[str, Resource] = {}
    for r in top.tables("resources"):
        rid = r.ident("id")
        if rid in resources:
            r.fail("id", f"duplicate resource id {rid!r}")
        r.where = f"resources.{rid}"
        r.allow("id", "description", "handoff")
        resources[rid] = Resource(rid, r.get("description", str, ""), r.get("handoff", bool, False))

    tasks: dict[str, Task] = {}
    for t in top.tables("tasks"):
        tid = t.ident("id")
        if tid in tasks:
            t.fail("id", f"duplicate task id {tid!r}")
        t.where = f"tasks.{tid}"
        t.allow("id", "resources", "duration_s", "program", "description", "idempotent")
        res = t.id_list("resources")
        if not res:
            t.fail("resources", "a task must hold at least one resource")
        for i, rid in enumerate(res):
            if rid not in resources:
                t.fail(f"resources[{i}]", f"unknown resource {rid!r}")
        duration = t.number("duration_s", positive=True)
        program, sub, reason = parse_program(t.get("program", list))
        if program is None:
            t.fail("program" + sub, reason)
        for i, step in enumerate(program):
            for j, rid in enumerate(step.arg("resources") or () if step.op == "release" else ()):
                if rid not in res:
                    t.fail(f"program[{i}].resources[{j}]", f"{rid!r} is not a resource of this task")
        tasks[tid] = Task(tid, frozenset(res), program, duration, t.get("description", str, ""),
                          t.get("idempotent", bool, False))

    nodes = _nodes(top, file, resources)
    dist = _Reader(file, top.get("distributor", dict), "distributor")
    dist.allow("neighbours")
    entries = dist.id_list("neighbours", allow_empty=False)
    for i, nid in enumerate(entries):
        if nid not in nodes:
            dist.fail(f"neighbours[{i}]", f"unknown node {nid!r}")
    _check_reachable(file, nodes, entries)
    if not any(n.kind is NodeKind.ROBOT for n in nodes.values()):
        top.fail("nodes", "the site has no robot node, so no task could ever run")

    _check_fleet(file, nodes, world)
    _check_programs(file, tasks, nodes, world)
    jobs = jobs_from_tables(top.tables("jobs"), file, tasks)
    script, deferred = _script(top, file, tasks, nodes, resources)
    return Site(name, prefix, Path(path), resources, tasks, nodes, tuple(jobs), tuple(entries),
                time_scale, migration, world, script, deferred)


_WHEN_KEYS = ("kind", "job", "task", "robot", "agent")
_ACTIONS = ("edit", "drain", "resume", "start")


def _script(top: _Reader, file: str, tasks: Mapping[str, Task], nodes: Mapping[str, NodeSpec],
            resources: Mapping[str, Resource]) -> tuple[tuple[ScriptStep, ...], tuple[str, ...]]:
    steps: list[ScriptStep] = []
    deferred: list[str] = []
    for sr in top.tables("script"):
        sr.allow("when", "at_s", "delay_s", "edit", "drain", "resume", "start", "description")
        if ("when" in sr.data) == ("at_s" in sr.data):
            sr.fail("", "give either 'when' (an event to wait for) or 'at_s'")
        when: dict[str, Any] = {}
        if "when" in sr.data:
            w = _Reader(file, sr.get("when", dict), sr.path("when"))
            w.allow(*_WHEN_KEYS)
            when = {k: w.get(k, str) for k in w.data}
            if "kind" not in when:
                w.fail("kind", "missing (an event kind such as task_start or job_done)")
        at_s = sr.number("at_s", None, minimum=0.0)
        delay = sr.number("delay_s", 0.0, minimum=0.0)
        actions = [a for a in _ACTIONS if a in sr.data]
        if len(actions) != 1:
            sr.fail("", f"give exactly one action of {', '.join(_ACTIONS)}")
        action = actions[0]
        if action == "edit":
            e = _Reader(file, sr.get("edit", dict), sr.path("edit"))
            e.allow("kind", "task", "after", "program", "resources", "duration_s")
            kind = e.get("kind", str)
            if kind not in ("insert", "delete", "move", "replace"):
                e.fail("kind", f"unknown edit {kind!r} (insert, delete, move or replace)")
            tid = e.ident("task")
            if "program" in e.data:
                program, sub, reason = parse_program(e.get("program", list))
                if program is None:
                    e.fail("program" + sub, reason)
            elif tid not in tasks:
                e.fail("task", f"unknown task {tid!r} (define it in [[tasks]] or give its program)")
            if "after" in e.data and e.ident("after") not in tasks:
                e.fail("after", f"unknown task {e.data['after']!r}")
            for i, rid in enumerate(e.id_list("resources", [])):
                if rid not in resources:
                    e.fail(f"resources[{i}]", f"unknown resource {rid!r}")
            args: dict[str, Any] = dict(e.data)
        else:
            robot = sr.ident(action)
            if robot not in nodes or nodes[robot].robot is None:
                sr.fail(action, f"no robot node {robot!r}")
            if action == "start":
                deferred.append(robot)
            args = {"robot": robot}
        steps.append(ScriptStep(when, action, args, at_s, delay))
    return tuple(steps), tuple(deferred)


def _world(top: _Reader, file: str) -> WorldSpec:
    from sim_backend.layout import LAYOUTS

    w = _Reader(file, top.get("world", dict), "world")
    w.allow("layout", "seed", "noise", "physics_hz", "items", "charger")
    layout = w.get("layout", str, "paper-testbed")
    if layout not in LAYOUTS:
        w.fail("layout", f"unknown layout {layout!r} (known: {', '.join(LAYOUTS)})")
    hz = w.get("physics_hz", int, 100)
    if not 20 <= hz <= 1000:
        w.fail("physics_hz", f"must be 20 to 1000, got {hz}")
    items = w.get("items", int, 4)
    if not 0 <= items <= 1000:
        w.fail("items", f"must be 0 to 1000, got {items}")
    return WorldSpec(layout, w.get("seed", int, 0), w.number("noise", 0.0, minimum=0.0), hz,
                     items, w.get("charger", bool, True))


def _check_fleet(file: str, nodes: Mapping[str, NodeSpec], world: WorldSpec | None) -> None:
    by_driver: dict[str, dict[str, Mapping[str, Any]]] = {}
    for n in nodes.values():
        if n.robot is not None:
            by_driver.setdefault(n.robot.driver, {})[n.id] = n.robot.options
    for driver, robots in by_driver.items():
        if driver in NEEDS_WORLD and world is None:
            raise ConfigError(file, f"nodes.{next(iter(robots))}.driver",
                              f"{driver!r} robots live in a simulated world: add a [world] table")
        slots = None
        if world is not None and driver in NEEDS_WORLD:
            from sim_backend.layout import LAYOUTS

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


def _check_programs(file: str, tasks: Mapping[str, Task], nodes: Mapping[str, NodeSpec],
                    world: WorldSpec | None) -> None:
    """Conditions a program waits for must be reachable; robot options it names must exist."""
    colours = None
    if world is not None:
        from sim_backend.layout import LAYOUTS

        colours = {c.value for c in LAYOUTS[world.layout]().colours}
    robots = [n for n in nodes.values() if n.robot is not None]
    for task in tasks.values():
        for i, step in enumerate(task.program):
            args = dict(step.args)
            colour = args.get("colour") if step.op == "drive" else args.get("until")
            if colours is not None and step.op in ("drive", "follow_line", "follow_wall") \
                    and colour in {"red", "green", "blue", "yellow", "black", "white"} \
                    and colour not in colours:
                raise ConfigError(file, f"tasks.{task.id}.program[{i}]",
                                  f"waits for {colour!r}, which the {world.layout} floor does not have")
            count = args.get("count")
            if isinstance(count, str):
                for n in robots:
                    if count[1:] not in n.robot.options:
                        raise ConfigError(file, f"tasks.{task.id}.program[{i}].count",
                                          f"robot {n.id} has no option {count[1:]!r}")


def _nodes(top: _Reader, file: str, resources: Mapping[str, Resource]) -> dict[str, NodeSpec]:
    raw: list[tuple[_Reader, str, NodeKind, list[str]]] = []
    seen: set[str] = set()
    for n in top.tables("nodes"):
        nid = n.ident("id")
        if nid == DISTRIBUTOR:
            n.fail("id", f"{DISTRIBUTOR!r} is reserved for the Job Distributor")
        if nid in seen:
            n.fail("id", f"duplicate node id {nid!r}")
        seen.add(nid)
        n.where = f"nodes.{nid}"
        n.allow("id", "kind", "neighbours", "driver", "options", "resource", "description",
                "battery_threshold_mv", "rejoin_mv")
        kind_s = n.get("kind", str)
        try:
            kind = NodeKind(kind_s)
        except ValueError:
            n.fail("kind", f"unknown kind {kind_s!r} (robot, resource or relay)")
        raw.append((n, nid, kind, n.id_list("neighbours", allow_empty=False)))
    if not raw:
        top.fail("nodes", "a site needs at least one node")
    adjacency: dict[str, set[str]] = {nid: set() for _, nid, _, _ in raw}
    for n, nid, _, neigh in raw:
        for i, other in enumerate(neigh):
            if other not in adjacency:
                n.fail(f"neighbours[{i}]", f"unknown node {other!r}")
            if other == nid:
                n.fail(f"neighbours[{i}]", "a node cannot be its own neighbour")
            adjacency[nid].add(other)
            adjacency[other].add(nid)  # links are two-way
    nodes: dict[str, NodeSpec] = {}
    for n, nid, kind, neigh in raw:
        robot = None
        resource = None
        for key in ("battery_threshold_mv", "rejoin_mv"):
            if key in n.data and kind is not NodeKind.ROBOT:
                n.fail(key, "only robot nodes have a battery")
        if kind is NodeKind.ROBOT:
            driver = n.get("driver", str)
            if driver not in DRIVERS:
                n.fail("driver", f"unknown driver {driver!r} (known: {', '.join(DRIVERS)})")
            robot = RobotSpec(driver, dict(n.get("options", dict, {})))
            problem = check_options(driver, robot.options)
            if problem:
                n.fail(f"options.{problem[0]}" if problem[0] else "options", problem[1])
        else:
            for key in ("driver", "options"):
                if key in n.data:
                    n.fail(key, f"only robot nodes have a {key}")
        if "resource" in n.data:
            if kind is not NodeKind.RESOURCE:
                n.fail("resource", "only resource nodes embody a resource")
            resource = n.ident("resource")
            if resource not in resources:
                n.fail("resource", f"unknown resource {resource!r}")
        ordered = tuple(neigh) + tuple(sorted(adjacency[nid] - set(neigh)))
        threshold = n.number("battery_threshold_mv", None, minimum=0.0)
        rejoin = n.number("rejoin_mv", None, minimum=0.0)
        nodes[nid] = NodeSpec(nid, kind, ordered, robot, resource, threshold, rejoin)
    return nodes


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


def jobs_from_tables(tables: list[_Reader], file: str, tasks: Mapping[str, Task],
                     taken: Iterable[str] = ()) -> list[Job]:
    jobs: list[Job] = []
    ids = set(taken)
    for j in tables:
        jid = j.ident("id")
        j.where = f"jobs.{jid}"
        j.allow("id", "count", "sequences", "tasks", "after", "description")
        count = j.get("count", int, 1)
        if not 1 <= count <= MAX_COUNT:
            j.fail("count", f"must be 1 to {MAX_COUNT}, got {count}")
        sequences = _sequences(j, tasks)
        names = [jid] if count == 1 else [f"{jid}-{k}" for k in range(1, count + 1)]
        for name in names:
            if name in ids:
                j.fail("id", f"duplicate job id {name!r}")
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
    top = _Reader(source, {"jobs": data} if isinstance(data, list) else data, "")
    top.allow("jobs")
    return jobs_from_tables(top.tables("jobs"), source, site.tasks, taken)


def _sequences(j: _Reader, tasks: Mapping[str, Task]) -> tuple[tuple[str, ...], ...]:
    """Turn a job's tasks and precedences into independent sequences (Kahn's algorithm)."""
    if ("sequences" in j.data) == ("tasks" in j.data):
        j.fail("", "give either 'sequences' or 'tasks' (with 'after')")
    edges: list[tuple[str, str]] = []
    if "sequences" in j.data:
        if "after" in j.data:
            j.fail("after", "'after' goes with 'tasks', not with 'sequences'")
        raw = j.get("sequences", list)
        if not raw:
            j.fail("sequences", "a job needs at least one sequence")
        order: list[str] = []
        where: dict[str, int] = {}
        for s, seq in enumerate(raw):
            if not isinstance(seq, list) or not seq:
                j.fail(f"sequences[{s}]", "must be a non-empty list of task ids")
            for i, tid in enumerate(seq):
                if not isinstance(tid, str):
                    j.fail(f"sequences[{s}][{i}]", f"must be a task id, not {_tname(tid)}")
                if tid not in tasks:
                    j.fail(f"sequences[{s}][{i}]", f"unknown task {tid!r}")
                if where.setdefault(tid, s) != s:
                    j.fail(f"sequences[{s}][{i}]", f"task {tid!r} is already in sequences[{where[tid]}]; "
                                                   "a task may appear once per job")
                if tid not in order:
                    order.append(tid)
                if i:
                    edges.append((seq[i - 1], tid))
    else:
        order = j.id_list("tasks", allow_empty=False)
        for i, tid in enumerate(order):
            if tid not in tasks:
                j.fail(f"tasks[{i}]", f"unknown task {tid!r}")
        after = _Reader(j.file, j.get("after", dict, {}), j.path("after"))
        for tid, preds in after.data.items():
            if tid not in order:
                after.fail(tid, f"{tid!r} is not one of the job's tasks")
            for i, pred in enumerate(after.id_list(tid)):
                if pred not in order:
                    after.fail(f"{tid}[{i}]", f"{pred!r} is not one of the job's tasks")
                edges.append((pred, tid))
    return _kahn_chains(j, order, edges)


def _kahn_chains(j: _Reader, order: list[str], edges: list[tuple[str, str]]):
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
        j.fail("", f"cyclic job: tasks {', '.join(cyclic)} depend on each other in a circle "
                   "(a task may appear once per job)")
    for t in order:
        if len(pred[t]) > 1:
            j.fail("", f"task {t} waits for {len(pred[t])} tasks ({', '.join(pred[t])}); "
                       "a job is a set of independent sequences, so each task follows at most one")
        if len(succ[t]) > 1:
            j.fail("", f"task {t} is followed by {len(succ[t])} tasks ({', '.join(succ[t])}); "
                       "each task has at most one successor in its sequence")
    chains = []
    for head in (t for t in done if not pred[t]):
        chain = [head]
        while succ[chain[-1]]:
            chain.append(succ[chain[-1]][0])
        chains.append(tuple(chain))
    return tuple(chains)
