"""Typed model of a site: resources, tasks, jobs, nodes, robots, and robot states.

Everything here is built once by :mod:`teop_hw.config` from a validated file and then
passed around read-only (frozen dataclasses).
"""

from __future__ import annotations

import enum
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, TypeVar

_T = TypeVar("_T")


class NodeKind(enum.StrEnum):
    """The three node kinds of the paper's network W."""

    ROBOT = "robot"
    """R: hosts an agent platform and drives one paired robot."""
    RESOURCE = "resource"
    """Phi: a shared-resource node (smart rack, packing station); passes agents on."""
    RELAY = "relay"
    """Sigma: only passes agents on."""


@dataclass(frozen=True)
class Resource:
    """A shared resource. A ``handoff`` resource is a spot where one task of a sequence
    ends and the next begins: it passes from the one to the other (never merging them into
    one agent), and the next task releases it once the robot has left. A ``physical``
    resource is a place on the floor (a zone, a station): a robot lost while it holds one
    may still stand there, so it stays held until the robot comes back or is cleared; a
    data lock (``physical = false``) goes back when its robot is lost."""

    id: str
    description: str = ""
    handoff: bool = False
    physical: bool = True


@dataclass(frozen=True)
class WorldSpec:
    """The simulated warehouse (pymunk) the site's ``sim`` robots live in."""

    layout: str = "paper-testbed"
    seed: int = 0
    noise: float = 0.0
    physics_hz: int = 100
    items: int = 4
    charger: bool = True


@dataclass(frozen=True)
class Step:
    """One step of a task program (the declarative step language of :mod:`programs`)."""

    op: str
    args: tuple[tuple[str, Any], ...] = ()

    def arg(self, name: str, default: Any = None) -> Any:
        return dict(self.args).get(name, default)

    def to_json(self) -> dict[str, Any]:
        return {"op": self.op, **dict(self.args)}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "Step":
        items = {k: v for k, v in data.items() if k != "op"}
        return cls(str(data["op"]), tuple(sorted(items.items())))


@dataclass(frozen=True)
class Task:
    """A task template: the resources it holds, its program and its nominal duration."""

    id: str
    resources: frozenset[str]
    program: tuple[Step, ...]
    duration_s: float
    description: str = ""
    idempotent: bool = False
    """Safe to run again after an interrupted attempt (a robot lost mid-task): the
    distributor then re-runs it, logged ``rerun: true``; otherwise the job fails."""


@dataclass(frozen=True)
class Job:
    """A job: one or more sequences of task ids; sequences are independent of each other."""

    id: str
    sequences: tuple[tuple[str, ...], ...]

    @property
    def tasks(self) -> list[str]:
        return [t for seq in self.sequences for t in seq]


@dataclass(frozen=True)
class RobotSpec:
    """The robot paired with a robot node: which driver, and the driver's own options."""

    driver: str
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class NodeSpec:
    id: str
    kind: NodeKind
    neighbours: tuple[str, ...]
    robot: RobotSpec | None = None
    resource: str | None = None
    battery_threshold_mv: float | None = None
    rejoin_mv: float | None = None


@dataclass(frozen=True)
class MigrationSpec:
    """How roaming agents pace themselves (see :class:`teop_hw.agent.MigrationPolicy`)."""

    ack_timeout_s: float = 2.0
    lease_s: float = 3.0
    """A robot that cannot renew its lease with the distributor for this long stops moving
    and holds its task (see README "Leases and fencing")."""
    safety_delay_s: float = 1.0
    """After a robot's lease ran out, the distributor waits this much longer before it
    re-issues that robot's agents (Chubby's lock-delay)."""
    backoff_base_s: float = 0.02
    backoff_max_s: float = 1.0
    policy: str = "guided"
    """``guided`` (the default: towards the nearest robot whose beacon shows the state the
    agent serves, in O(distance) hops at any size; an agent with no such robot anywhere
    waits for one instead of walking) or ``conscientious`` (the paper's walk, least recently
    visited neighbour first: the baseline)."""


@dataclass(frozen=True)
class ScriptStep:
    """A scripted change during a run: when an event matching ``when`` is logged (or
    ``at_s`` seconds after the start), do ``action`` (edit, drain, resume, start)."""

    when: Mapping[str, Any]
    action: str
    args: Mapping[str, Any]
    at_s: float | None = None
    delay_s: float = 0.0


@dataclass(frozen=True)
class Site:
    name: str
    prefix: str
    path: Path
    resources: Mapping[str, Resource]
    tasks: Mapping[str, Task]
    nodes: Mapping[str, NodeSpec]
    jobs: tuple[Job, ...]
    distributor_neighbours: tuple[str, ...]
    time_scale: float = 1.0
    migration: MigrationSpec = MigrationSpec()
    world: WorldSpec | None = None
    script: tuple[ScriptStep, ...] = ()
    deferred: tuple[str, ...] = ()
    """Robot nodes whose hosts start later (by a script step ``start``)."""
    on_task_failure: str = "hold"
    """``hold``: a task that failed on a live robot keeps its resources and takes the robot
    out of the pool until an operator clears it (``teop fleet clear``); ``release``: give
    them back at once."""

    @property
    def robot_nodes(self) -> list[NodeSpec]:
        return [n for n in self.nodes.values() if n.kind is NodeKind.ROBOT]


# -- robot states -------------------------------------------------------------------------

DISTRIBUTOR = "jdist"
"""Node id of the Job Distributor in the agents' hop records."""


@dataclass(frozen=True, order=True)
class RobotState:
    """A robot's state, bound to a job: the paper's S_x^{Tj} "for job J".

    ``RobotState()`` is S1*, the free state. A robot that did T1 of job J2 (sequence 0) is
    in ``RobotState("J2", 0, "T2")``: waiting for T2 *of J2*. Because the job and sequence
    are part of the state, the T2 agent of J1 can never serve it.
    """

    job: str | None = None
    seq: int | None = None
    task: str | None = None

    @property
    def free(self) -> bool:
        return self.job is None

    def label(self) -> str:
        return "S1*" if self.free else f"S^{self.task}@{self.job}.{self.seq}"

    def to_json(self) -> dict[str, Any] | None:
        return None if self.free else {"job": self.job, "seq": self.seq, "task": self.task}

    @classmethod
    def from_json(cls, data: Mapping[str, Any] | None) -> "RobotState":
        if data is None:
            return FREE
        return cls(str(data["job"]), int(data["seq"]), str(data["task"]))


FREE = RobotState()


# -- the one schema for every number and id -------------------------------------------------
# Site files, jobs files, edits, fleet commands, CLI flags and wire messages all take their
# ranges from LIMITS and their ids from ID_PATTERN, so a number is refused the same way
# wherever it comes from. Shapes are msgspec Structs (extra fields forbidden); cross-checks
# (reachability, Kahn, fleet, capabilities) stay as code in :mod:`teop_hw.config`.

ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}\Z"
"""An id: a letter or digit, then letters, digits, ``_ . -``; 1 to 64 characters."""
PREFIX_PATTERN = r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*\Z"
"""A Zenoh key prefix such as ``teop/site-a`` (no wildcards, no empty chunks)."""
_PATTERN_REASONS = {
    ID_PATTERN: "is not a valid id (letters, digits, _ . -; 1 to 64 characters)",
    PREFIX_PATTERN: "is not a Zenoh key prefix like 'teop/site-a'",
}
MAX_FILE_BYTES = 4 * 1024 * 1024
"""Largest site or jobs file read (the 100-node emulation is 12 kB)."""
MAX_MESSAGE_BYTES = 1024 * 1024
"""Largest submission or edit accepted over the network."""
MAX_DEPTH = 32
"""Deepest nesting of tables and arrays in any input (a site needs 5)."""
MAX_ITEMS = 10_000
"""Most entries of any one list (nodes, tasks, jobs, sequences, steps)."""
MAX_TEXT = 4096
"""Longest free text (descriptions)."""


@dataclass(frozen=True)
class Limit:
    """The documented sane range of one number: ``lo`` .. ``hi`` (``lo`` excluded if
    ``open_lo``), in ``unit``; ``integer`` numbers must be whole."""

    lo: float
    hi: float
    unit: str = ""
    integer: bool = False
    open_lo: bool = False
    doc: str = ""

    def _fmt(self, x: float) -> str:
        return str(int(x)) if self.integer or (x == int(x) and abs(x) < 1e6) else f"{x:g}"

    def describe(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        lo, hi = self._fmt(self.lo), self._fmt(self.hi)
        if self.open_lo:
            return f"> {lo} and <= {hi}{unit}"
        return f"{lo} to {hi}{unit}"

    def check(self, value: Any) -> str | None:
        """The reason ``value`` is refused, or None."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"must be {'an integer' if self.integer else 'a number'}, not {type_name(value)}"
        if self.integer and not isinstance(value, int):
            return f"must be an integer, not {type_name(value)}"
        if isinstance(value, float) and not math.isfinite(value):
            return f"must be a finite number, got {value}"
        got = f"got {value:g}" if isinstance(value, float) else f"got {show_number(value)}"
        if self.open_lo and value <= self.lo:
            return f"must be > {self._fmt(self.lo)} (range {self.describe()}), {got}"
        if value < self.lo:
            return f"must be >= {self._fmt(self.lo)} (range {self.describe()}), {got}"
        if value > self.hi:
            return f"must be <= {self._fmt(self.hi)} (range {self.describe()}), {got}"
        return None

    def meta(self) -> Any:
        """This range as msgspec constraints (``Annotated[float, limit.meta()]``)."""
        import msgspec

        lo: float = int(self.lo) if self.integer else self.lo
        hi: float = int(self.hi) if self.integer else self.hi
        if self.open_lo:
            return msgspec.Meta(gt=lo, le=hi, extra={"limit": self})
        return msgspec.Meta(ge=lo, le=hi, extra={"limit": self})


_DAY_S = 86_400.0
LIMITS: dict[str, Limit] = {
    "time_scale": Limit(0, 100, open_lo=True, doc="multiplies every duration"),
    "duration_s": Limit(0, 3600, "s", open_lo=True, doc="a task's nominal duration"),
    "ack_timeout_s": Limit(0, 60, "s", open_lo=True, doc="hand-over acknowledgement timeout"),
    "lease_s": Limit(0, 60, "s", open_lo=True, doc="a robot's lease with the distributor"),
    "safety_delay_s": Limit(0, 60, "s", open_lo=True, doc="wait after a lease ran out before re-issuing"),
    "backoff_base_s": Limit(0, 10, "s", open_lo=True, doc="first dwell of an unmatched agent"),
    "backoff_max_s": Limit(0, 60, "s", open_lo=True, doc="cap of the doubling dwell"),
    "seed": Limit(0, 2**32 - 1, integer=True, doc="world random seed"),
    "noise": Limit(0, 10, "cm", doc="sensor noise (standard deviation)"),
    "physics_hz": Limit(20, 1000, "Hz", integer=True, doc="physics steps per simulated second"),
    "items": Limit(0, 1000, integer=True, doc="items on the shelves"),
    "battery_mv": Limit(0, 20_000, "mV", doc="battery threshold and rejoin level"),
    "count": Limit(1, MAX_ITEMS, integer=True, doc="copies of a job"),
    "at_s": Limit(0, _DAY_S, "s", doc="seconds after the start a script step fires"),
    "delay_s": Limit(0, 3600, "s", doc="delay after a script step's event"),
    # step arguments of task programs
    "seconds": Limit(0, 3600, "s", doc="wait step"),
    "value": Limit(-1e9, 1e9, doc="add/sub/div operand"),
    "distance_cm": Limit(0, 1000, "cm", open_lo=True, doc="range to stop at or keep to a wall"),
    "cm": Limit(0, 10_000, "cm", open_lo=True, doc="distance to drive by odometry"),
    "speed_pct": Limit(0, 100, "%", open_lo=True, doc="motor speed"),
    "angle_deg": Limit(0, 360, "deg", open_lo=True, doc="turn angle"),
    "timeout_s": Limit(0, 3600, "s", open_lo=True, doc="motion step timeout"),
    "step_count": Limit(1, 1000, integer=True, doc="markers to count"),
    # command-line flags
    "run_timeout_s": Limit(0, 7 * _DAY_S, "s", open_lo=True, doc="--timeout"),
    "snapshot_at_s": Limit(0, _DAY_S, "s", open_lo=True, doc="--snapshot-at"),
    "tolerance_s": Limit(0, 3600, "s", doc="--tolerance (clock skew)"),
    "processes": Limit(1, 64, integer=True, doc="--processes"),
    "robots": Limit(1, MAX_ITEMS, integer=True, doc="--robots"),
    "port": Limit(1, 65_535, integer=True, doc="--port"),
    "bench_seconds": Limit(0, 3600, "s", open_lo=True, doc="bench --seconds/--interval/--task-seconds"),
    "bench_count": Limit(1, MAX_ITEMS, integer=True, doc="bench --jobs/--tasks/--edits/--agents"),
    "relays": Limit(0, MAX_ITEMS, integer=True, doc="bench idle --relays"),
}


def type_name(value: Any) -> str:
    """How a value's type is named in messages (TOML's words)."""
    names = {str: "a string", int: "an integer", float: "a number", bool: "a boolean",
             list: "a list", dict: "a table", type(None): "nothing"}
    return names.get(type(value), type(value).__name__)


def show_id(value: Any, limit: int = 40) -> str:
    """A user-given id (or any value) for a message: escaped, quoted and at most ``limit``
    characters, so a hostile id can neither span lines nor drive the terminal."""
    text = value if isinstance(value, str) else repr(value)
    if len(text) > limit:
        return repr(text[:limit]) + f"... ({len(text)} characters)"
    return repr(text)


def show_number(value: int) -> str:
    text = str(value) if abs(value) < 10**30 else f"{value:.3e}"
    return text


class ShapeError(ValueError):
    """An input that does not fit its shape: ``field`` (dotted, relative) and ``reason``."""

    def __init__(self, field: str, reason: str) -> None:
        self.field, self.reason = field, reason
        super().__init__(f"{field}: {reason}" if field else reason)


def too_deep(data: Any, max_depth: int = MAX_DEPTH) -> bool:
    """True if tables and arrays nest deeper than ``max_depth`` (checked without recursion)."""
    stack = [(data, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, Mapping):
            children: Any = item.values()
        elif isinstance(item, (list, tuple)):
            children = item
        else:
            continue
        if depth > max_depth:
            return True
        stack.extend((c, depth + 1) for c in children)
    return False


def decode_json(payload: bytes | str, *, limit: int = MAX_MESSAGE_BYTES) -> Any:
    """JSON from the network, size- and depth-limited; ShapeError on anything wrong."""
    if len(payload) > limit:
        raise ShapeError("", f"message of {len(payload)} bytes (at most {limit})")
    try:
        data = json.loads(payload)
    except RecursionError:
        raise ShapeError("", f"nested deeper than {MAX_DEPTH} levels") from None
    except (ValueError, TypeError) as exc:  # UnicodeDecodeError is a ValueError
        raise ShapeError("", f"not JSON: {str(exc).splitlines()[0]}") from None
    if too_deep(data):
        raise ShapeError("", f"nested deeper than {MAX_DEPTH} levels")
    return data


def shape(data: Any, cls: type[_T]) -> _T:
    """``data`` converted to the msgspec Struct ``cls``; ShapeError (one line) if it does not fit."""
    import msgspec

    try:
        return msgspec.convert(data, cls)
    except msgspec.ValidationError as exc:
        raise _explain(str(exc), data, cls) from None
    except RecursionError:
        raise ShapeError("", f"nested deeper than {MAX_DEPTH} levels") from None


_AT = re.compile(r"(?s)(.*) - at `(?:key` in `)?\$(.*)`\Z")
_TOKEN = re.compile(r"\.([^.\[]+)|\[(\d+|\.\.\.)\]")
_WHAT = {"str": "a string", "int": "an integer", "float": "a number", "bool": "a boolean",
         "array": "a list", "object": "a table", "null": "nothing", "datetime": "a date-time",
         "date": "a date", "time": "a time"}


def _explain(message: str, data: Any, cls: type) -> ShapeError:
    import msgspec.inspect as mi

    match = _AT.fullmatch(message)
    body, path = (match.group(1), match.group(2)) if match else (message, "")
    tokens: list[str | int] = []
    for name, index in _TOKEN.findall(path):
        tokens.append(name if name else (int(index) if index.isdigit() else "..."))
    info: Any = mi.type_info(cls)
    value: Any = data
    for tok in tokens:
        info = _step(info, tok)
        if isinstance(tok, int) and isinstance(value, (list, tuple)) and tok < len(value):
            value = value[tok]
        elif isinstance(tok, str) and isinstance(value, Mapping):
            value = value.get(tok)
        else:
            value = None
    field = _join(tokens)
    if m := re.fullmatch(r"(?s)Object contains unknown field `(.*)`", body):
        key = m.group(1)
        allowed = ", ".join(f.encode_name for f in _bare(info).fields) if isinstance(
            _bare(info), mi.StructType) else ""
        return ShapeError(_join([*tokens, key]), f"unknown key (allowed: {allowed})")
    if m := re.fullmatch(r"(?s)Object missing required field `(.*)`", body):
        return ShapeError(_join([*tokens, m.group(1)]), "missing")
    leaf = _bare(info)
    if m := re.fullmatch(r"Expected `([^`]*)`, got `([^`]*)`", body):
        got = _WHAT.get(m.group(2), m.group(2))
        if isinstance(leaf, mi.StrType) and leaf.pattern == ID_PATTERN:
            return ShapeError(field, f"must be an identifier, not {got} ({show_id(value)} is not a valid id)")
        want = " or ".join(_WHAT.get(w, w) for w in m.group(1).split(" | ") if w != "null")
        return ShapeError(field, f"must be {want}, not {got}")
    if body.startswith("Invalid enum value") and isinstance(leaf, mi.LiteralType):
        return ShapeError(field, f"{show_id(value)} is not one of {', '.join(map(str, leaf.values))}")
    limit = _limit(info)
    if limit is not None:
        return ShapeError(field, limit.check(value) or body)
    if isinstance(leaf, mi.StrType):
        if leaf.pattern in _PATTERN_REASONS:
            return ShapeError(field, f"{show_id(value)} {_PATTERN_REASONS[leaf.pattern]}")
        if leaf.max_length is not None and isinstance(value, str) and len(value) > leaf.max_length:
            return ShapeError(field, f"at most {leaf.max_length} characters, got {len(value)}")
    if isinstance(leaf, (mi.ListType, mi.DictType)) and isinstance(value, (list, Mapping)):
        if leaf.min_length and len(value) < leaf.min_length:
            return ShapeError(field, "must not be empty")
        if leaf.max_length is not None and len(value) > leaf.max_length:
            return ShapeError(field, f"at most {leaf.max_length} entries, got {len(value)}")
    return ShapeError(field, " ".join(body.split()))


def _bare(info: Any) -> Any:
    """The type inside Metadata and optional unions (``X | None``)."""
    import msgspec.inspect as mi

    while True:
        if isinstance(info, mi.Metadata):
            info = info.type
        elif isinstance(info, mi.UnionType):
            real = [t for t in info.types if not isinstance(t, mi.NoneType)]
            if len(real) != 1:
                return info
            info = real[0]
        else:
            return info


def _limit(info: Any) -> "Limit | None":
    import msgspec.inspect as mi

    while True:
        if isinstance(info, mi.Metadata):
            limit = (info.extra or {}).get("limit")
            if isinstance(limit, Limit):
                return limit
            info = info.type
        elif isinstance(info, mi.UnionType):
            real = [t for t in info.types if not isinstance(t, mi.NoneType)]
            if len(real) != 1:
                return None
            info = real[0]
        else:
            return None


def _step(info: Any, tok: str | int) -> Any:
    import msgspec.inspect as mi

    info = _bare(info)
    if isinstance(info, mi.StructType) and isinstance(tok, str):
        return next((f.type for f in info.fields if f.encode_name == tok), mi.AnyType())
    if isinstance(info, (mi.ListType, mi.VarTupleType)):
        return info.item_type
    if isinstance(info, mi.DictType):
        return info.value_type
    return mi.AnyType()


def _join(tokens: list[str | int]) -> str:
    out = ""
    for tok in tokens:
        if isinstance(tok, int):
            out += f"[{tok}]"
        elif tok == "...":
            out += "[...]"
        else:
            key = tok if re.fullmatch(r"[A-Za-z0-9_\-]+", tok) else show_id(tok)
            out += f".{key}" if out else key
    return out
