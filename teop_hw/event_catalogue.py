"""Every kind of event record the site's log takes: its name, who may write it, its fields, its meaning.

One table (:data:`CATALOGUE`, re-exported as ``teop_hw.events.CATALOGUE``) that the event log's
writers' table (``teop_hw.events.WRITERS``), the checker's field schema, the guard's access rules
for event batches and the docs' event-log reference are all read from. A record on the wire and
in the file stays the plain JSON object it always was (``ts``, ``kind``, ``id`` and the fields
below); this table describes it, it does not re-encode it, so the log's bytes are unchanged.

Field types (``?`` in front: the field may be absent or null)::

    id      a non-empty string (a robot, job, task, agent, node or resource id)
    ids     a list of such strings           seqs    a list of lists of them (a job's sequences)
    int     a whole number                   bool    true or false
    number  a number (seconds, millivolts)   text    free text (a reason)
    label   a robot state as text (``S1*`` or ``job/seq/task``)
    object  a JSON object (an edit, a summary, poses)    any   whatever the writer put there

Writers: ``world`` (the simulated world's evidence), ``jdist`` (J_Dist's ledger and job results)
and ``log`` (the event log's own notes) are the reserved sources: a record of a kind only one of
them writes is refused from anyone else. ``host`` is any host, for its own nodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping

WORLD, JDIST, LOG, HOST = "world", "jdist", "log", "host"
"""The writers of records: the reserved sources (a record's id begins with its source) and any host."""

_RESERVED = frozenset({WORLD, JDIST, LOG})

# -- kind names -------------------------------------------------------------------------------------
# jobs and the ledger (J_Dist)
JOB_SUBMITTED = "job_submitted"
JOB_REPLANNED = "job_replanned"
JOB_DONE = "job_done"
JOB_FAILED = "job_failed"
TASK_SKIPPED = "task_skipped"
AGENT_RELEASED = "agent_released"
AGENT_RETURNED = "agent_returned"
AGENT_FENCED = "agent_fenced"
AGENT_RECALLED = "agent_recalled"
AGENT_PARKED = "agent_parked"
RESOURCE_RELEASED = "resource_released"
RESOURCES_HELD = "resources_held"
RESOURCES_CLEARED = "resources_cleared"
ROBOT_LOST = "robot_lost"
ROBOT_RESUMED = "robot_resumed"
ROBOT_RECONNECTED = "robot_reconnected"
NODE_DOWN = "node_down"
OPERATOR_ORDER = "operator_order"
SEQUENCE_EDIT = "sequence_edit"
SEQUENCE_RELEASED = "sequence_released"
SEQUENCE_DONE = "sequence_done"
SEQUENCE_ADOPTED = "sequence_adopted"
AGENT_IN_DOUBT_REPORTED = "agent_in_doubt_reported"
CUSTODY_AUDIT = "custody_audit"
DISTRIBUTOR_STOPPED = "distributor_stopped"
DISTRIBUTOR_PAUSED = "distributor_paused"
DISTRIBUTOR_RESUMED = "distributor_resumed"
# hosts and their robots
AGENT_HOP = "agent_hop"
AGENT_IN_DOUBT = "agent_in_doubt"
AGENT_REJECTED = "agent_rejected"
AGENT_DROPPED = "agent_dropped"
TASK_START = "task_start"
TASK_END = "task_end"
ROBOT_JOINED = "robot_joined"
ROBOT_LEFT = "robot_left"
LINK_LOST = "link_lost"
LINK_RESTORED = "link_restored"
LEASE_RENEWED = "lease_renewed"
LEASE_EXPIRED = "lease_expired"
SEQUENCE_UPDATED = "sequence_updated"
HOST_DRAINING = "host_draining"
HOST_STOPPED = "host_stopped"
HOST_ERROR = "host_error"
# any sink's own reports
MESSAGE_REJECTED = "message_rejected"
MESSAGE_REFUSED = "message_refused"
RECORDS_DROPPED = "records_dropped"
DISK_FULL = "disk_full"
DISK_OK = "disk_ok"
# the simulated world
COLLISION = "collision"
ZONE_SHARED = "zone_shared"
WORLD_POSES = "world_poses"
WORLD_LINK = "world_link"
WORLD_SUMMARY = "world_summary"
ROBOT_CARRIED = "robot_carried"
DEVICE_UNPLUGGED = "device_unplugged"
DEVICE_PLUGGED = "device_plugged"
BATTERY_SET = "battery_set"
# the event log's own notes
LOG_STARTED = "log_started"
LOG_CLOSED = "log_closed"
LOG_REPAIRED = "log_repaired"
SCRIPT_ERROR = "script_error"
SCRIPT_APPLIED = "script_applied"

LIVE = "live_"
"""The prefix of the kinds a console makes from liveliness, beacons, telemetry and status replies:
never in a log (the log writes no such record, the guard refuses a batch with one)."""
LIVE_STATUS = "live_status"  # a status reply of J_Dist
LIVE_NODE = "live_node"  # a host's liveliness token came or went
LIVE_POOL = "live_pool"  # a robot's pool token came or went
LIVE_STATE = "live_state"  # a robot's beacon
LIVE_TELEMETRY = "live_telemetry"  # robot telemetry
LIVE_KINDS = frozenset({LIVE_NODE, LIVE_POOL, LIVE_STATE, LIVE_TELEMETRY, LIVE_STATUS})


@dataclass(frozen=True)
class EventKind:
    """One kind of event record."""

    kind: str
    writers: tuple[str, ...]
    """Who may write it: one reserved source alone, or hosts (and, for a sink's own reports, any)."""
    fields: Mapping[str, str]
    """Field name -> type name (module docstring), beyond ``ts``, ``kind`` and ``id``."""
    doc: str
    checked: tuple[str, ...] = ()
    """The fields ``teop check`` requires (or, typed ``?``, type-checks when present)."""

    @property
    def reserved(self) -> str | None:
        """The one source that alone may write it (None: any host, for its own nodes)."""
        return self.writers[0] if len(self.writers) == 1 and self.writers[0] in _RESERVED else None


_ANY = (HOST, JDIST, WORLD, LOG)
_TASK = {"robot": "id", "job": "id", "task": "id", "agent": "?id", "resources": "ids", "seq": "?int",
         "epoch": "?int", "rerun": "?bool", "robot_time_s": "?number"}
_DISK = {"disk": "text", "path": "text", "what": "text"}


def _k(kind: str, writers: tuple[str, ...], fields: dict[str, str], doc: str, checked: str = "") -> EventKind:
    return EventKind(kind, writers, MappingProxyType(fields), doc, tuple(checked.split()))


_KINDS = (
    _k(JOB_SUBMITTED, (JDIST,), {"job": "id", "tasks": "?ids", "sequences": "?seqs"},
       "a job was accepted: its tasks and their sequences", "job tasks sequences"),
    _k(JOB_REPLANNED, (JDIST,), {"job": "id", "version": "int", "tasks": "?ids", "sequences": "?seqs"},
       "the job's plan after a sequence edit (the plan teop check holds it to)", "job tasks sequences"),
    _k(JOB_DONE, (JDIST,), {"job": "id"}, "every task of the job ran", "job"),
    _k(JOB_FAILED, (JDIST,), {"job": "id", "reason": "text"}, "the job ended without all its tasks", "job"),
    _k(TASK_SKIPPED, (JDIST,), {"job": "id", "task": "id", "reason": "text"},
       "an edit deleted a task, or inserted it behind the robot"),
    _k(AGENT_RELEASED, (JDIST,), {"agent": "id", "job": "?id", "tasks": "ids", "resources": "ids", "serves": "label",
                                  "sets": "label", "epoch": "?int", "reissued": "?bool", "rerun": "?bool"},
       "the ledger released resources to an agent, which set out", "agent job resources epoch"),
    _k(AGENT_RETURNED, (JDIST,), {"agent": "id", "job": "id", "resources": "?ids", "ok": "bool", "hops": "int",
                                  "robot": "?id"},
       "an agent came home; the resources it names are relinquished", "agent resources robot"),
    _k(AGENT_FENCED, (JDIST,), {"agent": "id", "job": "?id", "epoch": "?int", "resources": "?ids", "reason": "text",
                                "reissued": "?bool"},
       "the copy of that epoch may no longer act; its resources count as released here",
       "agent job resources epoch"),
    _k(AGENT_RECALLED, (HOST, JDIST), {"agent": "id", "job": "id", "resources": "ids", "reason": "text",
                                  "requeued": "ids"},
       "wound-wait: an edit put an older agent first; this one's tasks are queued again"),
    _k(AGENT_PARKED, (HOST, JDIST), {"agent": "id", "job": "id", "robot": "id", "reason": "text"},
       "the host of the robot booked for its sequence is down: the agent waits at J_Dist"),
    _k(RESOURCE_RELEASED, (JDIST,), {"agent": "id", "job": "id", "robot": "?id", "resources": "ids"},
       "hand-off spots a robot left mid-task", "agent resources robot"),
    _k(RESOURCES_HELD, (JDIST,), {"robot": "id", "job": "id", "agent": "id", "resources": "ids", "reason": "text",
                                  "cause": "text", "task": "?id", "started": "?bool"},
       "a failed or lost robot's resources stay held until an operator clears it",
       "robot job agent resources"),
    _k(RESOURCES_CLEARED, (JDIST,), {"robot": "id", "resources": "ids", "by": "text", "jobs": "?ids",
                                     "then": "?text"},
       "an operator cleared a held robot: what it held is released here", "robot resources"),
    _k(ROBOT_LOST, (JDIST,), {"robot": "id", "reason": "text", "agent": "?id", "started": "?bool",
                              "data_locks": "?ids"},
       "the robot's lease ran out: its open task ends here, but not its ground", "robot agent data_locks"),
    _k(ROBOT_RESUMED, (HOST, JDIST), {"robot": "id", "job": "id", "agent": "?id", "task": "id", "resources": "ids",
                                 "reason": "text"},
       "a lost robot came back before anyone cleared it and carries on", "robot agent"),
    _k(ROBOT_RECONNECTED, (HOST, JDIST), {"robot": "id", "held": "?text", "reason": "text"},
       "a lost robot's host renewed its lease again"),
    _k(NODE_DOWN, (JDIST,), {"node": "id"}, "a node's host stopped answering"),
    _k(OPERATOR_ORDER, (JDIST,), {"op": "text", "robot": "?id", "applied": "?text", "by": "?text",
                                  "reason": "?text", "resources": "?ids", "then": "?text"},
       "J_Dist carried out an operator order (cancel, drain, pause, clear ...)"),
    _k(SEQUENCE_EDIT, (JDIST,), {"version": "int", "edit": "object", "text": "text"},
       "a sequence edit was accepted: the state transition database's new version"),
    _k(SEQUENCE_RELEASED, (JDIST,), {"agent": "id", "version": "int", "targets": "ids"},
       "a mu_seq copy set out with a database version for these robots"),
    _k(SEQUENCE_DONE, (JDIST,), {"agent": "id", "version": "int", "updated": "ids", "missed": "ids", "hops": "int"},
       "a mu_seq copy came back: the robots it updated and those it missed"),
    _k(SEQUENCE_ADOPTED, (HOST, JDIST), {"version": "int", "robot": "id", "previous": "int", "reason": "text"},
       "J_Dist took a newer database version a robot reported"),
    _k(AGENT_IN_DOUBT_REPORTED, (HOST, JDIST), {"agent": "id", "node": "id", "reporter": "id"},
       "a host reported a hand-over whose receiver died in doubt"),
    _k(CUSTODY_AUDIT, (HOST, JDIST), {"missing": "any"},
       "the recovery audit found agents no node holds"),
    _k(DISTRIBUTOR_STOPPED, (HOST, JDIST), {"running": "int", "kept": "bool", "reason": "text"},
       "J_Dist stopped: jobs still running and whether its state was kept"),
    _k(DISTRIBUTOR_PAUSED, (HOST, JDIST), {}, "an operator paused J_Dist: it releases no new agent"),
    _k(DISTRIBUTOR_RESUMED, (HOST, JDIST), {}, "an operator resumed J_Dist"),
    _k(AGENT_HOP, (HOST, JDIST), {"agent": "id", "src": "id", "dst": "id"},
       "an agent went from one node to the next (jdist is the distributor)"),
    _k(AGENT_IN_DOUBT, (HOST, JDIST), {"agent": "id", "job": "id", "src": "id", "dst": "id", "epoch": "int",
                                       "reason": "text"},
       "a hand-over's outcome is unknown: the receiver may hold the agent"),
    _k(AGENT_REJECTED, (HOST, JDIST), {"agent": "?id", "node": "id", "reason": "text"},
       "a forged or malformed agent was refused"),
    _k(AGENT_DROPPED, (HOST,), {"agent": "id", "job": "id", "node": "id", "epoch": "int", "reason": "text"},
       "a host dropped an agent it may no longer run"),
    _k(TASK_START, (HOST,), dict(_TASK), "a robot started a task (rerun: true on a re-run)",
       "robot job task resources agent seq epoch rerun"),
    _k(TASK_END, (HOST,), {**_TASK, "resources": "?ids", "ok": "bool", "seconds": "?number", "reason": "?text",
                           "fenced": "?bool", "ts": "?number"},
       "a robot ended a task: ok, with its seconds or a reason", "robot job task ok agent seq epoch resources"),
    _k(ROBOT_JOINED, (HOST,), {"robot": "id", "reason": "text"}, "a robot entered the pool"),
    _k(ROBOT_LEFT, (HOST,), {"robot": "id", "reason": "text"}, "a robot left the pool"),
    _k(LINK_LOST, (HOST,), {"robot": "id", "reason": "text", "job": "?id", "task": "?id"},
       "the host's link to its robot dropped (the driver reconnects by itself)", "robot job task"),
    _k(LINK_RESTORED, (HOST,), {"robot": "id", "down_s": "number", "job": "?id", "task": "?id"},
       "the host's link to its robot came back", "robot job task"),
    _k(LEASE_RENEWED, (HOST,), {"robot": "id"}, "a robot's lease was renewed after a gap"),
    _k(LEASE_EXPIRED, (HOST,), {"robot": "id", "ts": "number", "agent": "?id"},
       "a robot's lease ran out on its host: it stops"),
    _k(SEQUENCE_UPDATED, (HOST,), {"robot": "id", "version": "int", "agent": "?id", "since_release_ms": "?number"},
       "a robot took a new state transition database version"),
    _k(HOST_DRAINING, (HOST,), {"node": "id", "agents": "int", "booked": "int"},
       "a host is stopping: it waits for the agents it runs"),
    _k(HOST_STOPPED, (HOST,), {"node": "id", "agents_left": "int", "booked": "int"}, "a host stopped"),
    _k(HOST_ERROR, (HOST, JDIST), {"node": "id", "reason": "text"}, "a host hit an error it could not handle"),
    _k(MESSAGE_REJECTED, _ANY, {"node": "id", "key": "text", "reason": "text", "signer": "text",
                                "suppressed": "?int"},
       "a secured site's guard refused a message (unsigned, forged, replayed, not allowed, out of bounds)"),
    _k(MESSAGE_REFUSED, _ANY, {"signer": "text", "key": "text", "reason": "text", "suppressed": "?int"},
       "a message its receiver's own book or bounds refused"),
    _k(RECORDS_DROPPED, _ANY, {"source": "id", "count": "int"},
       "a sink's buffer overflowed while no log answered: the oldest records went"),
    _k(DISK_FULL, (HOST, JDIST, LOG), {**_DISK, "reason": "text", "at": "number"},
       "a file the site keeps could not be written"),
    _k(DISK_OK, (HOST, JDIST, LOG), {**_DISK, "after_s": "number"}, "that disk takes writes again"),
    _k(COLLISION, (WORLD,), {"robots": "ids", "zone": "?id", "sim_time_s": "?number"},
       "the simulation saw two robots collide", "robots"),
    _k(ZONE_SHARED, (WORLD,), {"robots": "ids", "zone": "id", "sim_time_s": "?number"},
       "the simulation saw two robots in one zone", "robots zone"),
    _k(WORLD_POSES, (WORLD,), {"sim_time_s": "number", "robots": "object"}, "the simulated robots' poses"),
    _k(WORLD_LINK, (WORLD,), {"robot": "id", "state": "text", "zones": "ids"},
       "a robot's device attached to or detached from the world"),
    _k(WORLD_SUMMARY, (WORLD,), {"sim_time_s": "number", "items_packed": "int", "breaches": "any",
                                 "robots": "object"},
       "the world's state at its end"),
    _k(ROBOT_CARRIED, (WORLD,), {"robot": "id", "slot": "int", "by": "text", "from_zones": "ids",
                                 "sim_time_s": "number"},
       "a fault drill carried a robot elsewhere"),
    _k(DEVICE_UNPLUGGED, (WORLD,), {"robot": "id", "seconds": "number"}, "a fault drill unplugged a robot's device"),
    _k(DEVICE_PLUGGED, (WORLD,), {"robot": "id"}, "a fault drill plugged a robot's device back in"),
    _k(BATTERY_SET, (WORLD,), {"robot": "id", "battery_mv": "number"}, "a fault drill set a robot's battery"),
    _k(LOG_STARTED, (LOG,), {"site": "text", "version": "text", "pid": "int", "path": "?text"},
       "the event log opened its file"),
    _k(LOG_CLOSED, (LOG,), {"records": "int", "duplicates": "int"}, "the event log closed its file"),
    _k(LOG_REPAIRED, (LOG,), {"path": "text", "cut_bytes": "int", "text": "text"},
       "a last line torn by a crash was cut off at start-up"),
    _k(SCRIPT_ERROR, (LOG,), {"reason": "text", "action": "text"}, "a site script's step could not be carried out"),
    _k(SCRIPT_APPLIED, (LOG,), {"action": "text", "applied": "?text"}, "a site script's step was carried out"),
)

CATALOGUE: Mapping[str, EventKind] = MappingProxyType({e.kind: e for e in _KINDS})
"""Every kind of record the log takes, by name."""

WRITERS: Mapping[str, str] = MappingProxyType({e.kind: r for e in _KINDS if (r := e.reserved) is not None})
"""Reserved record kinds and the one source that writes them (a record's id begins with its source)."""


def writer_of(kind: str) -> str | None:
    """The source that alone may write ``kind`` records (None: any host, for its own nodes)."""
    return WRITERS.get(kind)


def also_written_by(source: str) -> frozenset[str]:
    """The kinds ``source`` may write besides those reserved to it: a sink's own reports."""
    return frozenset(e.kind for e in _KINDS if source in e.writers and e.reserved is None)


__all__ = ["CATALOGUE", "EventKind", "HOST", "JDIST", "LIVE", "LOG", "WORLD", "WRITERS", "also_written_by",
           "writer_of"]
