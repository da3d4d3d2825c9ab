"""J_Dist's operator desk: the control plane's orders (drain, resume, clear, cancel, pause,
status) and the status an operator reads. Decisions go to the job book; this applies them."""

from __future__ import annotations

import time
from typing import Any

import msgspec

from . import protocol as wire
from .distributor_shell import DistributorShell
from .errors import AgentRejected, StorageError
from .sequence import EditError

STATUS_WAITING = 100
"""Waiting agents a status lists (the first in release order; ``waiting_count`` says how many)."""


class OperatorDesk(DistributorShell):
    """Operator orders and status, on top of the shell."""

    async def _on_control_state(self, _payload: bytes, _key: str) -> bytes:
        return wire.encode(self.book.control_state())

    async def _on_control(self, payload: bytes, _key: str) -> bytes:
        """The operator's control plane: each order answered once applied, or refused."""
        d = wire.order_of(wire.decode(payload, wire.OperatorOrder, what="control message"))
        reply = await self.order(d)
        if self.unsaved is not None and d.get("op") != "status":
            raise AgentRejected(f"{self.unsaved}: order applied, it takes effect once it is saved")
        return wire.encode(reply)

    async def order(self, d: dict[str, Any]) -> dict[str, Any]:
        """Apply one operator order (also from scripts and the console); the reply says what
        was applied. Raises AgentRejected with the reason when it cannot be applied."""
        op = str(d.get("op"))
        if op != "status":
            try:
                self.saved_or_raise()
            except StorageError as exc:
                raise AgentRejected(f"{exc}: order not applied") from None
        if op in ("drain", "resume", "threshold", "clear"):
            name = d.get("robot")
            node = self.site.nodes.get(name) if isinstance(name, str) else None
            if node is None or node.robot is None:
                raise AgentRejected(f"{op}: {str(name)[:40]!r} is not a robot of site {self.site.name}")
            robot = node.id
            if op == "clear":
                return await self._clear(robot, str(d.get("by") or "operator")[:80], str(d.get("then") or "fail"))
            reply = await self.robot_order(robot, d)
            self.events.emit("operator_order", op=op, robot=robot, applied=reply.get("applied"))
            return reply
        if op == "cancel":
            name = d.get("job")
            state = self.book.state_of(name) if isinstance(name, str) else None
            if state is None:
                raise AgentRejected(f"cancel: no job {str(name)[:40]!r}")
            if state != "running":
                raise AgentRejected(f"cancel: job {name} has already ended ({state})")
            self.fail_job(str(name), "cancelled by the operator")
            return {"applied": f"job {name} cancelled"}
        if op in ("pause", "unpause"):
            self.book.pause(op == "pause")
            self.events.emit("distributor_paused" if self.book.paused else "distributor_resumed")
            self.persist()
            return {"applied": "distributor paused: no new agent is released"
                    if self.book.paused else "distributor resumed"}
        if op == "status":
            return self.status()
        raise AgentRejected(f"unknown order {op[:40]!r} "
                            "(drain, resume, threshold, clear, cancel, pause, unpause, status)")

    async def _clear(self, robot: str, by: str, then: str = "fail") -> dict[str, Any]:
        """``teop fleet clear``: the operator has seen to the robot; release what it held and
        put it back in the pool. For a robot lost mid-task ``then`` decides its task's fate."""
        holds = self.book.holds.get(robot)
        if not holds:
            raise AgentRejected(f"clear: {robot} holds nothing (no failed task or loss keeps it out of service)")
        try:
            self.book.check_clear(robot, then)
        except EditError as exc:
            raise AgentRejected(str(exc)) from None
        lost = self.book.lost_task(robot)
        if then == "restart" and lost is not None:
            # The robot, put back at the task's start, must be in that state before the agent goes.
            if robot not in self.nodes:
                raise AgentRejected(f"clear {robot} --then restart: its host is not running; start it "
                                    "first (it stays out of service), then clear")
            js, agent = lost
            state = msgspec.to_builtins(wire.state_wire(agent.serves))
            await self.robot_order(robot, {"op": "restart", "robot": robot, "state": state,
                                            "done": sorted(js.seqs[agent.seq].done)})
            self.recovery.lost.discard(robot)
        released = self.book.clear(robot, by, then)
        self.unpark(robot)
        self.persist()
        try:
            reply = await self.robot_order(robot, {"op": "resume", "robot": robot})
            back = str(reply.get("applied", f"{robot} is in the pool"))
        except AgentRejected as exc:
            back = f"not resumed ({exc}); it joins the pool when its host starts"
        self.events.emit("operator_order", op="clear", robot=robot, applied=back, by=by, resources=released,
                         then=then if lost is not None else None)
        fate = {"fail": "its job failed", "rerun": "its task runs again on another robot",
                "restart": f"{robot} runs its task again from the start"}[then] if lost is not None else ""
        return {"applied": f"{robot} cleared: released {', '.join(released) or 'nothing'}; "
                           f"{fate + '; ' if fate else ''}{back}",
                "released": released, "then": then if lost is not None else None}

    def fail_job(self, job_id: str, reason: str) -> None:
        """Give up on a job (operator or run timeout); its agents are recalled."""
        if self.book.fail_job(job_id, reason):
            self.persist()

    async def _on_status(self, _payload: bytes, _key: str) -> bytes:
        return wire.encode(self.status())

    def status(self) -> dict[str, Any]:
        book = self.book
        jobs: dict[str, str] = {jid: "failed" if r else "done" for jid, r in book.ended.items()}
        jobs.update({jid: ("failed" if js.failed else "done" if js.finished else "running")
                     for jid, js in book.jobs.items()})
        reasons = {jid: r for jid, r in book.ended.items() if r}
        reasons.update({jid: js.failed for jid, js in book.jobs.items() if js.failed})
        return {
            "robots": sorted(book.robots),
            "held": book.ledger.snapshot(),
            "on_hold": {robot: [h.to_json() for h in hs] for robot, hs in sorted(book.holds.items())},
            "waiting": book.waiting(STATUS_WAITING),
            "waiting_count": len(book.queues),
            "active_sequences": sorted(f"{j}.{s}" for j, s in book.active),
            "stdb_version": book.db.version,
            "jobs": jobs,
            "plans": {jid: js.plans() for jid, js in book.jobs.items() if not js.finished},
            "reasons": reasons,
            "paused": book.paused,
            "lost_robots": sorted(self.recovery.lost),
            "fleet": self.fleet(),
            # what J_Dist remembers: flat in the jobs already finished (ended ids up to their limit)
            "memory": {"jobs": len(book.jobs), "ended_ids": len(book.ended), "ended_limit": book.ended.limit,
                       "waiting_agents": len(book.queues), "fences": len(book.orders.fenced),
                       "cancels": len(book.orders.cancelled), "recalls": len(book.orders.recalled)},
        }

    def fleet(self) -> dict[str, dict[str, Any]]:
        """Every robot of the site as the operator needs it: in the pool or not and why,
        its host, link and battery as its last lease renewal said (``report_age_s`` ago)."""
        out: dict[str, dict[str, Any]] = {}
        now = time.time()
        for node in self.site.robot_nodes:
            robot = node.id
            seen, lease = self.condition.get(robot, (None, None))
            holds = self.book.holds.get(robot) or []
            in_pool = robot in self.book.robots
            if holds:  # out of service where it stands, until an operator clears it
                h = holds[-1].to_json()
                why = (f"held: lost during task {h.get('task') or '?'} of job {h.get('job')}" if h.get("cause") == "lost"
                       else f"held: {h.get('reason') or 'a failed task'}")
            elif robot in self.recovery.lost:
                why = "lost: no lease renewal, it stopped where it was"
            elif robot not in self.nodes:
                why = "its host is not running"
            elif lease is not None and lease.out:
                why = _out_words(lease, in_pool)
            else:
                why = "" if in_pool else "not in the pool"
            out[robot] = {
                "pool": in_pool and not holds and robot not in self.recovery.lost,
                "why": why,
                "host": robot in self.nodes,
                "lost": robot in self.recovery.lost,
                "held": [h.to_json() for h in holds],
                "link": lease.link or None if lease is not None else None,
                "battery_mv": lease.battery_mv if lease is not None else None,
                "threshold_mv": lease.threshold_mv if lease is not None else None,
                "report_age_s": round(now - seen, 1) if seen is not None else None,
            }
        return out


def _out_words(lease: wire.Lease, in_pool: bool) -> str:
    """A host's draining reason in the operator's words."""
    why = lease.out
    if why == "battery":
        mv, lim = lease.battery_mv, lease.threshold_mv
        why = "battery low" + (f": {mv:.0f} mV, below its threshold {lim:.0f} mV" if mv and lim else "")
        why += "; rejoins once charged"
    elif why == "operator":
        why = "drained by the operator (`teop fleet resume` brings it back)"
    elif why == "shutdown":
        why = "its host is stopping"
    return f"leaves the pool after its job: {why}" if in_pool else why


__all__ = ["STATUS_WAITING", "OperatorDesk"]
