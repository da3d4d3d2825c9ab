"""The independent invariant checker behind ``teop check EVENTS.jsonl``.

It trusts nothing but the log (a record with a missing or mistyped field is a problem line,
never evidence) and proves, from ``task_start``/``task_end`` intervals, the jobs' plans in
``job_submitted``/``job_replanned`` and the distributor's ledger records:

1. mutual exclusion: per resource, intervals of different robots never overlap;
2. one task at a time per robot;
3. order: within a sequence of a job, task i+1 starts after task i ended, on the same robot
   (another robot only after the first was lost or its agent fenced);
4. exactly once: every task of every done job ran once; a re-run is marked ``rerun: true``
   and starts only after a failed or interrupted attempt ended; with on-the-fly edits the
   job's last plan (``job_replanned``) is the one that must have run;
5. nothing lost: every submitted job ends in ``job_done`` or ``job_failed`` with a reason,
   every task that started ended (or was interrupted by a lost robot), every released
   agent came back (or was fenced);
6. physical safety: the simulation recorded no ``collision`` and no ``zone_shared``;
7. job binding: a robot booked for a sequence (from its first ``task_start`` of it) runs
   that sequence's tasks back to back and takes no other task until the sequence ends
   (its last task ended, a task failed, the job ended, or the robot was lost);
8. ledger custody: a resource is released to a second agent only after its holder returned
   (``agent_returned``), released it mid-task (``resource_released``) or was fenced
   (``agent_fenced``); and a task uses only resources the ledger had released to its agent.
   Resources held after a failed task (``resources_held``) stay with that agent, whatever
   its return says, until ``resources_cleared`` for its robot: no other agent is released
   them or starts a task on them meanwhile, and that robot starts no task.
   A ``resource_released`` or ``agent_returned`` counts only from the robot that ran that
   agent's task (its ``robot`` field; a return naming none only while no task of it runs):
   any other is flagged and frees nothing.
9. ground held: a robot lost during a task (``robot_lost`` while its ``task_start`` is open,
   less the hand-off spots it released and the data locks the record names) or with its
   next agent booked (``resources_held`` with ``cause: "lost"``) may still stand in those
   zones: no other robot starts a task on them until ``resources_cleared`` for that robot,
   or it ended the task itself (its ``task_end`` after the loss, or its agent's ``agent_returned``).

Open intervals: a ``task_start`` without a ``task_end`` counts as running to the end of the
log for (1) and (2), unless a ``robot_lost`` of its robot or an ``agent_fenced`` of its agent
closes it earlier (a ``task_end`` arriving later still overrides that). A
``resource_released`` record ends that resource's interval early. Records repeated with the
same ``id`` (a retried hand-over) count once. A record of a reserved kind (``teop_hw.events.WRITERS``:
the world's ``collision``/``zone_shared``, J_Dist's ledger and job results) whose id says a host
wrote it is a problem line, never evidence.

Timestamps of different PCs are compared directly, so clocks must agree (NTP);
``tolerance_s`` forgives that much skew.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

from .errors import ConfigError
from .event_catalogue import CATALOGUE, JDIST, LOG, WORLD, writer_of
from .events import parse_id, read_log_lines

NAMES = {0: "log", 1: "mutual exclusion", 2: "one task per robot", 3: "order", 4: "exactly once",
         5: "nothing lost", 6: "physical safety", 7: "job binding", 8: "ledger custody",
         9: "ground held"}
INVARIANTS = 9

# Field types a record of each kind must have ("?" marks an optional field): the catalogue's.
_SCHEMA: dict[str, dict[str, str]] = {k: {f: e.fields[f] for f in e.checked} for k, e in CATALOGUE.items() if e.checked}


def _type_ok(value: Any, kind: str) -> bool:
    if kind == "id":
        return isinstance(value, str) and bool(value)
    if kind == "ids":
        return isinstance(value, list) and all(isinstance(v, str) and v for v in value)
    if kind == "seqs":
        return isinstance(value, list) and all(_type_ok(s, "ids") for s in value)
    if kind == "int":
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == "bool":
        return isinstance(value, bool)
    raise AssertionError(kind)


_WHAT = {"id": "a non-empty string", "ids": "a list of strings", "seqs": "a list of lists of strings",
         "int": "a whole number", "bool": "true or false"}


def _schema_problem(rec: dict[str, Any]) -> str | None:
    spec = _SCHEMA.get(rec["kind"])
    if spec is None:
        return None
    for name, kind in spec.items():
        optional = kind.startswith("?")
        kind = kind.lstrip("?")
        value = rec.get(name)
        if value is None and optional:
            continue
        if name not in rec:
            return f"lacks the field {name!r}"
        if not _type_ok(value, kind):
            return f"field {name!r} must be {_WHAT[kind]}, got {_short(value)}"
    if rec["kind"] in ("job_submitted", "job_replanned") and rec.get("sequences") is None \
            and rec.get("tasks") is None:
        return "lacks 'sequences' (or 'tasks')"
    return None


def _host_sources(recs: list[dict[str, Any]]) -> set[str]:
    """The sources of this log that are hosts: its robots and the nodes agents hopped through."""
    nodes = {str(r.get("robot")) for r in recs if r["kind"] == "task_start"}
    nodes |= {str(r.get(f)) for r in recs if r["kind"] == "agent_hop" for f in ("src", "dst")}
    return (nodes | {"hosts"}) - {WORLD, JDIST, LOG}  # "hosts": an unsigned process's shared sink


def _misfiled(rec: dict[str, Any], hosts: set[str]) -> str | None:
    """A reserved kind (``teop_hw.events.WRITERS``: the world's evidence, J_Dist's ledger) whose
    id says a host wrote it: not evidence, whatever it claims."""
    writer, parsed = writer_of(rec["kind"]), parse_id(rec.get("id"))
    source = parsed[0].split("/", 1)[0] if parsed else None
    if writer is None or source not in hosts:
        return None
    return f"written by host {source!r} (only {writer!r} writes them): not counted"


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass
class Interval:
    robot: str
    job: str
    task: str
    agent: str
    resources: tuple[str, ...]
    start: float
    end: float | None = None
    ok: bool | None = None
    rerun: bool = False
    line: int = 0
    seq: int = 0
    epoch: int | None = None
    never_ended: bool = False  # no task_end: open to the end of the log
    interrupted: bool = False  # closed by robot_lost / agent_fenced

    @property
    def stop(self) -> float:
        return self.start if self.end is None else self.end


@dataclass
class Report:
    violations: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    jobs: int = 0
    tasks_run: int = 0
    robots: int = 0
    events: int = 0
    duplicates: int = 0

    @property
    def ok(self) -> bool:
        return not self.violations

    def add(self, invariant: int, text: str) -> None:
        self.violations.append(f"invariant {invariant} ({NAMES[invariant]}): {text}")


def check_file(path: str | Path, *, tolerance_s: float = 0.0) -> Report:
    """Check a log file. Raises ConfigError for a log that proves nothing (exit 2):
    missing, unreadable, binary, truncated, empty, or without a ``job_submitted``."""
    where = str(path)
    records, problems = read_log_lines(path)
    if not records:
        raise ConfigError(where, "", "empty: no event records, the log proves nothing"
                          if not problems else f"no event records ({len(problems)} bad lines): "
                                               "the log proves nothing")
    if not any(r["kind"] == "job_submitted" for r in records):
        raise ConfigError(where, "", "no job_submitted record: the log proves nothing")
    restarts = {r["_line"] for r in records if r["kind"] == "log_started"}
    report = check_records(records, tolerance_s=tolerance_s)
    for n, text in problems:
        if n + 1 in restarts and text.startswith("not JSON"):
            # The writer crashed mid-line and a new one appended: that record was never
            # acknowledged, so its sink sent it again.
            report.notes.append(f"line {n}: a record cut off by a crash of the log's writer")
        else:
            report.add(0, f"line {n}: {text}")
    return report


def check_records(records: Iterable[dict[str, Any]], *, tolerance_s: float = 0.0) -> Report:
    return _Checker(tolerance_s).run(records)


class _Checker:
    def __init__(self, tolerance_s: float) -> None:
        self.tol = tolerance_s
        self.report = Report()
        self.plans: dict[str, list[list[str]]] = {}
        self.ever: dict[str, set[str]] = {}  # every task any plan of the job had
        self.intervals: list[Interval] = []
        self.open: dict[tuple[str, str, int, str], Interval] = {}
        self.ends: dict[str, dict[str, Any]] = {}
        self.cut: dict[tuple[str, str], float] = {}  # (agent, resource) -> released mid-task
        self.agents_out: dict[str, int] = {}
        self.holder: dict[str, tuple[str, int | None, int]] = {}  # resource -> agent, epoch, line
        self.custody: dict[tuple[str, str], list[list[Any]]] = defaultdict(list)  # [start, end, epoch]
        self.ledger_seen = False
        self.bound: dict[str, tuple[str, int, int]] = {}  # robot -> job, seq, line booked
        self.done_tasks: dict[tuple[str, int], set[str]] = defaultdict(set)
        self.dropouts: dict[str, list[float]] = defaultdict(list)  # robot -> lost/fenced at
        self.last_robot_of_agent: dict[str, str] = {}
        self.kept: dict[str, tuple[str, str, int]] = {}  # resource -> robot, agent, line (held after a failure)
        self.out_of_service: dict[str, int] = {}  # robot -> line of its resources_held, till cleared
        self.held_cause: dict[int, str] = {}  # line of a resources_held -> its cause
        self.held_by: dict[str, str] = {}  # agent -> robot a resources_held names for it
        self.ground: dict[str, tuple[str, int, str]] = {}  # resource -> lost robot that may stand in it, line, agent

    # -- the sweep ---------------------------------------------------------------------------------
    def run(self, records: Iterable[dict[str, Any]]) -> Report:
        report = self.report
        recs = self._dedupe(records)
        recs.sort(key=lambda r: r["ts"])  # stable: equal stamps keep their arrival order
        report.events = len(recs)
        self.last_ts = max((float(r["ts"]) for r in recs), default=0.0)
        hosts = _host_sources(recs)
        for rec in recs:
            problem = _schema_problem(rec) or _misfiled(rec, hosts)
            if problem:
                report.add(0, f"line {rec.get('_line', 0)}: {rec['kind']} record {problem}")
                continue
            handler = getattr(self, "_on_" + rec["kind"], None)
            if handler is not None:
                handler(rec, float(rec["ts"]), int(rec.get("_line", 0)))
        self._finish()
        return report

    def _dedupe(self, records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        seen: dict[str, dict[str, Any]] = {}
        for rec in records:
            ts = rec.get("ts")
            if not isinstance(ts, (int, float)) or isinstance(ts, bool) or not math.isfinite(ts) \
                    or not isinstance(rec.get("kind"), str):
                self.report.add(0, f"line {rec.get('_line', 0)}: not an event record")
                continue
            rid = rec.get("id")
            if isinstance(rid, str):
                first = seen.get(rid)
                if first is not None:
                    if _content(first) == _content(rec):
                        self.report.duplicates += 1
                    else:
                        self.report.add(0, f"line {rec.get('_line', 0)}: id {rid} repeats line "
                                           f"{first.get('_line', 0)} with other content")
                    continue
                seen[rid] = rec
            out.append(rec)
        return out

    def _seq_of(self, rec: dict[str, Any]) -> int:
        seq = rec.get("seq")
        if isinstance(seq, int):
            return seq
        for i, s in enumerate(self.plans.get(rec["job"], [])):
            if rec["task"] in s:
                return i
        return 0

    def _on_job_submitted(self, rec: dict[str, Any], ts: float, line: int) -> None:
        job = rec["job"]
        if rec["kind"] == "job_replanned" and job not in self.plans:
            self.report.add(0, f"line {line}: job {job} replanned before it was submitted")
        seqs: list[list[str]] = rec["sequences"] if rec.get("sequences") is not None else [rec["tasks"]]
        self.plans[job] = [list(s) for s in seqs]
        self.ever.setdefault(job, set()).update(t for s in self.plans[job] for t in s)
        for robot, (bjob, bseq, _) in list(self.bound.items()):
            if bjob == job:
                self._maybe_unbind(robot, job, bseq, None)

    _on_job_replanned = _on_job_submitted

    def _on_task_start(self, rec: dict[str, Any], ts: float, line: int) -> None:
        robot, job, task = rec["robot"], rec["job"], rec["task"]
        seq = self._seq_of(rec)
        key = (robot, job, seq, task)
        old = self.open.get(key)
        if old is not None:
            self.report.add(2, f"line {line}: {robot} starts {task} of {job} again before it ended "
                               f"(started at line {old.line})")
            old.end, old.never_ended = ts, True
        iv = Interval(robot, job, task, rec.get("agent") or "", tuple(rec["resources"]), ts,
                      rerun=bool(rec.get("rerun", False)), line=line, seq=seq, epoch=rec.get("epoch"))
        self.open[key] = iv
        self.intervals.append(iv)
        if iv.agent:
            self.last_robot_of_agent[iv.agent] = robot
        booked = self.bound.get(robot)
        if booked is not None and booked[:2] != (job, seq):
            bjob, bseq, bline = booked
            self.report.add(7, f"line {line}: {robot} starts {task} of {job} while booked for "
                               f"sequence {bseq} of {bjob} (since line {bline}), which has not ended")
        if booked is None or booked[:2] != (job, seq):
            self.bound[robot] = (job, seq, line)
        if robot in self.out_of_service:
            self.report.add(8, f"line {line}: {robot} starts {task} of {job} while out of service "
                               f"after its task failed (line {self.out_of_service[robot]}), before it was cleared")
        for r in iv.resources:
            ground = self.ground.get(r)
            if ground is not None and ground[0] != robot:
                self.report.add(9, f"line {line}: {robot} starts {task} of {job} in {r}, where {ground[0]}, "
                                   f"lost at line {ground[1]}, may still stand (not cleared, its task not ended)")
            kept = self.kept.get(r)
            if kept is not None and kept[1] != iv.agent:
                self.report.add(8, f"line {line}: {robot} starts {task} of {job} using {r}, which "
                                   f"{kept[0]} holds since its task failed (line {kept[2]}) and "
                                   "nobody cleared")

    def _on_task_end(self, rec: dict[str, Any], ts: float, line: int) -> None:
        robot, job, task = rec["robot"], rec["job"], rec["task"]
        seq = self._seq_of(rec)
        iv = self.open.pop((robot, job, seq, task), None)
        if iv is None:
            iv = next((i for i in reversed(self.intervals) if i.interrupted and i.robot == robot
                       and i.job == job and i.task == task and i.seq == seq), None)
            if iv is None:
                self.report.add(0, f"line {line}: task_end of {task} ({job}) on {robot} "
                                   "without a task_start")
                return
        iv.end, iv.ok = ts, rec["ok"]  # a late task_end says when the robot really stopped
        self._leave_ground(robot, iv.resources)
        if rec["ok"]:
            self.done_tasks[(job, seq)].add(task)
            self._maybe_unbind(robot, job, seq, task)
        elif self.bound.get(robot, ("", -1))[:2] == (job, seq):
            del self.bound[robot]  # a failed task frees the robot (job fails or is re-run)

    def _maybe_unbind(self, robot: str, job: str, seq: int, task: str | None) -> None:
        if self.bound.get(robot, ("", -1))[:2] != (job, seq):
            return
        plan = self.plans.get(job)
        if plan is None:
            return  # plan not known yet (skewed clocks): job_submitted decides when it comes
        tasks = plan[seq] if 0 <= seq < len(plan) else []
        if not tasks or (task is not None and task == tasks[-1]) or \
                set(tasks) <= self.done_tasks[(job, seq)]:
            del self.bound[robot]

    def _on_agent_released(self, rec: dict[str, Any], ts: float, line: int) -> None:
        agent, epoch = rec["agent"], rec.get("epoch")
        self.ledger_seen = True
        for r in rec["resources"]:
            kept = self.kept.get(r)
            if kept is not None and kept[1] != agent:
                self.report.add(8, f"line {line}: {r} released to {agent} while {kept[0]} holds it "
                                   f"since its task failed (line {kept[2]}) and nobody cleared it")
                self.holder.pop(r, None)  # one line for it, not a second one below
            held = self.holder.get(r)
            if held is not None:
                hagent, hepoch, hline = held
                if hagent != agent:
                    self.report.add(8, f"line {line}: {r} released to {agent} while {hagent} "
                                       f"(released at line {hline}) still held it: not returned, "
                                       "released or fenced")
                elif hepoch != epoch:
                    self.report.add(8, f"line {line}: {agent} released again with epoch {epoch} "
                                       f"while its epoch {hepoch} copy (line {hline}) held {r} "
                                       "and was never fenced")
            self.holder[r] = (agent, epoch, line)
            self._close_custody(agent, r, ts)
            self.custody[(agent, r)].append([ts, None, epoch])
        self.agents_out[agent] = line

    def _free(self, agent: str, resources: Iterable[str] | None, ts: float, *, kept_too: bool = False) -> None:
        wanted = set(resources) if resources is not None else None
        for r, (hagent, _, _) in list(self.holder.items()):
            if not kept_too and self.kept.get(r, ("", ""))[1] == agent:
                continue  # held after a failed task: only resources_cleared gives it back
            if hagent == agent and (wanted is None or r in wanted):
                del self.holder[r]
                self._close_custody(agent, r, ts)

    def _close_custody(self, agent: str, r: str, ts: float) -> None:
        spans = self.custody.get((agent, r))
        if spans and spans[-1][1] is None:
            spans[-1][1] = ts

    def _not_its_runner(self, rec: dict[str, Any], line: int) -> bool:
        """A release or return that a robot other than the one running the agent's task could
        have produced (a stolen key's forgery, issue 19): flagged, and it frees nothing."""
        agent, robot = rec["agent"], rec.get("robot")
        # the robot of its last task_start, or (its task_start lost with a cut link) the robot
        # J_Dist's resources_held says stands in its zones
        ran_on = self.last_robot_of_agent.get(agent) or self.held_by.get(agent)
        running = next((iv for iv in self.open.values() if iv.agent == agent), None)
        what = rec["kind"]
        if what == "resource_released" and robot is None:
            self.report.add(8, f"line {line}: resource_released for {agent} names no robot")
            return True
        if robot is not None and (ran_on is None or robot != ran_on):
            self.report.add(8, f"line {line}: {what} for {agent} names {robot}, but "
                               + (f"its task ran on {ran_on}" if ran_on else "no task of it started"))
            return True
        if robot is None and running is not None:
            self.report.add(8, f"line {line}: {what} for {agent} names no robot while its task runs "
                               f"on {running.robot} (started at line {running.line})")
            return True
        return False

    def _on_agent_returned(self, rec: dict[str, Any], ts: float, line: int) -> None:
        if self._not_its_runner(rec, line):
            return
        for r, ground in list(self.ground.items()):
            if ground[2] == rec["agent"]:  # it came home: its robot ended the task itself
                del self.ground[r]
        self._free(rec["agent"], None, ts)  # a returned agent relinquishes everything it held
        self.agents_out.pop(rec["agent"], None)

    def _leave_ground(self, robot: str, resources: Iterable[str] | None) -> None:
        for r in list(self.ground) if resources is None else resources:
            if self.ground.get(r, ("",))[0] == robot:
                del self.ground[r]

    def _on_resource_released(self, rec: dict[str, Any], ts: float, line: int) -> None:
        agent = rec["agent"]
        if self._not_its_runner(rec, line):
            return
        for r in rec["resources"]:  # its robot has left that spot (before it was lost, or says so after)
            if self.ground.get(r, ("", 0, ""))[2] == agent:
                del self.ground[r]
        for r in rec["resources"]:
            self.cut.setdefault((agent, r), ts)
            kept = self.kept.get(r)
            if kept is not None and kept[1] == agent and self.held_cause.get(kept[2]) == "lost":
                del self.kept[r]  # the lost robot says it has left that spot: its agent lets it go
        self._free(agent, rec["resources"], ts)

    def _on_agent_fenced(self, rec: dict[str, Any], ts: float, line: int) -> None:
        agent, epoch = rec["agent"], rec.get("epoch")
        self._free(agent, None, ts)
        self.agents_out.pop(agent, None)
        robots = set()
        for key, iv in list(self.open.items()):
            if iv.agent == agent and (epoch is None or iv.epoch is None or iv.epoch <= epoch):
                self._interrupt(key, iv, ts)
                robots.add(iv.robot)
        robots.add(self.last_robot_of_agent.get(agent, ""))
        for robot in robots - {""}:
            self.dropouts[robot].append(ts)
            if rec.get("job") and self.bound.get(robot, ("",))[0] == rec["job"]:
                del self.bound[robot]

    def _on_resources_held(self, rec: dict[str, Any], ts: float, line: int) -> None:
        robot, agent = rec["robot"], rec["agent"]
        self.held_by.setdefault(agent, robot)
        self.out_of_service.setdefault(robot, line)
        self.held_cause[line] = str(rec.get("cause") or "failed")
        if rec.get("cause") == "lost":
            for r in rec["resources"]:
                self.ground[r] = (robot, line, agent)
        for r in rec["resources"]:
            held = self.holder.get(r)
            if self.ledger_seen and (held is None or held[0] != agent):
                self.report.add(8, f"line {line}: {robot} keeps {r} for {agent} after its task failed, "
                                   "but the ledger had not released it to that agent")
                continue
            self.kept[r] = (robot, agent, line)

    def _on_robot_resumed(self, rec: dict[str, Any], ts: float, line: int) -> None:
        """Back before anyone cleared it: in service again; what it holds stays its agent's
        (returned as usual) and its ground is its own until its task ends."""
        robot = rec["robot"]
        if self.out_of_service.pop(robot, None) is None:
            self.report.add(8, f"line {line}: {robot} resumed, but nothing held it out of service")
        for r, kept in list(self.kept.items()):
            if kept[0] == robot:
                del self.kept[r]

    def _on_resources_cleared(self, rec: dict[str, Any], ts: float, line: int) -> None:
        robot = rec["robot"]
        self._leave_ground(robot, None)
        if self.out_of_service.pop(robot, None) is None:
            self.report.add(8, f"line {line}: {robot} cleared, but no failed task held it out of service")
        for r in rec["resources"]:
            kept = self.kept.get(r)
            if kept is None or kept[0] != robot:
                self.report.add(8, f"line {line}: {r} cleared for {robot}, which did not hold it "
                                   "after a failed task")
                continue
            del self.kept[r]
            self._free(kept[1], [r], ts, kept_too=True)

    def _on_robot_lost(self, rec: dict[str, Any], ts: float, line: int) -> None:
        robot = rec["robot"]
        data = set(rec.get("data_locks") or ())
        for key, iv in list(self.open.items()):
            if iv.robot == robot:
                self._interrupt(key, iv, ts)
                for r in iv.resources:
                    if r not in data and (iv.agent, r) not in self.cut:
                        self.ground[r] = (robot, line, iv.agent)
        self.dropouts[robot].append(ts)
        self.bound.pop(robot, None)

    def _interrupt(self, key: tuple[str, str, int, str], iv: Interval, ts: float) -> None:
        del self.open[key]
        iv.end, iv.interrupted = ts, True

    def _on_collision(self, rec: dict[str, Any], ts: float, line: int) -> None:
        self.report.add(6, f"line {line}: robots {', '.join(rec['robots'])} collided "
                           f"at {rec.get('sim_time_s')} s (simulated)")

    def _on_zone_shared(self, rec: dict[str, Any], ts: float, line: int) -> None:
        self.report.add(6, f"line {line}: robots {', '.join(rec['robots'])} were in "
                           f"{rec['zone']} together at {rec.get('sim_time_s')} s (simulated)")

    def _on_job_done(self, rec: dict[str, Any], ts: float, line: int) -> None:
        job = rec["job"]
        if job in self.ends:
            self.report.add(5, f"line {line}: job {job} ends twice")
        self.ends[job] = rec
        if rec["kind"] == "job_failed" and not str(rec.get("reason") or "").strip():
            self.report.add(5, f"line {line}: job {job} failed without a reason")
        for robot, booked in list(self.bound.items()):
            if booked[0] == job:
                del self.bound[robot]

    _on_job_failed = _on_job_done

    # -- after the sweep -------------------------------------------------------------------------------
    def _finish(self) -> None:
        report, tol = self.report, self.tol
        for iv in self.open.values():
            iv.end, iv.never_ended = max(self.last_ts, iv.start), True
            report.add(5, f"line {iv.line}: {iv.robot} started {iv.task} of {iv.job} and never "
                          "ended it (counted as running to the end of the log)")
        for agent, line in self.agents_out.items():
            report.add(5, f"line {line}: agent {agent} was released and never came back to relinquish")
        for r, (robot, line, _agent) in sorted(self.ground.items()):
            if r not in self.kept:
                report.notes.append(f"line {line}: {robot} was lost and may still stand in {r}; an operator "
                                    f"clears it with `teop fleet clear {robot}`")
        for r, (robot, agent, line) in sorted(self.kept.items()):
            report.notes.append(f"line {line}: {r} is still held for {robot} after its task failed "
                                f"({agent}); an operator clears it with `teop fleet clear {robot}`")
        ivs = self.intervals
        report.jobs = len(self.plans)
        report.tasks_run = sum(1 for iv in ivs if iv.ok is not None)
        report.robots = len({iv.robot for iv in ivs})

        _exclusion(report, ivs, self.cut, tol)
        runs = _exactly_once(report, ivs, self.plans, self.ever, tol)
        _order(report, self.plans, self.ends, runs, self.dropouts, tol)
        if self.ledger_seen:
            _ledger(report, ivs, self.custody, self.last_ts, tol)
        _nothing_lost(report, self.plans, self.ends)


def _exclusion(report: Report, ivs: list[Interval], cuts: Mapping[tuple[str, str], float], tol: float) -> None:
    """Invariants 1 (mutual exclusion per resource, up to a mid-task release) and 2 (one task at a time
    per robot)."""
    by_resource: dict[str, list[Interval]] = defaultdict(list)
    by_robot: dict[str, list[Interval]] = defaultdict(list)
    for iv in ivs:
        for r in iv.resources:
            cut = cuts.get((iv.agent, r))
            if cut is not None and iv.start <= cut < iv.stop:
                by_resource[r].append(Interval(iv.robot, iv.job, iv.task, iv.agent, iv.resources,
                                               iv.start, cut, iv.ok, iv.rerun, iv.line, iv.seq))
            else:
                by_resource[r].append(iv)
        by_robot[iv.robot].append(iv)
    for resource, rivs in by_resource.items():
        for a, b in _overlaps(rivs, tol):
            if a.robot != b.robot:
                report.add(1, f"{resource} held by {a.robot} ({a.task} of {a.job}, "
                              f"{_span(a)}) and {b.robot} ({b.task} of {b.job}, {_span(b)}) at once")
    for robot, rivs in by_robot.items():
        for a, b in _overlaps(rivs, tol):
            report.add(2, f"{robot} runs {a.task} of {a.job} (line {a.line}) and {b.task} of "
                          f"{b.job} (line {b.line}) at once")


def _exactly_once(report: Report, ivs: list[Interval], plans: Mapping[str, list[list[str]]],
                  ever: Mapping[str, set[str]], tol: float) -> dict[tuple[str, int, str], list[Interval]]:
    """Invariant 4: each task ran once (a re-run only after a failed or interrupted attempt); the runs by task."""
    runs: dict[tuple[str, int, str], list[Interval]] = defaultdict(list)
    for iv in ivs:
        runs[(iv.job, iv.seq, iv.task)].append(iv)
    for (job, _seq, task), tries in runs.items():
        tries.sort(key=lambda iv: iv.start)
        if job not in plans:
            report.add(4, f"task {task} ran for job {job}, which was never submitted")
        elif task not in ever.get(job, set()):
            report.add(4, f"task {task} ran for job {job}, which has no such task")
        oks = [iv for iv in tries if iv.ok]
        if len(oks) > 1:
            report.add(4, f"task {task} of {job} ran {len(oks)} times")
        for prev, iv in zip(tries, tries[1:]):
            if not iv.rerun:
                report.add(4, f"task {task} of {job} started again at line {iv.line} "
                              "without being logged as a re-run")
            elif prev.ok:
                report.add(4, f"task {task} of {job} re-run at line {iv.line} after it succeeded")
            elif prev.never_ended or iv.start + tol < prev.stop:
                report.add(4, f"task {task} of {job} re-run at line {iv.line} while the attempt "
                              f"of line {prev.line} had not ended")
    return runs


def _order(report: Report, plans: Mapping[str, list[list[str]]], ends: Mapping[str, dict[str, Any]],
           runs: Mapping[tuple[str, int, str], list[Interval]], dropouts: Mapping[str, list[float]],
           tol: float) -> None:
    """Invariants 3 (order along each job's last plan, a sequence on one robot) and 4 (a done job ran every task)."""
    for job, seqs in plans.items():
        done = ends.get(job, {}).get("kind") == "job_done"
        for s, seq in enumerate(seqs):
            for i, task in enumerate(seq):
                ok_runs = [iv for iv in runs.get((job, s, task), []) if iv.ok]
                if done and not ok_runs:
                    report.add(4, f"job {job} is done but task {task} never ran to its end")
                if i == 0 or not ok_runs:
                    continue
                before = seq[i - 1]
                prev_runs = [iv for iv in runs.get((job, s, before), []) if iv.ok]
                if not prev_runs:
                    report.add(3, f"task {task} of {job} ran but its predecessor {before} did not")
                    continue
                prev, cur = prev_runs[-1], ok_runs[0]
                if cur.start + tol < prev.stop:
                    report.add(3, f"task {task} of {job} started at {cur.start:.3f} before "
                                  f"{before} ended at {prev.stop:.3f}")
                if cur.robot != prev.robot and not any(
                        prev.start <= t <= cur.start + tol for t in dropouts.get(prev.robot, [])):
                    report.add(3, f"task {task} of {job} ran on {cur.robot} but {before} "
                                  f"on {prev.robot}: a sequence stays on one robot")


def _ledger(report: Report, ivs: list[Interval], custody: Mapping[tuple[str, str], list[list[Any]]],
            last_ts: float, tol: float) -> None:
    """Invariant 8: every task used only resources the ledger had released to its agent (in its epoch)."""
    for iv in ivs:
        if not iv.agent:
            continue
        for r in iv.resources:
            spans = custody.get((iv.agent, r), [])
            if not any(s - tol <= iv.start <= (last_ts if e is None else e) + tol
                       and (ep is None or iv.epoch is None or ep == iv.epoch)
                       for s, e, ep in spans):
                epoch = f" epoch {iv.epoch}" if iv.epoch is not None else ""
                report.add(8, f"line {iv.line}: {iv.robot} started {iv.task} of {iv.job} "
                              f"using {r}, which the ledger had not released to "
                              f"{iv.agent}{epoch}")


def _nothing_lost(report: Report, plans: Mapping[str, Any], ends: Mapping[str, Any]) -> None:
    """Invariant 5: every submitted job ended, and only submitted jobs did."""
    for job in plans:
        if job not in ends:
            report.add(5, f"job {job} was submitted and never ended (no job_done or job_failed)")
    for job in ends:
        if job not in plans:
            report.add(5, f"job {job} ended but was never submitted")


def _content(rec: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in rec.items() if k != "_line"}


def _span(iv: Interval) -> str:
    return f"{iv.start:.3f}-{iv.stop:.3f}" + (" open" if iv.never_ended else "")


def _overlaps(ivs: list[Interval], tolerance_s: float) -> Iterator[tuple[Interval, Interval]]:
    """Pairs of intervals that overlap by more than ``tolerance_s`` (sweep by start)."""
    ivs = sorted(ivs, key=lambda iv: iv.start)
    active: list[Interval] = []
    for iv in ivs:
        active = [a for a in active if a.stop - tolerance_s > iv.start]
        for a in active:
            yield a, iv
        active.append(iv)
