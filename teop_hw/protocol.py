"""The wire protocol of a site: every Zenoh key expression and every message, in one place.

Keys are relative to the site prefix (``Transport.key(keys...)`` puts the prefix in front)::

    node/<id>/inbox      queryable  agent and mu_seq hand-overs to node <id>     Inbox
    node/<id>/custody    queryable  which agents the node holds (recovery audit)   Custody
    node/<id>/control    queryable  operator orders for a robot                   RobotOrder -> OrderApplied
    node/<id>/owner      queryable  which host runs node <id> (start time, token)  Owner
    node/<id>/stdb       queryable  the node's state transition database           StdbWire
    state/<robot>        put+query  a robot's beacon                             Beacon
    jdist/inbox          queryable  agents (and mu_seq reports) returning          Inbox
    jdist/claim          queryable  "is this copy current?" before a task          Claim -> ClaimVerdict
    jdist/lease          queryable  a robot's lease renewal                       Lease -> LeaseGrant
    jdist/release        queryable  hand-off resources relinquished mid-task        Release
    jdist/freed          queryable  a robot an edit left with nothing to do        Freed
    jdist/doubt          queryable  a hand-over whose receiver died in doubt       Doubt
    jdist/control        queryable  operator orders (cancel, drain, pause ...)     OperatorOrder
    jdist/control-state  queryable  the standing orders, for late joiners          ControlState
    jdist/stdb           queryable  the state transition database                  StdbWire
    jdist/submit, jdist/status, jdist/edit   submissions, status, edits
    control/state        put        standing orders (cancelled, recalled, fenced)  ControlState
    events/inbox         queryable  event records from the sinks                   EventBatch
    log/<source>         put        records the log accepted, for followers
    telemetry/robots     put        robot telemetry for attached consoles
    alive/node/<id>      token      a running host;  alive/robot/<id>: a robot in the pool
    alive/jdist          token      the running Job Distributor
    central/server, central/robot/<id>, central/go   the central baseline (teop_hw.central)

Messages are msgspec Structs with today's JSON field names. Where one key carries several
kinds (a node's inbox: mobile agents and mu_seq) they are tagged by ``type``. Everything
received is decoded once, at the boundary, by :func:`decode`: size-limited, depth-limited by
its schema, and any failure is one typed project error with a reason (:class:`AgentRejected`
for what a handler was sent, :class:`TransportError` for a reply), never a library traceback.
"""

from __future__ import annotations

import re
from collections import OrderedDict
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar, Union

import msgspec

from .errors import AgentRejected, TeopError, TransportError
from .model import FREE, LIMITS, MAX_ITEMS, MAX_MESSAGE_BYTES, RobotState, Step
from .programs import parse_program
from .sequence import Edit, SequenceAgent, StateTransitionDB

_T = TypeVar("_T")

# -- key expressions ------------------------------------------------------------------------------

_NOT_IN_ID = frozenset("/*$?#")


def _id(name: str) -> str:
    """A node or source id as a key chunk (never a wildcard or a second chunk)."""
    if not name or _NOT_IN_ID & set(name):
        raise ValueError(f"{name[:40]!r} cannot be part of a key")
    return name


def node_inbox(node: str) -> str:
    return f"node/{_id(node)}/inbox"


def node_custody(node: str) -> str:
    return f"node/{_id(node)}/custody"


def node_control(node: str) -> str:
    return f"node/{_id(node)}/control"


def node_owner(node: str) -> str:
    return f"node/{_id(node)}/owner"


def node_stdb(node: str) -> str:
    return f"node/{_id(node)}/stdb"


def state(robot: str) -> str:
    """A robot's beacon (published, and answered on query)."""
    return f"state/{_id(robot)}"


def log(source: str) -> str:
    return f"log/{_id(source)}"


def alive_node(node: str) -> str:
    return f"alive/node/{_id(node)}"


def alive_robot(robot: str) -> str:
    return f"alive/robot/{_id(robot)}"


def central_robot(robot: str) -> str:
    """The central baseline's order queue of one robot."""
    return f"central/robot/{_id(robot)}"


ALL_CUSTODY = "node/*/custody"
BEACONS = "state/*"
JDIST_RETURN = "jdist/inbox"
JDIST_CLAIM = "jdist/claim"
JDIST_LEASE = "jdist/lease"
JDIST_RELEASE = "jdist/release"
JDIST_FREED = "jdist/freed"
JDIST_DOUBT = "jdist/doubt"
JDIST_CONTROL = "jdist/control"
JDIST_CONTROL_STATE = "jdist/control-state"
JDIST_STDB = "jdist/stdb"
JDIST_SUBMIT = "jdist/submit"
JDIST_STATUS = "jdist/status"
JDIST_EDIT = "jdist/edit"
CONTROL_STATE = "control/state"
EVENTS_INBOX = "events/inbox"
EVENTS_ALL = "events/**"
LOG_ALL = "log/**"
TELEMETRY_ROBOTS = "telemetry/robots"
TELEMETRY_ALL = "telemetry/**"
ALIVE_NODES = "alive/node/*"
ALIVE_ROBOTS = "alive/robot/*"
ALIVE_JDIST = "alive/jdist"
CENTRAL_SERVER = "central/server"
CENTRAL_GO = "central/go"

ACK = b"ack"
"""The reply of a hand-over the receiver took (or had taken already)."""

# -- shared pieces --------------------------------------------------------------------------------

MAX_TEXT = 4096
"""Longest free text in a message (a reason); :func:`clip` makes what we send fit."""
MAX_GRANT = 65536
_Str = Annotated[str, msgspec.Meta(max_length=256)]
_Text = Annotated[str, msgspec.Meta(max_length=MAX_TEXT)]
_Int = Annotated[int, msgspec.Meta(ge=-(2**62), le=2**62)]
_Strs = Annotated[list[_Str], msgspec.Meta(max_length=MAX_ITEMS)]
AgentKey = tuple[_Str, _Str, _Int]
"""(agent id, distributor incarnation, epoch): one incarnation of an agent."""
_Value = Union[_Text, int, float, bool, None, _Strs]


class _Wire(msgspec.Struct, forbid_unknown_fields=True):
    """A wire message: unknown fields are refused (a typo or a forgery is not ignored)."""


class StateWire(_Wire):
    """A robot state bound to a job (``null`` on the wire is S1*, the free state)."""

    job: _Str
    seq: _Int
    task: _Str


# -- agents ---------------------------------------------------------------------------------------


class TaskWire(_Wire):
    task: _Str
    resources: Annotated[list[_Str], msgspec.Meta(max_length=64)]
    program: msgspec.Raw
    """The program's JSON as received: validated once per distinct program, not per hop."""
    duration_s: Annotated[float, LIMITS["duration_s"].meta()]


class AgentWire(_Wire, tag="agent", tag_field="type"):
    """A mobile agent as it travels (``type`` may be absent: agents saved before it was added)."""

    id: _Str
    site: _Str
    job: _Str
    seq: _Int
    tasks: Annotated[list[TaskWire], msgspec.Meta(max_length=MAX_ITEMS)]
    serves: StateWire | None
    sets: StateWire | None
    epoch: _Int
    mode: Literal["roaming", "returning"]
    hop_seq: _Int
    hops: _Int
    visits: Annotated[dict[_Str, _Int], msgspec.Meta(max_length=MAX_ITEMS)]
    misses: _Int
    outcome: Annotated[dict[_Str, _Value], msgspec.Meta(max_length=64)] | None = None
    plan: _Strs = msgspec.field(default_factory=list)
    plan_version: _Int = 0
    inc: _Str = ""
    rerun: bool = False
    grant: Annotated[str, msgspec.Meta(max_length=MAX_GRANT)] = ""
    """The distributor's word on this agent (its signature, see :mod:`teop_hw.security`):
    every host passes it on unchanged."""
    booked_for: _Str = ""
    """``ROBOT@TOKEN``: J_Dist released this copy to the robot already booked for its sequence,
    under that robot's current lease token; the robot starts it without a claim (unsigned sites)."""
    v: Literal[1] = 1


_Step = Union[_Str, Annotated[dict[_Str, Union[_Text, int, float, bool, _Strs]], msgspec.Meta(max_length=64)]]
_Program = Annotated[list[_Step], msgspec.Meta(max_length=MAX_ITEMS)]


class EditWire(_Wire):
    kind: _Str
    task: _Str
    after: _Str | None = None
    program: _Program | None = None
    resources: Annotated[list[_Str], msgspec.Meta(max_length=64)] | None = None
    duration_s: float | None = None


class StdbWire(_Wire):
    """A state transition database: its version and the edit log since version 0."""

    version: _Int
    edits: Annotated[list[tuple[_Int, EditWire]], msgspec.Meta(max_length=MAX_ITEMS)]
    agent: _Str = ""
    """The mu_seq copy (or J_Dist's answer, ``stdb-vN``) that brought this version."""
    grant: Annotated[str, msgspec.Meta(max_length=MAX_GRANT)] = ""
    """J_Dist's grant over that copy's database (signed sites): a host keeps it with the database."""


class SequenceWire(_Wire, tag="sequence", tag_field="type"):
    """mu_seq, the sequence agent carrying a database version to the robots."""

    id: _Str
    site: _Str
    db: StdbWire
    targets: _Strs
    updated: _Strs
    visits: Annotated[dict[_Str, _Int], msgspec.Meta(max_length=MAX_ITEMS)]
    hops: _Int
    hop_seq: _Int
    released_ts: float
    missed: _Strs = msgspec.field(default_factory=list)
    retries: _Int = 0
    grant: Annotated[str, msgspec.Meta(max_length=MAX_GRANT)] = ""
    v: Literal[1] = 1


Inbox = Union[AgentWire, SequenceWire]
"""What a node's inbox (and J_Dist's) receives."""

# -- robots and the distributor -------------------------------------------------------------------


class Beacon(_Wire):
    robot: _Str
    state: StateWire | None
    busy: bool
    accepting: bool = True
    working: StateWire | None = None  # the job, sequence and task the resident agent runs


class ControlState(_Wire):
    """J_Dist's standing orders (incarnation ``inc``, ``version`` counting changes)."""

    version: _Int
    inc: _Str
    cancelled: _Strs
    recalled: _Strs
    fenced: Annotated[list[AgentKey], msgspec.Meta(max_length=MAX_ITEMS)]


class Claim(_Wire):
    robot: _Str
    agent: AgentKey
    job: _Str
    seq: _Int


class ClaimVerdict(_Wire):
    ok: bool
    stale: bool = False
    lost: bool = False


class Lease(_Wire):
    robot: _Str
    state: StateWire | None
    resident: AgentKey | None
    in_pool: bool
    # How the robot is, for the operator's status (J_Dist decides nothing on them):
    out: _Str = ""  # why it is out of the pool, or leaves it after its job ("" when it takes work)
    link: _Str = ""  # its driver link: ok, degraded, lost, disconnected
    battery_mv: float | None = None
    threshold_mv: float | None = None


class LeaseGrant(_Wire):
    ok: bool
    lost: bool = False
    inc: _Str = ""
    control_version: _Int = -1
    token: _Str = ""  # the robot's booking token: new at every J_Dist start and every loss of the robot
    held: _Text = ""  # lost mid-task and not cleared: why the robot stays out of service
    resumed: bool = False  # lost mid-task and back before anyone cleared it: its task goes on


class Release(_Wire):
    agent: _Str
    epoch: _Int
    robot: _Str
    resources: Annotated[list[_Str], msgspec.Meta(max_length=64)]
    inc: _Str = ""


class Freed(_Wire):
    job: _Str
    seq: _Int
    robot: _Str
    now: _Strs
    stdb_version: _Int


class Doubt(_Wire):
    agent: AgentKey
    node: _Str
    reporter: _Str


class RobotOrder(msgspec.Struct):
    """An operator order for one robot, as J_Dist forwards it (the whole order, so fields
    another order kind uses are passed over, not refused)."""

    op: _Str
    robot: _Str | None = None
    mv: float | None = None
    agent: tuple[_Str, _Str, _Int] | None = None  # revoke: the copy J_Dist booked for this robot
    state: StateWire | None = None  # restart: the state the operator put the robot back in
    done: Annotated[list[_Str], msgspec.Meta(max_length=1024)] | None = None  # restart: its sequence's tasks done


class OrderApplied(_Wire):
    applied: _Text
    in_pool: bool
    state: _Str


class OperatorOrder(msgspec.Struct, omit_defaults=True):
    """An operator's order to J_Dist (``jdist/control``): fields it does not use are left out."""

    op: _Str
    robot: _Str | None = None
    job: _Str | None = None
    mv: float | None = None
    by: _Text | None = None  # clear: who cleared the robot
    then: _Str | None = None  # clear: what becomes of a lost robot's task (fail, rerun, restart)


class Custody(_Wire):
    node: _Str
    present: Annotated[list[tuple[_Str, _Str, _Int, bool]], msgspec.Meta(max_length=MAX_ITEMS)]
    recent: Annotated[list[tuple[_Str, _Str, _Int, _Str, float]], msgspec.Meta(max_length=MAX_ITEMS)]


Owner = tuple[float, _Str]
"""A host's answer for its node: its start time (wall clock) and a random token."""


class Submission(_Wire):
    """Jobs for J_Dist (``teop submit``): the jobs are checked by :func:`teop_hw.config.jobs_from_json`."""

    jobs: Annotated[list[Any], msgspec.Meta(max_length=MAX_ITEMS)]
    source: _Text = "<submit>"


class SubmitReply(_Wire):
    """J_Dist's answer to a submission: the ids of the jobs it accepted."""

    accepted: _Strs


class EditReply(_Wire):
    """J_Dist's answer to a sequence edit: the state transition database's new version."""

    version: _Int


Record = dict[_Str, Any]
"""A JSON object whose fields its handler checks (an edit: :meth:`teop_hw.sequence.Edit.from_json`)."""
Status = dict[_Str, Any]
RobotReply = dict[_Str, Any]
"""A host's answer to a :class:`RobotOrder` (as J_Dist reads it): :class:`OrderApplied`'s or :class:`RevokeReply`'s."""


class RevokeReply(_Wire, omit_defaults=True):
    """A host's answer to ``revoke``: whether it holds that copy (and runs it), or has fenced it now."""

    present: bool
    fenced: bool = False


def order_of(order: OperatorOrder) -> dict[str, Any]:
    """An operator order as J_Dist applies it: the fields it carries."""
    return {k: v for k, v in msgspec.structs.asdict(order).items() if v is not None}
"""J_Dist's status (``jdist/status``, and the ``status`` order): read by the console and ``teop fleet``."""


class ControlReply(msgspec.Struct):
    """J_Dist's answer to an operator order: the one line saying what it applied (a ``status``
    order answers with the whole status, other fields passed over here)."""

    applied: _Text = ""


class EventBatch(_Wire, kw_only=True):
    """Records of one sink stream; ``low`` is its lowest unacknowledged sequence number. The
    records stay plain objects (the log judges each one: a record that is not one is skipped)."""

    stream: str
    source: str = ""
    low: int = 0
    records: Annotated[list[Any], msgspec.Meta(max_length=100_000)]


EVENT_BATCH_LIMIT = 256 << 20
"""Bytes of one event batch the log reads at most (a batch holds up to 500 records of any size)."""


class EventAck(_Wire):
    acked: _Int
    new: _Int


# -- who speaks and who sends on each key (the guard's rules and the router's ACL) ------------------


@dataclass(frozen=True)
class KeyAccess:
    """Who owns a key (alone speaks on it: replies, publications, its queryable) and who may send to it.

    ``pattern`` is a key relative to the site prefix: ``<node>`` is one node id (``*`` there means
    "any host's"), a last ``**`` any rest. Owners: ``distributor``, ``log`` (roles), ``node`` (the
    host of ``<node>``), ``host`` (any host), ``any`` (any host, the log or the distributor)."""

    pattern: str
    owner: str
    senders: frozenset[str]
    """Roles that may query it (``*``: anyone with a credential; none: publications only)."""
    message: Any = None
    """The Struct it carries (None: a liveliness token, or several kinds checked by the handler)."""
    node_senders: str = ""
    """``neighbours``: only hosts of a neighbour of ``<node>``; ``self``: only its own host."""
    check: str = ""
    """The guard's payload check for it (:mod:`teop_hw.security`)."""
    any_node: bool = True
    """Whether ``<node>`` may be ``*`` (a query of every host's)."""


_HOSTS = frozenset({"host"})
_OPERATORS = frozenset({"operator", "distributor"})
_ANYONE = frozenset({"*"})
_NOBODY: frozenset[str] = frozenset()

ACCESS: tuple[KeyAccess, ...] = (
    KeyAccess(JDIST_RETURN, "distributor", _HOSTS, Inbox, check="jdist-inbox"),
    KeyAccess(JDIST_RELEASE, "distributor", _HOSTS, Release, check="jdist-release"),
    KeyAccess(JDIST_CLAIM, "distributor", _HOSTS, Claim, check="jdist-claim"),
    KeyAccess(JDIST_LEASE, "distributor", _HOSTS, Lease, check="jdist-lease"),
    KeyAccess(JDIST_DOUBT, "distributor", _HOSTS, Doubt, check="jdist-doubt"),
    KeyAccess(JDIST_FREED, "distributor", _HOSTS, Freed, check="jdist-freed"),
    KeyAccess(JDIST_STDB, "distributor", _HOSTS, StdbWire, check="jdist-stdb"),
    KeyAccess(JDIST_SUBMIT, "distributor", _OPERATORS, Submission),
    KeyAccess(JDIST_EDIT, "distributor", _OPERATORS, EditWire),
    KeyAccess(JDIST_CONTROL, "distributor", _OPERATORS, OperatorOrder),
    KeyAccess(JDIST_STATUS, "distributor", _ANYONE, None),
    KeyAccess(JDIST_CONTROL_STATE, "distributor", _ANYONE, ControlState),
    KeyAccess("control/**", "distributor", _NOBODY, ControlState),
    KeyAccess(EVENTS_INBOX, "log", frozenset({"host", "distributor", "log", "operator", "world"}), EventBatch,
              check="events"),
    KeyAccess(LOG_ALL, "log", _NOBODY),
    KeyAccess(TELEMETRY_ALL, "any", _NOBODY, check="telemetry"),
    KeyAccess("node/<node>/inbox", "node", frozenset({"distributor", "host"}), Inbox, node_senders="neighbours",
              check="inbox", any_node=False),
    KeyAccess("node/<node>/custody", "node", frozenset({"distributor"}), Custody, check="custody"),
    KeyAccess("node/<node>/control", "node", frozenset({"distributor"}), RobotOrder),
    KeyAccess("node/<node>/owner", "node", _HOSTS, None, node_senders="self", any_node=False),
    KeyAccess("node/<node>/stdb", "node", frozenset({"distributor"}), StdbWire),
    KeyAccess("state/<node>", "node", _ANYONE, Beacon, check="beacon"),
)
"""Every guarded key of a site. A key in no row is refused on a secured site (liveliness tokens
carry no payload: the router's ACL, :func:`node_keys`, guards them)."""


def access_of(key: str) -> tuple[KeyAccess, str] | None:
    """The row for a key relative to the site prefix and the node it names ("" for none), or None."""
    parts = key.split("/")
    for row in ACCESS:
        pat = row.pattern.split("/")
        if pat[-1] == "**":
            if parts[:len(pat) - 1] == pat[:-1]:
                return row, ""
            continue
        if len(pat) != len(parts):
            continue
        node = ""
        for want, got in zip(pat, parts):
            if want == "<node>":
                node = got
            elif want != got:
                break
        else:
            if node == "*" and not row.any_node:
                return None
            return row, node
    return None


def node_keys(node: str) -> list[str]:
    """The exact keys the host of ``node`` declares (its tokens and queryables) and replies on."""
    owned = [row.pattern.replace("<node>", _id(node)) for row in ACCESS if row.owner == "node"]
    return [alive_node(node), alive_robot(node), *owned]


# -- codec ----------------------------------------------------------------------------------------

_decoders: dict[Any, msgspec.json.Decoder] = {}
_encoder = msgspec.json.Encoder()


def encode(message: Any) -> bytes:
    """A message's compact JSON."""
    return _encoder.encode(message)


def decode(payload: bytes, cls: Any, *, what: str, error: type[TeopError] = AgentRejected,
           limit: int = MAX_MESSAGE_BYTES) -> Any:
    """``payload`` decoded as ``cls``, or ``error`` (one line: what, and why)."""
    if len(payload) > limit:
        raise error(f"malformed {what}: {len(payload)} bytes (at most {limit})")
    dec = _decoders.get(cls)
    if dec is None:
        dec = _decoders[cls] = msgspec.json.Decoder(cls)
    try:
        return dec.decode(payload)
    except msgspec.ValidationError as exc:
        raise error(f"malformed {what}: {_one_line(exc)}") from None
    except msgspec.DecodeError as exc:
        raise error(f"malformed {what}: not JSON ({_one_line(exc)})") from None
    except RecursionError:
        raise error(f"malformed {what}: nested too deeply") from None


_UNPRINTABLE = re.compile(r"[\x00-\x1f\x7f]")


def _one_line(exc: Exception, limit: int = 300) -> str:
    """A library's message as one printable line (field names in it come from the sender)."""
    text = _UNPRINTABLE.sub(lambda m: repr(m.group())[1:-1], str(exc))
    return text if len(text) <= limit else text[:limit] + "..."


def decode_reply(payload: bytes, cls: Any, *, what: str) -> Any:
    """A reply to one of our queries: a malformed one is a :class:`TransportError`."""
    return decode(payload, cls, what=what, error=TransportError)


def decode_inbox(payload: bytes) -> AgentWire | SequenceWire:
    """A hand-over to an inbox: a mobile agent or mu_seq (an untagged payload is an agent)."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise AgentRejected(f"malformed agent: {len(payload)} bytes (at most {MAX_MESSAGE_BYTES})")
    try:
        return decode(payload, Inbox, what="agent")
    except AgentRejected as exc:
        if "missing required field `type`" not in str(exc):
            raise
    return decode(payload, AgentWire, what="agent")  # an agent saved before "type" existed


def clip(outcome: dict[str, Any] | None) -> dict[str, Any] | None:
    """An outcome as it may travel: a reason longer than a message takes is cut, never refused
    (a driver's long error text must not keep an agent from going home)."""
    if outcome is None or not any(isinstance(v, str) and len(v) > MAX_TEXT for v in outcome.values()):
        return outcome
    return {k: v[:MAX_TEXT - 3] + "..." if isinstance(v, str) and len(v) > MAX_TEXT else v
            for k, v in outcome.items()}


def state_of(wire: StateWire | None) -> Any:
    """The :class:`~teop_hw.model.RobotState` of a wire state."""
    return FREE if wire is None else RobotState(wire.job, wire.seq, wire.task)


def state_wire(robot_state: Any) -> StateWire | None:
    return None if robot_state.free else StateWire(robot_state.job, robot_state.seq, robot_state.task)


def stdb_of(w: StdbWire, *, error: type[TeopError] = TransportError) -> Any:
    """The :class:`~teop_hw.sequence.StateTransitionDB` of a wire database (each edit checked)."""
    try:
        return StateTransitionDB(w.version, [(v, Edit.from_json(msgspec.structs.asdict(e))) for v, e in w.edits])
    except ValueError as exc:  # MalformedEdit names the field
        raise error(f"malformed state transition database: {exc}") from None


def stdb_wire(db: Any) -> StdbWire:
    return msgspec.convert(db.to_json(), StdbWire)


def sequence_agent_of(w: SequenceWire, *, site: str) -> Any:
    """The :class:`~teop_hw.sequence.SequenceAgent` of a received mu_seq (AgentRejected if off)."""
    if w.site != site:
        raise AgentRejected(f"sequence agent belongs to site {w.site[:40]!r}, not {site!r}")
    return SequenceAgent(w.id, site, stdb_of(w.db, error=AgentRejected), list(w.targets), list(w.updated),
                         dict(w.visits), w.hops, w.hop_seq, w.released_ts, list(w.missed), w.retries, w.grant)


# -- programs: validated once per distinct program ------------------------------------------------

_PROGRAM_CACHE = 256
_programs: OrderedDict[bytes, tuple[Step, ...]] = OrderedDict()


def program_of(raw: msgspec.Raw | bytes, *, task: str) -> tuple[Step, ...]:
    """The validated steps of a program received as JSON; AgentRejected names what is wrong.

    A program is checked the first time its exact bytes arrive; later hops of the same
    agent (and every agent of the same task) find it here."""
    key = bytes(raw)
    steps = _programs.get(key)
    if steps is not None:
        _programs.move_to_end(key)
        return steps
    data = decode(key, _Program, what=f"task {task[:40]!r} program")
    steps_, sub, reason = parse_program(data)
    if steps_ is None:
        raise AgentRejected(f"malformed agent: task {task[:40]!r} program{sub}: {reason}")
    _programs[key] = steps_
    if len(_programs) > _PROGRAM_CACHE:
        _programs.popitem(last=False)
    return steps_


def program_raw(program: tuple[Step, ...]) -> bytes:
    """A program's JSON as it travels."""
    return encode([s.to_json() for s in program])


__all__ = [
    "ACCESS", "ACK", "AgentKey", "KeyAccess", "access_of", "node_keys", "AgentWire", "Beacon", "Claim", "ClaimVerdict", "ControlState", "Custody",
    "Doubt", "EditWire", "EventAck", "EventBatch", "Freed", "Inbox", "Lease", "LeaseGrant",
    "OperatorOrder", "OrderApplied", "ControlReply", "EditReply", "RevokeReply", "Record", "RobotReply", "Status",
    "SubmitReply", "order_of", "Owner", "Release",
    "RobotOrder", "SequenceWire", "StateWire", "Submission",
    "StdbWire", "TaskWire", "clip", "decode", "decode_inbox", "decode_reply", "encode", "program_of",
    "program_raw", "state_of", "state_wire",
]


# -- the task outcome an agent brings home ---------------------------------------------------------

class TaskOutcome(msgspec.Struct):
    """What a robot's task came to (``AgentWire.outcome``), in the key order hosts write it, so a
    typed outcome encodes to the bytes of the dict it stands for. A field a host leaves out stays
    out (UNSET): ``next`` absent (no robot plan) differs from ``next = null`` (the sequence ends)."""

    ok: bool = False
    fenced: bool | msgspec.UnsetType = msgspec.UNSET  # the lease ran out mid-task
    robot: str | None | msgspec.UnsetType = msgspec.UNSET  # the robot that ran it (none: a recall)
    task: str | None | msgspec.UnsetType = msgspec.UNSET  # the task that failed
    reason: str | None | msgspec.UnsetType = msgspec.UNSET
    cancelled: bool | msgspec.UnsetType = msgspec.UNSET  # came home recalled, nothing ran
    next: str | None | msgspec.UnsetType = msgspec.UNSET  # the robot's next task (None: it is free)
    stdb_version: int | msgspec.UnsetType = msgspec.UNSET  # the robot's database version then
    now: list[str] | None | msgspec.UnsetType = msgspec.UNSET  # the robot's plan for the sequence then


def outcome_of(d: dict[str, Any] | None) -> TaskOutcome:
    """An agent's outcome dict, typed; AgentRejected (one line) if a field has the wrong type."""
    try:
        return msgspec.convert(d or {}, TaskOutcome)
    except msgspec.ValidationError as exc:
        raise AgentRejected(f"malformed agent outcome: {_one_line(exc)}") from None


__all__ += ["TaskOutcome", "outcome_of"]
