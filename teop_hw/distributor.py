"""The Job Distributor J_Dist (the paper's Algorithm 1) as a service on its own Zenoh session.

Algorithm 1 lives in parts, each easy to read on its own:

* :mod:`teop_hw.packing`: pure packing of a job into agents (cases A, B and C);
* :mod:`teop_hw.ledger`: the resource ledger and the release queues (first come first
  served per resource, admission for agents that book a robot);
* :mod:`teop_hw.jobbook` (with :mod:`jobbook_state`, :mod:`jobbook_plans`,
  :mod:`jobbook_faults`, :mod:`edit_check` and :mod:`standing_orders`): the job book, a
  synchronous state machine that owns every running job's plan and makes every decision
  (release, return, replan, reconcile, fail, holds, standing orders).

The network side: :mod:`distributor_shell` (the book's effects, parking, saving, the one
place an agent leaves J_Dist), :mod:`distributor_orders` (the operator's control plane and
status), :mod:`distributor_sequence` (edits and mu_seq, the sequence agent) and
:mod:`recovery` (leases, claims, custody audits). :class:`JobDistributor` puts them together
and answers the queryables agents and submissions come to.
"""

from __future__ import annotations

import secrets
from typing import Any, Sequence

from . import protocol as wire
from .agent import MobileAgent
from .config import jobs_from_json
from .distributor_orders import STATUS_WAITING, OperatorDesk
from .distributor_sequence import SequenceCourier
from .distributor_shell import MESSAGE_REFUSED, SAVE_RETRY_S
from .errors import AgentRejected, ConfigError, RunError, StorageError
from .jobbook import JobBook
from .model import DISTRIBUTOR, Job, Site
from .recovery import Recovery
from .transport import Transport


class JobDistributor(OperatorDesk, SequenceCourier):
    """J_Dist (Algorithm 1) as a service on its own Zenoh session: the job book's network."""

    def __init__(self, site: Site, transport: Transport) -> None:
        super().__init__(site, transport)
        self.book = JobBook(site, self, secrets.token_hex(4))
        self.recovery = Recovery(self)
        self._unproven: set[str] = set()  # robot tokens seen, awaiting a signed lease renewal after them

    # -- life cycle -------------------------------------------------------------------------------
    async def start(self) -> None:
        t = self.transport
        if await t.alive(t.key(wire.ALIVE_JDIST), timeout=0.5):
            raise RunError(f"a Job Distributor already runs on site {self.site.prefix}; stop it first")
        t.serve(t.key(wire.JDIST_CONTROL), self._on_control)
        t.serve(t.key(wire.JDIST_CONTROL_STATE), self._on_control_state)
        self.recovery.start()
        t.serve(t.key(wire.JDIST_RETURN), self.logged(self._on_return))
        t.serve(t.key(wire.JDIST_SUBMIT), self._on_submit)
        t.serve(t.key(wire.JDIST_STATUS), self._on_status)
        t.serve(t.key(wire.JDIST_RELEASE), self.logged(self._on_release))
        t.serve(t.key(wire.JDIST_EDIT), self._on_edit)
        t.serve(t.key(wire.JDIST_STDB), self._on_stdb)
        t.serve(t.key(wire.JDIST_FREED), self.logged(self._on_freed))
        t.watch_tokens(t.key(wire.ALIVE_ROBOTS), self._on_robot_token)
        self.nodes.watch(t, t.key(wire.ALIVE_NODES))
        self.nodes.listen(self._on_node)
        t.declare_token(t.key(wire.ALIVE_JDIST))

    async def stop(self) -> None:
        self.recovery.stop()
        for task in list(self._tasks):
            task.cancel()
        await self.events.flush(1.0)
        self.events.close()

    # -- agents and reports coming back -----------------------------------------------------------
    async def _on_return(self, payload: bytes, _key: str) -> bytes:
        w = wire.decode_inbox(payload)
        if isinstance(w, wire.SequenceWire):
            self._sequence_back(wire.sequence_agent_of(w, site=self.site.prefix))
            return wire.ACK
        agent = MobileAgent.from_wire(w, site=self.site.prefix)
        if self.book.agent_returned(agent, self.recovery.runner(agent.key)):
            self.recovery.returned(agent.id)
        if not self.persist():
            await self.until_saved()  # acknowledged once saved: the host keeps it meanwhile
        return wire.ACK

    async def _on_freed(self, payload: bytes, _key: str) -> bytes:
        """A robot ended its part of a job because an edit left it nothing to do."""
        d = wire.decode(payload, wire.Freed, what="report that a robot is free")
        self.book.freed(d.job, d.seq, d.robot)
        if not self.persist():
            await self.until_saved()
        return wire.ACK

    async def _on_release(self, payload: bytes, _key: str) -> bytes:
        """A resident agent relinquishes hand-off resources its robot has left (mid-task)."""
        d = wire.decode(payload, wire.Release, what="release")
        if not d.inc:  # a missing field is a refusal, never J_Dist's own value
            raise AgentRejected(f"release of {d.agent[:40]!r} by {d.robot[:40]!r} names no incarnation (inc)")
        self.book.resource_released(d.agent, d.epoch, d.inc, d.robot, d.resources)
        if not self.persist():
            await self.until_saved()
        return wire.ACK

    # -- pool -------------------------------------------------------------------------------------
    def _on_robot_token(self, key: str, alive: bool) -> None:
        robot = key.rsplit("/", 1)[-1]
        node = self.site.nodes.get(robot)
        if node is None or node.robot is None:  # a token anyone could declare: never in the pool
            self.events.emit("message_rejected", node=DISTRIBUTOR, key=key[:200], signer="",
                             reason=f"liveliness token for {robot[:40]!r}, not a robot of this site")
            return
        if alive and self.transport.guarded and robot not in self.book.robots:
            self._unproven.add(robot)  # a token carries no signature: a signed lease renewal sent
            return                     # after it, saying the robot is in the pool, must prove it
        self._unproven.discard(robot)
        self._pool_changed(robot, alive)

    def lease_proved(self, robot: str, in_pool: bool) -> None:
        """A signed lease renewal from ``robot``: a token waiting for that proof joins the pool."""
        if robot in self._unproven and in_pool:
            self._unproven.discard(robot)
            self._pool_changed(robot, True)

    def _pool_changed(self, robot: str, alive: bool) -> None:
        if alive:
            self._spawn(self.learn_edits(robot))
            holds = [h for h in self.book.holds.get(robot, ()) if h.cause == "failed"]
            if holds:  # back (a restarted host) while its failed task's zone is held: out again
                self.take_out(robot, holds[-1].reason)  # (a lost one's lease renewal decides)
            self.book.robot_joined(robot)
        else:
            self.book.robot_left(robot)
        self.persist()

    # -- submission -------------------------------------------------------------------------------
    def submit(self, jobs: Sequence[Job] | Any, source: str = "<submit>") -> list[str]:
        """Accept jobs (already validated); they may arrive at any time. Edits made so far
        apply to them from the start; a job naming a task an edit deleted is refused
        (ConfigError), and so is the whole batch with it.

        The jobs are accepted only once saved (with --state): a save that fails takes them
        back and raises StorageError, so nothing of them runs."""
        self.saved_or_raise()
        order, mark = self.book.next_order, self.events.held
        accepted = self.book.submit(list(jobs), source, release=False)
        theirs = self.events.held
        if not self.persist():
            self.book.withdraw(accepted, order)
            self.events.discard_held(mark, theirs)  # their job_submitted records: they were not taken
            assert self.unsaved is not None
            raise self.unsaved
        self.book.try_release()
        self.persist()  # if this save fails, the releases wait for it; the jobs are on disk
        return accepted

    def _parse_submission(self, data: Any, source: str) -> tuple[list[Job], set[str]]:
        """The jobs of a submission, and the ids among them already taken by this same
        submission (a retry after an unknown outcome: acked, not refused as taken). A job id
        taken by a different submission is refused, as before."""
        try:
            jobs = jobs_from_json(data, source, self.site)
        except ConfigError:
            jobs = []  # whatever is wrong, the parse below says it as it always has
        repeats = {j.id for j in jobs if self.book.repeats(j)}
        if jobs and all(j.id in repeats or not self.book.known(j.id) for j in jobs):
            return jobs, repeats
        taken = (jid for jid in self.book.known_ids() if jid not in repeats)
        return jobs_from_json(data, source, self.site, taken=taken), repeats

    async def _on_submit(self, payload: bytes, _key: str) -> bytes:
        try:
            data = wire.decode(payload, wire.Submission, what="submission")
            source = data.source
            jobs, repeats = self._parse_submission(data.jobs, source)
            fresh = [j for j in jobs if j.id not in repeats]
            # only a batch of repeats alone skips submit (each of them was saved when it was taken)
            taken = set(self.submit(fresh, source)) | repeats if fresh or not repeats else repeats
            accepted = [j.id for j in jobs if j.id in taken]
        except StorageError as exc:
            raise ValueError(f"{exc}: nothing accepted") from None
        except (ValueError, AttributeError) as exc:
            raise ValueError(f"malformed submission: {exc}") from None
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return wire.encode(wire.SubmitReply(accepted))


__all__ = ["MESSAGE_REFUSED", "SAVE_RETRY_S", "STATUS_WAITING", "JobDistributor"]
