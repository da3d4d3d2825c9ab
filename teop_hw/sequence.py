"""On-the-fly programming (paper Section 5.4): edits, the versioned state transition
database every robot node keeps, and the sequence agent mu_seq that carries new versions.

An edit rewrites sequences of task ids:

* ``insert X after T``: X runs after T (in every sequence that has T and not yet X);
* ``delete T``: T is skipped wherever it has not started;
* ``move T after U``: T is taken out and put back after U;
* ``replace T``: T gets a new program and/or resources (agents released from then on).

Robots decide their own next state from their database: after a task, a robot takes the
successor its database names, from the plan its job started with plus every edit since. So
a robot mid-job continues with the new successor and never redoes a finished task; a task
inserted before a point the robot has already passed is not run for that job.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Annotated, Any, Iterable, Literal, Mapping, Sequence

import msgspec

from .errors import AgentRejected, TeopError
from .model import ID_PATTERN, LIMITS, MAX_ITEMS, ShapeError, decode_json, shape, too_deep, type_name
from .programs import parse_program

EDIT_KINDS = ("insert", "delete", "move", "replace")


class EditError(TeopError):
    """An edit that would break a job or names something unknown; nothing was changed."""

    exit_code = 2


class MalformedEdit(EditError, ValueError):
    """An edit that does not fit the schema: ``field`` of the edit and the ``reason``.
    (Also a ValueError, so callers that catch malformed JSON catch it too.)"""

    def __init__(self, field: str, reason: str) -> None:
        self.field, self.reason = field, reason
        super().__init__(f"edit.{field}: {reason}" if field else f"edit: {reason}")


_Id = Annotated[str, msgspec.Meta(pattern=ID_PATTERN)]


class EditShape(msgspec.Struct, forbid_unknown_fields=True):
    """The shape of an edit, the same in a site's ``[[script]]``, ``teop edit`` and on the wire."""

    kind: Literal["insert", "delete", "move", "replace"]
    task: _Id
    after: _Id | None = None
    program: Annotated[list[Any], msgspec.Meta(max_length=MAX_ITEMS)] | None = None
    resources: Annotated[list[_Id], msgspec.Meta(max_length=64)] | None = None
    duration_s: Annotated[float, LIMITS["duration_s"].meta()] | None = None


def check_edit(data: Any) -> EditShape:
    """Validate an edit's shape, ranges, ids and program; MalformedEdit names the field."""
    if not isinstance(data, Mapping):
        raise MalformedEdit("", f"an edit is a table like {{kind = \"delete\", task = \"T2\"}}, "
                                f"not {type_name(data)}")
    if too_deep(data):
        raise MalformedEdit("", "nested too deeply")
    try:
        e = shape(data, EditShape)
    except ShapeError as exc:
        raise MalformedEdit(exc.field, exc.reason) from None
    if e.kind in ("insert", "move") and e.after is None:
        raise MalformedEdit("after", f"{e.kind} needs the task it follows")
    if e.kind in ("delete", "replace") and e.after is not None:
        raise MalformedEdit("after", f"goes with insert or move, not {e.kind}")
    if e.after is not None and e.after == e.task:
        raise MalformedEdit("after", "a task cannot follow itself")
    for name in ("program", "resources", "duration_s"):
        if e.kind in ("delete", "move") and getattr(e, name) is not None:
            raise MalformedEdit(name, f"goes with insert or replace, not {e.kind}")
    if e.program is not None:
        program, sub, reason = parse_program(e.program)
        if program is None:
            raise MalformedEdit("program" + sub, reason)
    if e.resources is not None:
        if not e.resources:
            raise MalformedEdit("resources", "a task must hold at least one resource")
        if len(set(e.resources)) != len(e.resources):
            raise MalformedEdit("resources", "a resource is listed twice")
    return e


def parse_edit(payload: bytes | str) -> "Edit":
    """An edit received over the network (size-, depth- and schema-checked)."""
    try:
        data = decode_json(payload)
    except ShapeError as exc:
        raise MalformedEdit("", exc.reason) from None
    return Edit.from_json(data)


@dataclass(frozen=True)
class Edit:
    kind: str
    task: str
    after: str | None = None
    program: tuple[dict[str, Any], ...] | None = None
    resources: tuple[str, ...] | None = None
    duration_s: float | None = None

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kind": self.kind, "task": self.task}
        if self.after is not None:
            d["after"] = self.after
        if self.program is not None:
            d["program"] = list(self.program)
        if self.resources is not None:
            d["resources"] = list(self.resources)
        if self.duration_s is not None:
            d["duration_s"] = self.duration_s
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "Edit":
        """An edit from its JSON/TOML table; MalformedEdit (a ValueError) if it does not fit."""
        e = check_edit(d)
        return cls(e.kind, e.task, e.after,
                   tuple(e.program) if e.program is not None else None,
                   tuple(e.resources) if e.resources is not None else None,
                   e.duration_s)

    def describe(self) -> str:
        if self.kind in ("insert", "move"):
            return f"{self.kind} {self.task} after {self.after}"
        return f"{self.kind} {self.task}"


def apply_edit(seq: Sequence[str], edit: Edit) -> list[str]:
    """One edit applied to one sequence of task ids (unaffected sequences come back as is)."""
    out = list(seq)
    if edit.kind == "insert":
        if edit.after in out and edit.task not in out:
            out.insert(out.index(edit.after) + 1, edit.task)
    elif edit.kind == "delete":
        if edit.task in out:
            out.remove(edit.task)
    elif edit.kind == "move":
        if edit.task in out and edit.after in out and edit.task != edit.after:
            out.remove(edit.task)
            out.insert(out.index(edit.after) + 1, edit.task)
    return out


def apply_edits(seq: Sequence[str], edits: Iterable[Edit], passed: Iterable[str] = ()) -> list[str]:
    """Edits applied in order. ``passed`` are tasks a robot has gone beyond: an insert or a
    move to right after one of them is too late for this job and is left out."""
    passed = set(passed)
    out = list(seq)
    for e in edits:
        if e.kind in ("insert", "move") and (e.after in passed or e.task in passed):
            continue
        out = apply_edit(out, e)
    return out


def next_task(now: Sequence[str], done: Iterable[str]) -> str | None:
    """The first task of the robot's current plan it has not done; None: sequence over."""
    done = set(done)
    return next((t for t in now if t not in done), None)


def successor(plan: Sequence[str], done: Iterable[str], last: str, edits: Iterable[Edit]) -> str | None:
    """The next task after ``last`` under ``edits``, never one of ``done``; None: finished.

    Edits at or after ``last`` take effect (an insert right after the task that just ended
    runs next); edits before it come too late for this job. If ``last`` is no longer in the
    edited plan (deleted while it ran), the robot continues from where it stood."""
    passed = set(done) - {last}
    done = set(done) | {last}
    now = apply_edits(plan, edits, passed)
    if last in now:
        after = now[now.index(last) + 1:]
    else:
        later = set(plan[plan.index(last) + 1:]) if last in plan else set()
        first = next((i for i, t in enumerate(now) if t in later), len(now))
        after = now[first:]
    return next((t for t in after if t not in done), None)


@dataclass
class StateTransitionDB:
    """A robot node's versioned state transition database: the edit log since version 0."""

    version: int = 0
    edits: list[tuple[int, Edit]] = field(default_factory=list)

    def since(self, version: int) -> list[Edit]:
        return [e for v, e in self.edits if v > version]

    def update(self, version: int, edits: Sequence[tuple[int, Edit]]) -> bool:
        """Adopt a newer version (its full log); False if this one is as new already."""
        if version <= self.version:
            return False
        self.version = version
        self.edits = list(edits)
        return True

    def to_json(self) -> dict[str, Any]:
        return {"version": self.version, "edits": [[v, e.to_json()] for v, e in self.edits]}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "StateTransitionDB":
        return cls(int(d["version"]), [(int(v), Edit.from_json(e)) for v, e in d["edits"]])


@dataclass
class SequenceAgent:
    """mu_seq: carries a database version to every robot it is sent to, then ends."""

    id: str
    site: str
    db: StateTransitionDB
    targets: list[str]
    updated: list[str] = field(default_factory=list)
    visits: dict[str, int] = field(default_factory=dict)
    hops: int = 0
    hop_seq: int = 0
    released_ts: float = 0.0
    missed: list[str] = field(default_factory=list)
    retries: int = 0
    grant: str = ""  # J_Dist's grant as it came (a host keeps it with the database it brought)

    @property
    def key(self) -> tuple[str, int]:
        return (self.id, self.db.version)

    def to_bytes(self) -> bytes:
        return json.dumps({"v": 1, "type": "sequence", "id": self.id, "site": self.site,
                           "db": self.db.to_json(), "targets": self.targets, "updated": self.updated,
                           "visits": self.visits, "hops": self.hops, "hop_seq": self.hop_seq,
                           "released_ts": self.released_ts, "missed": self.missed,
                           "retries": self.retries}, separators=(",", ":")).encode()

    @classmethod
    def from_json(cls, d: Mapping[str, Any], *, site: str) -> "SequenceAgent":
        try:
            if d["site"] != site:
                raise AgentRejected(f"sequence agent belongs to site {d['site']!r}, not {site!r}")
            return cls(str(d["id"]), site, StateTransitionDB.from_json(d["db"]),
                       [str(t) for t in d["targets"]], [str(t) for t in d["updated"]],
                       {str(k): int(v) for k, v in d["visits"].items()}, int(d["hops"]),
                       int(d["hop_seq"]), float(d["released_ts"]),
                       [str(t) for t in d.get("missed", [])], int(d.get("retries", 0)))
        except AgentRejected:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise AgentRejected(f"malformed sequence agent: {exc}") from None
