"""The job book's faults: resources held where a robot may stand (a failed task, a lost robot),
the operator's clear, and fencing, writing off or re-issuing a lost robot's agents
(synchronous decisions, no I/O)."""

from __future__ import annotations

import time

from .agent import ROAMING, MobileAgent
from .jobbook_plans import PlanSurgery
from .jobbook_state import CLEAR_THEN, Hold, JobState
from .model import FREE, RobotState
from .sequence import EditError


class FaultBook(PlanSurgery):
    """Holds, lost robots and re-issue on top of the plans."""

    def clear(self, robot: str, by: str, then: str = "fail") -> list[str]:
        """An operator cleared ``robot`` (it is safe: out of the zone, or put back): what it
        held goes back and it counts for admission again. For a robot lost mid-task ``then``
        says what becomes of that task (:data:`CLEAR_THEN`). Returns the resources released;
        KeyError if it held nothing, EditError (nothing changed) if ``then`` cannot apply."""
        holds = self.check_clear(robot, then)
        lost = [h for h in holds if h.cause == "lost" and self._held_current(h) is not None]
        del self.holds[robot]
        # Cleared first: the hold ends before its agent is fenced, written off or re-issued.
        self.fx.emit("resources_cleared", robot=robot, resources=[r for h in holds for r in h.resources], by=by,
                     jobs=sorted({h.job for h in holds}), then=then if lost else None)
        released: list[str] = []
        for h in holds:
            cur = self._held_current(h) if h.cause == "lost" else None
            if cur is None:
                released += self.ledger.release(h.agent, h.resources)
                continue
            js, agent = cur
            seq = agent.seq
            if then == "fail" or js.finished:
                reason = (f"robot {robot} was lost during task {h.task} of this job; the operator cleared it "
                          "and chose to fail the job")
                released += [r for r in agent.resources if self.ledger.holder(r) == agent.id]
                self.write_off(js, agent, reason)
                if not js.finished:
                    self._fail(js, reason)
            elif then == "rerun":
                js.robot_of.pop(seq, None)
                self.reissue(js, agent, f"robot {robot} lost during {h.task}; cleared by {by}: re-run elsewhere",
                             serves_free=True, rerun=True)
            else:  # restart: this robot, put back at the task's start, runs it again
                js.robot_of[seq] = robot
                self.reissue(js, agent, f"robot {robot} lost during {h.task}; cleared by {by}: "
                             "it runs the task again from its start", rerun=True)
        self.queues.freed(released)
        self.try_release()
        return released

    def check_clear(self, robot: str, then: str) -> list[Hold]:
        """The holds ``clear(robot, by, then)`` would end; KeyError/EditError as clear raises."""
        holds = self.holds[robot]
        if then not in CLEAR_THEN:
            raise EditError(f"clear {robot}: then must be one of {', '.join(CLEAR_THEN)}, not {then!r}")
        for h in holds:
            cur = self._held_current(h) if h.cause == "lost" else None
            if then == "rerun" and cur is not None and not all(
                    self.tasks[t].idempotent if t in self.tasks else False for t in cur[1].task_ids):
                raise EditError(f"clear {robot} --then rerun: task {h.task} of {h.job} is not idempotent "
                                "(declare idempotent = true to allow a re-run, or use --then fail or restart)")
        return holds

    def lost_task(self, robot: str) -> tuple[JobState, MobileAgent] | None:
        """The job and agent a lost robot's hold keeps (still out), if any."""
        for h in self.holds.get(robot, ()):
            cur = self._held_current(h) if h.cause == "lost" else None
            if cur is not None:
                return cur
        return None

    def _came_home(self, aid: str) -> None:
        """The agent a lost robot's hold keeps came home: the robot ended its task itself."""
        for robot, holds in list(self.holds.items()):
            mine = [h for h in holds if h.cause == "lost" and h.agent == aid]
            if not mine:
                continue
            rest = [h for h in holds if h not in mine]
            if rest:
                self.holds[robot] = rest
            else:
                del self.holds[robot]
            for h in mine:
                self.fx.emit("robot_resumed", robot=robot, job=h.job, agent=h.agent, task=h.task,
                             resources=h.resources, reason="its agent came home: the robot ended the task itself")

    def robot_lost(self, robot: str, resident: tuple[str, str, int] | None, *,
                   started: bool = True, since: float | None = None) -> Hold | None:
        """The robot has stood still for at least the safety delay. If its agent (``resident``;
        ``started`` False for a booked copy that may not have started) holds a physical
        resource (the robot may still stand there) or runs a task that must not run twice,
        the agent keeps everything it holds, the job waits, and the robot is out of service
        until it comes back (:meth:`robot_back`) or an operator clears it: a freeze of any
        length fails no job by itself. Otherwise (data locks, an idempotent task) the task is
        re-run on another robot at once."""
        hold = None
        for j, s in sorted(self.active, key=lambda k: (self.jobs[k[0]].order if k[0] in self.jobs else -1, k[1])):
            js = self.jobs.get(j)
            if js is None or js.finished or js.seqs[s].finished or js.robot_of.get(s) != robot:
                continue
            if hold is None and (hold := self._hold_ground(js, s, robot, resident, started, since)) is not None:
                continue
            del js.robot_of[s]
            self.dirty.add(j)
            self._rebook(js, s, robot, resident)
        self.try_release()
        return hold

    def _hold_ground(self, js: JobState, s: int, robot: str, res: tuple[str, str, int] | None,
                     started: bool, since: float | None) -> Hold | None:
        cur = self.current(*res) if res is not None else None
        if cur is None or cur[0] is not js or cur[1].seq != s:
            return None
        agent = cur[1]
        mine = [r for r in agent.resources if self.ledger.holder(r) == agent.id]
        physical = any(self.site.resources[r].physical for r in mine if r in self.site.resources)
        idempotent = all(self.tasks[t].idempotent if t in self.tasks else False for t in agent.task_ids)
        if not physical and idempotent:
            return None  # data locks only and a task that may run again: re-run it elsewhere now
        task = agent.task_ids[0]
        where = ", ".join(mine)
        reason = (f"robot {robot} was lost during task {task} of {js.job.id} and may still stand in {where}"
                  if started else
                  f"robot {robot} was lost with task {task} of {js.job.id} booked (it may have started it, "
                  f"or not) and may stand in {where}")
        hold = Hold(robot, js.job.id, agent.id, mine, reason, cause="lost", task=task,
                    since=time.time() if since is None else since, started=started)
        self.holds.setdefault(robot, []).append(hold)
        self.dirty.add(js.job.id)
        self.fx.emit("resources_held", robot=robot, job=js.job.id, agent=agent.id, resources=mine,
                     reason=reason, cause="lost", task=task, started=started)
        return hold

    def robot_back(self, robot: str, resident: tuple[str, str, int] | None, state: RobotState) -> bool:
        """A robot declared lost renews its lease again. If nobody cleared it and its host still
        knows what its hold keeps (the same agent resident, or it stands in that job's
        sequence: the task not started yet, or done with its agent on the way home), it
        carries on: the hold ends (the agent still holds its resources until it comes home)
        and True. Else its holds stay until an operator clears it."""
        holds = [h for h in self.holds.get(robot, ()) if h.cause == "lost"]
        if not holds or len(holds) != len(self.holds[robot]):
            return False
        for h in holds:
            cur = self._held_current(h)
            if cur is None:
                return False
            js, agent = cur
            if resident is not None:
                if resident != agent.key:
                    return False
            elif state.job != h.job or state.seq != agent.seq:
                # A host restarted from scratch cannot say where the robot is. (One that kept its
                # memory knows the job: the task is still to start, or done with its agent on the
                # way home, whose return relinquishes as usual.)
                return False
        del self.holds[robot]
        for h in holds:
            self.fx.emit("robot_resumed", robot=robot, job=h.job, agent=h.agent, task=h.task,
                         resources=h.resources)
            self.dirty.add(h.job)
        self.try_release()
        return True

    def _rebook(self, js: JobState, s: int, robot: str, res: tuple[str, str, int] | None) -> None:
        """Sequence ``s`` of ``js`` lost its robot: the work left books another robot from S1*.

        If a task was running there, its agent is re-run from S1* (an idempotent task) or
        the job fails; the later agents keep the states they serve, which the new robot
        reaches. If the robot was waiting between tasks, the agent of its next task books
        the new robot."""
        mine = [js.agents[a] for a in sorted(js.out | js.pending) if js.agents[a].seq == s]
        running = next((a for a in mine if res is not None and res[0] == a.id and a.id in js.out), None)
        if running is not None:
            task = running.tasks[0].task
            if not all(self.tasks[t.task].idempotent if t.task in self.tasks else False for t in running.tasks):
                reason = (f"robot {robot} was lost during task {task} of this job, "
                          "which is not idempotent (declare idempotent = true to re-run it)")
                self.write_off(js, running, reason)
                self._fail(js, reason)
                return
            self.reissue(js, running, f"robot {robot} lost during {task}", serves_free=True, rerun=True)
            return
        pos = js.seqs[s].pos
        # A recalled agent (its task was deleted) serves a state no robot will reach again.
        waiting = [a for a in mine if a.serves.job == js.job.id and a.serves.seq == s and a.id not in js.recalled]
        if not waiting:
            return
        nxt = min(waiting, key=lambda a: pos.get(str(a.serves.task), 1e9))
        if nxt.id in js.pending:
            nxt.serves = FREE  # it will book a new robot when released
            self._sync(js)
        else:
            self.reissue(js, nxt, f"robot {robot} booked for this sequence was lost", serves_free=True)

    def write_off(self, js: JobState, agent: MobileAgent, reason: str) -> None:
        """The copy is gone with its robot and will not be re-issued: fence it and give its
        resources back (it can never come home to relinquish them)."""
        self.fx.emit("agent_fenced", agent=agent.id, job=agent.job, epoch=agent.epoch,
                     resources=agent.resources, reason=reason, reissued=False)
        self.fence(agent.id, agent.epoch + 1)
        self.queues.freed(self.ledger.release(agent.id, agent.resources))
        js.out.discard(agent.id)
        js.returned.add(agent.id)
        self.dirty.add(js.job.id)
        self._compact(js)

    def reissue(self, js: JobState, agent: MobileAgent, reason: str, *,
                serves_free: bool = False, rerun: bool = False) -> None:
        """Fence the copy out there (epoch + 1 from now on) and send a fresh one."""
        again = js.seqs[agent.seq].agent_of.get(agent.task_ids[0])
        if agent.id in js.recalled and again is not None and again in js.pending and again != agent.id:
            # Recalled by wound-wait (it may have started) and queued again: the fresh copy is
            # recalled too, so the copy queued again runs the task in its place (books the next
            # robot, says it is a re-run); this one only comes home with the resources.
            spare = js.agents[again]
            spare.serves = FREE if serves_free else spare.serves
            spare.rerun = spare.rerun or rerun
            serves_free = rerun = False
            self._sync(js)
        old = agent.epoch
        self.fx.emit("agent_fenced", agent=agent.id, job=agent.job, epoch=old,
                     resources=agent.resources, reason=reason)
        self.fence(agent.id, old + 1)
        agent.epoch = old + 1
        agent.mode, agent.hop_seq, agent.hops, agent.visits, agent.misses = ROAMING, 0, 0, {}, 0
        agent.outcome = None
        if serves_free:
            agent.serves = FREE
        agent.rerun = rerun
        agent.plan = self.plan_for(js, agent)
        agent.plan_version = self.db.version
        self.dirty.add(js.job.id)
        self.fx.emit("agent_released", agent=agent.id, job=agent.job, tasks=agent.task_ids,
                     resources=agent.resources, serves=agent.serves.label(), sets=agent.sets.label(),
                     epoch=agent.epoch, reissued=True, **({"rerun": True} if rerun else {}))
        self.fx.send(agent, None)


__all__ = ["FaultBook"]
