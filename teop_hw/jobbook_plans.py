"""The job book's plan surgery: release, reconciling a plan with what a robot ran, dropping and
re-packing agents after an edit, and wound-wait (synchronous decisions, no I/O)."""

from __future__ import annotations

from typing import Sequence

from .agent import MobileAgent
from .jobbook_state import BookCore, JobState
from .model import FREE, RobotState
from .packing import carry, pack_sequence
from .sequence import Edit, apply_edits


class PlanSurgery(BookCore):
    """Release and the moves that keep every running job's agents in line with its plan."""

    def try_release(self) -> list[MobileAgent]:
        """Release every agent that may go now; each leaves through ``fx.send``."""
        if self.paused:
            return []
        self._wound()
        released, started = [], []
        for aid in self.queues.ready(self.in_service() - len(self.active)):
            js = self.jobs[aid.split(":", 1)[0]]
            agent = js.agents[aid]
            head = self._head(agent)
            self._arrived.pop(aid, None)
            if head:
                self.active.add((agent.job, agent.seq))
            js.pending.discard(aid)
            js.out.add(aid)
            self.dirty.add(js.job.id)
            agent.plan = self.plan_for(js, agent)
            agent.plan_version = self.db.version
            self.fx.emit("agent_released", agent=agent.id, job=agent.job, tasks=agent.task_ids,
                         resources=agent.resources, serves=agent.serves.label(), sets=agent.sets.label(),
                         epoch=agent.epoch, **({"rerun": True} if agent.rerun else {}))
            robot = js.robot_of.get(agent.seq)
            guided = self.site.migration.policy == "guided" and robot in self.robots
            # Guided: the sequence's robot is known, so the agent starts there.
            self.fx.send(agent, [robot] if robot is not None and guided and not head else None)
            if head:
                started.append(js)
            released.append(agent)
        for js in started:  # other agents of a sequence now started no longer need admission
            if js.job.id in self.jobs:
                self._sync(js)
        return released

    def _reconcile(self, js: JobState, s: int, last: str, nxt: str | None,
                   robot_plan: Sequence[str] | None = None, robot_version: int = 0) -> None:
        """The robot decided its next task from its own database; follow it. Tasks of the
        plan it will not run (an insert its database did not have yet) are not run for this
        job; its order is the order."""
        sp = js.seqs[s]
        if robot_plan is not None:
            robot_plan = [str(t) for t in robot_plan]
            newer = [t for t in sp.tasks if t not in robot_plan and t not in sp.done
                     and self._introduced_after(t, robot_version)]
            skip = [t for t in sp.tasks if t not in sp.done and t not in robot_plan and t not in newer]
            # What ran, in the order it ran (a task an agent out carried runs even if deleted
            # meanwhile); then the robot's order for what it will run; then J_Dist's inserts
            # the robot has not heard of yet.
            order = list(sp.ran) + \
                    [t for t in robot_plan if t in sp.tasks and t not in sp.done] + newer
            order += [t for t in sp.tasks if t not in order]
            reordered = order != sp.tasks
            for i, t in enumerate(order):
                sp.pos[t] = float(i)
            sp.tasks = order
            if nxt is None:
                skip += [t for t in newer]
            if reordered and not skip:
                self.fx.emit("job_replanned", job=js.job.id, version=self.db.version, sequences=js.plans())
        else:
            after = sp.pos.get(last, -1.0)
            remaining = [t for t in sp.left() if sp.pos[t] > after]
            if nxt is None:
                skip = remaining
            elif nxt in remaining:
                skip = remaining[:remaining.index(nxt)]
            else:
                skip = []  # the robot waits for a task deleted since; mu_seq moves it on
        for t in skip:
            self._drop_task(js, s, t, "the robot had passed that point when the edit reached it")
        if skip:
            self.fx.emit("job_replanned", job=js.job.id, version=self.db.version, sequences=js.plans())
        if nxt is None or not sp.left():
            self._end_sequence(js, s)
        else:
            self._unstrand(js, s)
        self._sync(js)

    def _introduced_after(self, task: str, robot_version: int) -> bool:
        """An edit the robot's database did not have yet put ``task`` into the plan: keep it,
        the robot takes it once mu_seq reaches it (or reports it passed)."""
        return any(v > robot_version and e.kind in ("insert", "move") and e.task == task
                   for v, e in self.db.edits)

    def _discard_agent(self, js: JobState, aid: str) -> None:
        if aid in js.pending:
            self._unqueue(js, aid)
            js.returned.add(aid)
        elif aid in js.out:
            js.recalled.add(aid)
            self.recall(aid)
        self.dirty.add(js.job.id)

    def _restart_sequence(self, js: JobState, s: int) -> None:
        """Re-pack a sequence that has not started, so its (new) first task books a robot."""
        sp = js.seqs[s]
        for t in list(sp.tasks):
            aid = sp.agent_of.pop(t, None)
            if aid:
                self._discard_agent(js, aid)
        if not sp.tasks:
            self._end_sequence(js, s)
            return
        for agent in pack_sequence(js.job.id, s, sp.tasks, self.tasks, self.site.prefix,
                                   handoff=self.handoff, version=self.db.version):
            self._queue(js, agent)

    def _drop_task(self, js: JobState, s: int, task: str, reason: str) -> None:
        """Take ``task`` out of a running job's plan, with its agent if that carries only it."""
        sp = js.seqs[s]
        if task in sp.tasks:
            sp.tasks.remove(task)
        aid = sp.agent_of.pop(task, None)
        self.fx.emit("task_skipped", job=js.job.id, task=task, reason=reason)
        self.dirty.add(js.job.id)
        if aid is None:
            return
        agent = js.agents[aid]
        if aid in js.pending:
            head = agent.serves.free
            agent.tasks = [t for t in agent.tasks if t.task != task]
            if not agent.tasks:
                self._unqueue(js, aid)
                js.returned.add(aid)
                if head and not sp.done:
                    self._restart_sequence(js, s)  # the next task now starts the sequence
            elif not head:
                agent.serves = RobotState(js.job.id, s, agent.tasks[0].task)
        elif aid in js.out and (len(agent.tasks) == 1 or agent.tasks[0].task == task):
            # No robot will set the state it serves any more: call it back. If it carried
            # more tasks, they go in a new agent serving the state of the first one left (a
            # copy that was running already comes home done, and the new one is dropped).
            js.recalled.add(aid)
            self.recall(aid)
            rest = [t.task for t in agent.tasks if t.task != task]
            if rest and not agent.serves.free:
                spare = MobileAgent(id=f"{js.job.id}:{s}:{rest[0]}", site=agent.site, job=js.job.id, seq=s,
                                    tasks=[carry(self.tasks, t) for t in rest],
                                    serves=RobotState(js.job.id, s, rest[0]), sets=agent.sets,
                                    plan=list(sp.tasks), plan_version=self.db.version)
                self._queue(js, spare)

    def _wound(self) -> None:
        """Wound-wait: no agent out that has not started holds a resource an agent with an
        earlier priority waits for. An edit (or a replan) can put a task before an agent that
        already holds what the task needs while that agent waits for the task (its robot
        reaches its state only after it, or its job is admitted only after the older one):
        both would wait for ever. The younger holder is recalled and an agent for its tasks
        queued again, behind the older one. A recall is a request: a copy that has already
        started (a booked one may start unclaimed) runs to its end and comes home done, and
        the copy queued again is dropped then (:meth:`relinquish`). A holder that has given
        back a hand-off spot has surely started and is left alone, so the two copies are
        never out at once. An admitted sequence's agent is not recalled for an agent whose
        sequence is not admitted: it does not wait for it, and queued behind it would wait
        for an admission its own sequence's slot holds up. Cost: the resources held, each
        looked up once."""
        wounded: dict[str, tuple[JobState, MobileAgent, str]] = {}
        for r, aid in self.ledger.items():
            first = self.queues.first(r)
            if first is None or aid in wounded:
                continue
            js = self.jobs.get(aid.split(":", 1)[0])
            if js is None or js.finished or aid not in js.out or aid in js.recalled:
                continue
            agent = js.agents[aid]
            key = (js.order, agent.seq, js.seqs[agent.seq].pos.get(agent.task_ids[0], 0.0), 0)
            # S1*: it waits for no agent, only a robot that admission keeps for it.
            if first >= key or agent.serves.free or any(self.ledger.holder(x) != aid for x in agent.resources) \
                    or any(h.agent == aid for hs in self.holds.values() for h in hs):
                continue
            admitted = (agent.job, agent.seq) in self.active
            for wid in self.queues.ahead_of(r, key):
                if not admitted or (wid.split(":", 1)[0], self.jobs[wid.split(":", 1)[0]].agents[wid].seq) \
                        in self.active:
                    wounded[aid] = (js, agent, f"{wid} comes first and needs {r}")
                    break
        for js, agent, reason in wounded.values():
            self._requeue(js, agent, reason)

    def _requeue(self, js: JobState, agent: MobileAgent, reason: str) -> None:
        """Recall ``agent`` (it holds what an older agent needs) and queue its tasks again."""
        sp = js.seqs[agent.seq]
        js.recalled.add(agent.id)
        self.recall(agent.id)
        rest = [t for t in agent.task_ids if t in sp.tasks and t not in sp.done]
        self.fx.emit("agent_recalled", agent=agent.id, job=agent.job, resources=agent.resources,
                     reason=reason, requeued=rest)
        if rest:
            self._queue(js, MobileAgent(id=f"{js.job.id}:{agent.seq}:{rest[0]}", site=agent.site, job=js.job.id,
                                        seq=agent.seq, tasks=[carry(self.tasks, t.task) if t.task in self.tasks
                                                              else t for t in agent.tasks if t.task in rest],
                                        serves=RobotState(js.job.id, agent.seq, rest[0]), sets=agent.sets,
                                        plan=list(sp.tasks), plan_version=self.db.version))
        self.dirty.add(js.job.id)

    def _unstrand(self, js: JobState, s: int) -> None:
        """An agent carrying several tasks (case C) serves the state of its first one, and a
        robot runs them back to back: if the plan no longer has them as one run in that order
        (an edit moved one away), no robot would ever be in the state it serves. It is called
        back (or, still waiting, dropped) and each task left gets an agent of its own."""
        sp = js.seqs[s]
        for aid in sorted(js.out | js.pending):
            agent = js.agents[aid]
            if agent.seq != s or len(agent.tasks) < 2 or agent.serves.free or aid in js.recalled:
                continue
            present = [t for t in agent.task_ids if t in sp.tasks]
            if not present or present[0] != agent.task_ids[0]:
                continue  # its first task was deleted: _drop_task saw to it
            i = sp.tasks.index(present[0])
            if sp.tasks[i:i + len(present)] == present:
                continue
            if aid in js.out:
                js.recalled.add(aid)
                self.recall(aid)
            else:
                self._unqueue(js, aid)
                js.returned.add(aid)
            for t in [t for t in present if t not in sp.done]:
                k = sp.tasks.index(t)
                nxt = sp.tasks[k + 1] if k + 1 < len(sp.tasks) else None
                self._queue(js, MobileAgent(id=f"{js.job.id}:{s}:{t}", site=agent.site, job=js.job.id, seq=s,
                                            tasks=[carry(self.tasks, t)], serves=RobotState(js.job.id, s, t),
                                            sets=RobotState(js.job.id, s, nxt) if nxt else FREE,
                                            plan=list(sp.tasks), plan_version=self.db.version))
        self.dirty.add(js.job.id)

    def _started(self, js: JobState, s: int) -> bool:
        return bool(js.seqs[s].done) or any(js.agents[a].seq == s for a in js.out)

    def _replan(self, js: JobState, edit: Edit) -> None:
        changed = False
        for s, sp in enumerate(js.seqs):
            if sp.finished:
                continue
            if edit.kind == "replace":
                for aid in [a for a in js.pending if edit.task in js.agents[a].task_ids]:
                    agent = js.agents[aid]
                    agent.tasks = [carry(self.tasks, t.task) if t.task == edit.task else t for t in agent.tasks]
                self._sync(js)
                continue
            new = apply_edits(sp.tasks, [edit], set(sp.done))
            if new == sp.tasks:
                continue
            changed = True
            if not self._started(js, s):
                # Not started: pack it again from its new plan (its first task books the robot).
                for t in [t for t in sp.tasks if t not in new]:
                    self.fx.emit("task_skipped", job=js.job.id, task=t, reason=f"deleted ({edit.describe()})")
                for aid in list(sp.agent_of.values()):
                    self._discard_agent(js, aid)
                sp.agent_of.clear()
                sp.tasks = list(new)
                sp.pos = {t: float(i) for i, t in enumerate(new)}
                self._restart_sequence(js, s)
                continue
            for t in [t for t in sp.tasks if t not in new and t not in sp.done]:
                sp.tasks.remove(t)
                self._drop_task(js, s, t, f"deleted ({edit.describe()})")
            if edit.kind in ("insert", "move"):
                i = new.index(edit.task)
                before = sp.pos[new[i - 1]] if i > 0 else -1.0
                after = next((sp.pos[t] for t in new[i + 1:] if t in sp.pos and t != edit.task), before + 2.0)
                sp.pos[edit.task] = (before + after) / 2
            sp.tasks = list(new)
            if edit.kind == "insert":
                agent = pack_sequence(js.job.id, s, [edit.task], self.tasks, self.site.prefix,
                                      first_is_head=False, version=self.db.version)[0]
                nxt = new[new.index(edit.task) + 1] if new.index(edit.task) + 1 < len(new) else None
                agent.sets = RobotState(js.job.id, s, nxt) if nxt else FREE
                self._queue(js, agent)
            self._unstrand(js, s)
        self._sync(js)
        if changed:
            self.fx.emit("job_replanned", job=js.job.id, sequences=js.plans(), version=self.db.version)


__all__ = ["PlanSurgery"]
