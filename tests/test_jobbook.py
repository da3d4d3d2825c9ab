"""The job book as a state machine, driven directly (no Zenoh): random submissions, returns,
failures, cancels and edits against a small fleet of simulated robots that decide their next
task from their own state transition database, as hosts do."""

from __future__ import annotations

from typing import Any, Sequence

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from teop_hw.agent import RETURNING, MobileAgent
from teop_hw.config import site_from_dict
from teop_hw.errors import AgentRejected, ConfigError
from teop_hw.jobbook import JobBook
from teop_hw.model import FREE, Job, RobotState
from teop_hw.sequence import Edit, EditError, apply_edits, next_task

TASKS = {"T1": ["a"], "T2": ["b"], "T3": ["a", "c"], "T4": ["d"], "T5": ["e", "c"], "X": ["x"]}
HANDOFF = {"c"}  # a spot T3 and T5 pass on in job order (they are not merged when consecutive)


def _site(robots: int = 2, on_failure: str = "hold"):
    return site_from_dict({
        "site": {"name": "book"},
        "distributor": {"neighbours": ["R1"], "on_task_failure": on_failure},
        "resources": [{"id": r, "handoff": r in HANDOFF} for r in sorted({r for rs in TASKS.values() for r in rs})],
        "tasks": [{"id": t, "resources": rs, "duration_s": 1, "program": [{"op": "sort"}]}
                  for t, rs in TASKS.items()],
        "nodes": [{"id": f"R{i}", "kind": "robot", "driver": "timed", "neighbours": ["Y"]}
                  for i in range(1, robots + 1)] + [{"id": "Y", "kind": "relay", "neighbours": ["R1"]}],
    })


class World:
    """Effects of the book plus robots that run what it sends (the hosts' rules, in short)."""

    def __init__(self, robots: int = 2, on_failure: str = "hold") -> None:
        self.site = _site(robots, on_failure)
        self.book = JobBook(self.site, self, "inc1")
        self.taken_out: list[str] = []
        self.orders_seen: set[str] = set()  # recalls published so far (a host acts on each once)
        self.records: list[dict[str, Any]] = []
        self.out: dict[str, MobileAgent] = {}  # copies travelling, by agent id
        self.recalled: set[str] = set()
        self.resident: dict[str, str] = {}  # agent started on a robot and not ended yet -> robot
        self.homing: dict[str, tuple[MobileAgent, dict[str, Any]]] = {}  # ended, its return in flight
        self.gone: set[str] = set()  # robots that left the pool (they may join again)
        self.cancelled_jobs: set[str] = set()
        self.state = {f"R{i}": FREE for i in range(1, robots + 1)}
        self.progress: dict[tuple[str, str, int], dict[str, Any]] = {}
        self.ran: dict[tuple[str, int], list[str]] = {}
        self.plans_at_end: dict[str, list[list[str]]] = {}
        for r in self.state:
            self.book.robot_joined(r)

    # -- Effects ----------------------------------------------------------------------------------
    def emit(self, kind: str, **fields: Any) -> None:
        self.records.append({"kind": kind, **fields})
        if kind == "job_done":
            js = self.book.jobs[fields["job"]]
            self.plans_at_end[js.job.id] = js.plans()

    def send(self, agent: MobileAgent, entries: Sequence[str] | None) -> None:
        # a copy travels; a second copy of one incarnation out at once is a bug
        assert agent.id not in self.out or self.out[agent.id].epoch < agent.epoch
        self.out[agent.id] = MobileAgent.from_bytes(agent.to_bytes(), site=self.site.prefix)

    def orders_changed(self) -> None:
        # what a host takes from the published standing orders: new recalls and cancels
        orders = self.book.orders
        self.recalled |= orders.recalled - self.orders_seen
        self.orders_seen = set(orders.recalled)
        self.cancelled_jobs |= orders.cancelled

    def take_out(self, robot: str, reason: str) -> None:
        self.taken_out.append(robot)

    def new_version(self, version: int) -> None:
        for p in self.progress.values():  # mu_seq reaches every robot at once here
            p["now"] = apply_edits(p["now"], self.book.db.since(p["version"]), p["done"])
            p["version"] = version
        for robot, st_ in self.state.items():  # a robot waiting for a deleted task moves on
            key = (robot, str(st_.job), int(st_.seq or 0))
            if st_.free or key not in self.progress or self.busy(robot):
                continue
            nxt = next_task(self.progress[key]["now"], self.progress[key]["done"])
            if nxt != st_.task:
                self.state[robot] = RobotState(st_.job, st_.seq, nxt) if nxt else FREE
                if not nxt:
                    del self.progress[key]
                    self.book.freed(str(st_.job), int(st_.seq or 0), robot)

    def busy(self, robot: str) -> bool:
        return robot in self.resident.values()

    # -- the robots -------------------------------------------------------------------------------
    def _home(self, agent: MobileAgent, outcome: dict[str, Any]) -> None:
        del self.out[agent.id]
        agent.mode, agent.outcome = RETURNING, outcome
        assert self.book.agent_returned(agent)
        assert not self.book.agent_returned(agent)  # a retried hand-over is acked, nothing more

    def _robot_for(self, agent: MobileAgent) -> str | None:
        # a robot held out of service after a failed task is drained: it takes no agent
        return next((r for r in sorted(self.state) if self.state[r] == agent.serves
                     and r not in self.book.holds and not self.busy(r)), None)

    def start(self) -> bool:
        """An agent starts its task and stays resident (a booked copy starts without asking
        J_Dist): a recall or a cancel that comes now is too late for it; it runs to its end."""
        for aid in sorted(self.out):
            agent = self.out[aid]
            if aid in self.resident or aid in self.recalled or agent.job in self.cancelled_jobs:
                continue
            robot = self._robot_for(agent)
            if robot is not None:
                self.resident[aid] = robot
                self.book.claimed(self.book.jobs[agent.job], agent, robot)  # its claim, as Recovery does
                return True
        return False

    def step(self, fail: bool = False, home: bool = True) -> bool:
        """One agent does what it came for (or comes back recalled); False: nothing can. A
        return in flight lands first; ``home=False``: the agent ends its task, and its return
        is still on the way when what comes next happens (J_Dist does not know yet)."""
        if self.homing:
            agent, outcome = self.homing.pop(next(iter(self.homing)))
            agent.mode, agent.outcome = RETURNING, outcome
            assert self.book.agent_returned(agent)
            return True
        for robot, st_ in self.state.items():  # a host drops a cancelled job's state
            if st_.job in self.cancelled_jobs and not self.busy(robot):
                self.state[robot] = FREE
        for aid in sorted(self.out, key=lambda a: (a not in self.resident, a)):  # the started end first
            agent = self.out[aid]
            robot = self.resident.pop(aid, None)
            if robot is None and (aid in self.recalled or agent.job in self.cancelled_jobs):
                self.recalled.discard(aid)
                self._home(agent, {"ok": False, "reason": "recalled", "cancelled": True})
                return True
            robot = robot or self._robot_for(agent)
            if robot is None:
                continue
            self.recalled.discard(aid)  # a resident agent runs on: the recall came too late
            self.book.claimed(self.book.jobs[agent.job], agent, robot)  # its claim, as Recovery does
            key = (robot, agent.job, agent.seq)
            if fail:
                self.state[robot] = FREE
                self.progress.pop(key, None)
                self._home(agent, {"ok": False, "robot": robot, "task": agent.task_ids[0],
                                   "reason": "driver error"})
                if self.site.on_task_failure == "hold":
                    assert robot in self.book.holds and self.taken_out[-1] == robot
                else:
                    assert not self.book.holds
                return True
            self.ran.setdefault((agent.job, agent.seq), []).extend(agent.task_ids)
            prog = self.progress.get(key)
            done = (prog["done"] if prog else set()) | set(agent.task_ids)
            if prog is None or agent.plan_version > prog["version"]:
                now = apply_edits(agent.plan, self.book.db.since(agent.plan_version), done - {agent.task_ids[-1]})
            else:
                now = prog["now"]
            self.progress[key] = {"now": now, "done": done, "version": self.book.db.version}
            nxt = next_task(now, done)
            self.state[robot] = RobotState(agent.job, agent.seq, nxt) if nxt else FREE
            if nxt is None:
                del self.progress[key]
            outcome = {"ok": True, "robot": robot, "next": nxt, "now": list(now), "stdb_version": self.book.db.version}
            if home:
                self._home(agent, outcome)
            else:
                self.homing[aid] = (self.out.pop(aid), outcome)
            return True
        return False

    def lose(self, robot: str) -> None:
        """A robot booked between two tasks is declared lost (lease gone) and comes back
        empty: its sequence's work books another robot from S1*."""
        st_ = self.state.get(robot, FREE)
        if st_.free or self.busy(robot) or any(o.get("robot") == robot for _, o in self.homing.values()):
            return
        self.state[robot] = FREE
        self.progress.pop((robot, str(st_.job), int(st_.seq or 0)), None)
        self.book.robot_lost(robot, None)

    def leave(self, i: int) -> None:
        """A free robot leaves the pool (drained, battery)."""
        free = [r for r in sorted(self.state) if self.state[r].free and not self.busy(r) and r not in self.book.holds]
        if free:
            r = free[i % len(free)]
            del self.state[r]
            self.gone.add(r)
            self.book.robot_left(r)

    def join(self) -> None:
        """A robot that left comes back to the pool (charged, undrained)."""
        if self.gone:
            r = sorted(self.gone)[0]
            self.gone.discard(r)
            self.state[r] = FREE
            self.book.robot_joined(r)

    def clear(self, i: int) -> None:
        """An operator clears a robot held out of service after a failed task."""
        held = sorted(self.book.holds)
        if held:
            robot = held[i % len(held)]
            holds = self.book.holds[robot]
            keep = {r for h in holds for r in h.resources}
            assert sorted(self.book.clear(robot, "test")) == sorted(keep)
            assert robot not in self.book.holds
            agents = {h.agent for h in holds}  # given back (and maybe released to the next agent)
            assert not [r for r, a in self.book.ledger.snapshot().items() if a in agents]

    def check(self) -> None:
        """One holder per resource: an agent out, or a failed task's agent until its robot is
        cleared (and then nobody else: no copy out needs what a hold keeps); every end once."""
        held = self.book.ledger.snapshot()
        kept = {r: h for hs in self.book.holds.values() for h in hs for r in h.resources}
        for r, aid in held.items():
            if r in kept:
                assert kept[r].agent == aid, (r, aid, kept[r])
                continue
            js = self.book.jobs[aid.split(":", 1)[0]]
            assert aid in js.out and r in js.agents[aid].resources
        assert set(kept) <= set(held)
        for a in self.out:
            if a not in self.recalled:
                assert not set(self.out[a].resources) & set(kept), (a, kept)
        assert self.book.in_service() == len(self.book.robots - set(self.book.holds))
        ends = [r["job"] for r in self.records if r["kind"] in ("job_done", "job_failed")]
        assert len(ends) == len(set(ends))
        for a, b in [(a, b) for a in self.out for b in self.out if a < b]:
            assert not set(self.out[a].resources) & set(self.out[b].resources) or \
                {a, b} & self.recalled, (a, b)


plans = st.lists(st.permutations(["T1", "T2", "T3", "T4", "T5"]).map(lambda p: tuple(p[:3])),
                 min_size=1, max_size=2)
edits = st.one_of(
    st.builds(lambda t: Edit("delete", t), st.sampled_from(["T1", "T2", "T3", "T4", "T5"])),
    st.builds(lambda t, a: Edit("move", t, after=a), st.sampled_from(["T1", "T2", "T3", "T4", "T5"]),
              st.sampled_from(["T1", "T2", "T3", "T4", "T5"])),
    st.builds(lambda a: Edit("insert", "X", after=a), st.sampled_from(["T1", "T2", "T3", "T4", "T5"])),
)
actions = st.lists(st.one_of(
    st.tuples(st.just("submit"), plans),
    st.tuples(st.just("step"), st.integers(1, 4)),
    st.tuples(st.just("start")),
    st.tuples(st.just("finish")),
    st.tuples(st.just("leave"), st.integers(0, 2)),
    st.tuples(st.just("join")),
    st.tuples(st.just("fail")),
    st.tuples(st.just("cancel"), st.integers(0, 20)),
    st.tuples(st.just("edit"), edits),
    st.tuples(st.just("lose"), st.integers(0, 2)),
    st.tuples(st.just("clear"), st.integers(0, 2)),
), max_size=25)


@settings(max_examples=500, deadline=None)
@given(st.integers(1, 3), actions, st.sampled_from(["hold", "hold", "release"]))
# T1 fails and keeps a; J1's T3 needs a and c: its T5 (c, e) must not take the hand-off spot c
# first (it would wait for T3, and T3 for c, for ever: seen in the warehouse when agents that
# needed a held resource stepped out of the queues)
@example(2, [("submit", [("T1", "T2", "T4")]), ("fail",), ("submit", [("T3", "T5", "T4")])], "hold")
# the robot waits for T1 after T3 was deleted and T3's agent, recalled, is still out when the
# robot is lost: T1's agent, not T3's, must book the next robot (found by this test in CI)
@example(1, [("submit", [("T2", "T3", "T1")]), ("step", 1), ("edit", Edit("delete", "T3")), ("lose", 0)], "hold")
def test_random_runs_keep_the_books_straight(robots, program, on_failure):
    play(robots, program, on_failure)


# Edits that put a task before an agent already holding what the task needs (found by the
# test above with new random draws, `--hypothesis-profile explore`): with one robot both waited
# for ever, until wound-wait recalled the younger holder and queued it again behind.
@pytest.mark.parametrize("program, wounded, first, ran", [
    # T5's agent holds the hand-off spot c when T3 (a, c) is moved before it
    ([("submit", [("T2", "T5", "T3")]), ("edit", Edit("move", "T3", after="T2"))],
     "J0:0:T5", "J0:0:T3", {("J0", 0): ["T2", "T3", "T5"]}),
    # J1's X agent holds x when X is inserted into the older J0, whose robot then waits for it
    ([("submit", [("T1", "T4", "T5")]), ("edit", Edit("insert", "X", after="T2")),
      ("submit", [("T2", "T3", "T4")]), ("edit", Edit("insert", "X", after="T1"))],
     "J1:0:X", "J0:0:X", {("J0", 0): ["T1", "X", "T4", "T5"], ("J1", 0): ["T2", "X", "T3", "T4"]}),
])
def test_an_edit_before_an_agent_holding_its_resource_recalls_that_agent(program, wounded, first, ran):
    w = play(1, program, "hold")
    recalls = [r for r in w.records if r["kind"] == "agent_recalled"]
    assert [(r["agent"], r["reason"].split()[0]) for r in recalls] == [(wounded, first)]
    assert w.ran == ran
    back = next(r for r in w.records if r["kind"] == "agent_returned" and r["agent"] == wounded)
    assert not back["ok"] and back["resources"]  # it came home unstarted and gave its resources back


def test_a_recalled_agent_that_had_started_runs_on_and_its_second_copy_is_dropped():
    # T2 has ended (its return still on the way) and T5's agent started on the robot (a booked
    # copy starts without a claim) when T3 is moved before T5: the recall is too late, T5 runs
    # to its end, then T3; the copy of T5 queued again is dropped, nothing runs twice
    w = play(1, [("submit", [("T2", "T5", "T3")]), ("finish",), ("start",),
                 ("edit", Edit("move", "T3", after="T2"))], "hold")
    assert [r["agent"] for r in w.records if r["kind"] == "agent_recalled"] == ["J0:0:T5"]
    assert w.ran == {("J0", 0): ["T2", "T5", "T3"]}
    assert w.plans_at_end["J0"] == [["T2", "T5", "T3"]]  # the robot's order is the order
    assert not any(r["kind"] == "agent_released" and r["agent"].startswith("J0:0:T5#") for r in w.records)


@pytest.mark.parametrize("elsewhere", [True, False])
def test_a_recalled_agent_re_run_after_its_robot_was_lost_hands_the_task_to_its_second_copy(elsewhere):
    # as above, but R1 is lost during T5 and T5 runs again: on another robot (an idempotent
    # task, or the operator's `clear --then rerun`) or on R1 put back at T5's start (`--then
    # restart`). The re-issued copy is recalled by id and never runs, so the copy queued again
    # re-runs T5 (booking the next robot, or on R1), logged as a re-run; then T3 runs there
    w = World(robots=2)
    w.book.submit([Job("J0", (("T2", "T5", "T3"),))])
    assert w.step(home=False) and w.start()
    robot = w.resident["J0:0:T5"]
    w.book.edit(Edit("move", "T3", after="T2"))
    assert w.step()  # T2 home: the robot's order (T2, T5, T3) is the order
    del w.resident["J0:0:T5"]  # lost mid-task: this run of T5 never ends
    js = w.book.jobs["J0"]
    if elsewhere:
        w.state[robot] = FREE
        w.progress.clear()
        del js.robot_of[0]
    w.book.reissue(js, js.agents["J0:0:T5"], f"robot {robot} lost during T5", serves_free=elsewhere, rerun=True)
    if elsewhere:
        w.state.pop(robot)  # it is out of the pool
        w.book.robot_left(robot)
    while w.step():
        w.check()
    assert w.ran[("J0", 0)] == ["T2", "T5", "T3"]  # T5's first run ended with its robot
    reruns = [(r["agent"], r["serves"]) for r in w.records if r["kind"] == "agent_released" and r.get("rerun")]
    assert reruns == [("J0:0:T5#2", "S1*" if elsewhere else "S^T5@J0.0")]
    starts = [r for r in w.records if r["kind"] == "agent_returned" and r["ok"]]
    assert [r["agent"] for r in starts] == ["J0:0:T2", "J0:0:T5#2", "J0:0:T3"]
    assert w.book.state_of("J0") == "done" and not w.out and w.book.ledger.snapshot() == {}


def play(robots, program, on_failure) -> World:
    """Run ``program`` on a World, drain it, and check what every run must keep."""
    w = World(robots, on_failure)
    submitted: list[str] = []
    edits_at: dict[str, int] = {}
    for act in program:
        if act[0] == "submit":
            jid = f"J{len(submitted)}"
            try:
                w.book.submit([Job(jid, tuple(act[1]))])
            except ConfigError as exc:
                assert "deleted by an edit" in str(exc)
                continue
            submitted.append(jid)
            edits_at[jid] = w.book.db.version
        elif act[0] == "step":
            for _ in range(act[1]):
                w.step()
        elif act[0] == "start":
            w.start()
        elif act[0] == "finish":
            w.step(home=False)
        elif act[0] == "leave":
            w.leave(act[1])
        elif act[0] == "join":
            w.join()
        elif act[0] == "fail":
            w.step(fail=True)
        elif act[0] == "cancel" and submitted:
            w.book.fail_job(submitted[act[1] % len(submitted)], "cancelled by the operator")
        elif act[0] == "edit":
            try:
                w.book.edit(act[1])
            except EditError:
                pass
        elif act[0] == "lose":
            w.lose(f"R{act[1] % robots + 1}")
        elif act[0] == "clear":
            w.clear(act[1])
        w.check()
    while w.gone:
        w.join()
    for _ in range(500):  # drain: every job ends (the operator clears robots held out of service)
        if not w.step():
            if not w.book.holds:
                break
            w.clear(0)
        w.check()
    assert not w.out and not w.homing and not w.book.queues, (w.out, w.book.waiting())
    ends = {r["job"]: r["kind"] for r in w.records if r["kind"] in ("job_done", "job_failed")}
    assert sorted(ends) == sorted(submitted)  # every job ended, once
    assert not w.book.jobs and set(w.book.ended) == set(submitted)  # all compacted
    assert w.book.ledger.snapshot() == {}
    for jid in submitted:
        if ends[jid] != "job_done":
            continue
        for s, plan in enumerate(w.plans_at_end[jid]):
            ran = w.ran.get((jid, s), [])
            assert len(ran) == len(set(ran))  # no task ran twice
            assert ran == plan  # the plan is what ran, in the order it ran
        if edits_at[jid] == w.book.db.version:  # no edit during its life: the edited plan ran
            job_edits = [e for _, e in w.book.db.edits]
            js_plans = [list(p) for p in w.plans_at_end[jid]]
            original = next(r["sequences"] for r in w.records if r["kind"] == "job_submitted" and r["job"] == jid)
            assert js_plans == [apply_edits(p, job_edits[len(job_edits):]) for p in original]
    return w


def test_a_zone_held_after_a_failure_keeps_its_place_in_line():
    w = World(robots=3)
    w.book.submit([Job("J0", (("T2",),))])
    assert w.step(fail=True)
    robot = w.taken_out[0]
    assert w.book.ledger.holder("b") == "J0:0:T2" and w.book.in_service() == 2
    # J1 needs b and comes first: it keeps one of the two slots, J2 takes the other, J3 waits
    w.book.submit([Job("J1", (("T2",),)), Job("J2", (("T4",),)), Job("J3", (("T5",),))])
    assert set(w.out) == {"J2:0:T4"} and w.book.waiting() == ["J1:0:T2", "J3:0:T5"]
    assert w.step()  # J2 ran: its slot goes to J3, J1 still waits for b
    assert set(w.out) == {"J3:0:T5"} and w.book.waiting() == ["J1:0:T2"]
    assert w.book.clear(robot, "operator") == ["b"]
    assert set(w.out) == {"J1:0:T2", "J3:0:T5"}  # b to the first in line; the robot counts again
    assert [r["robot"] for r in w.records if r["kind"] == "resources_cleared"] == [robot]


def test_a_job_naming_a_deleted_task_is_refused_not_rewritten():
    w = World()
    w.book.edit(Edit("delete", "T2"))
    with pytest.raises(ConfigError, match=r"jobs\.J1\.sequences\[0\]\[1\]: task T2 was deleted by an edit"):
        w.book.submit([Job("J0", (("T1", "T3"),)), Job("J1", (("T1", "T2", "T3"),))])
    assert not w.book.jobs  # the whole batch, not half of it
    w.book.edit(Edit("insert", "T2", after="T1"))
    assert w.book.submit([Job("J1", (("T1", "T2", "T3"),))]) == ["J1"]


def test_a_move_on_a_queued_job_repacks_it_from_its_new_first_task():
    w = World(robots=1)
    w.book.submit([Job("J0", (("T1", "T2", "T4"),)), Job("J1", (("T1", "T2", "T4"),))])
    w.book.edit(Edit("move", "T1", after="T4"))  # J0 has not started either: nothing is out yet
    # ... but J0's first agent went out at submission; J1 is queued and packed again
    j1 = w.book.jobs["J1"]
    heads = [j1.agents[a] for a in j1.pending if j1.agents[a].serves.free]
    assert [a.task_ids for a in heads] == [["T2"]]
    while w.step():
        pass
    assert w.ran[("J1", 0)] == ["T2", "T4", "T1"]
    assert {r["job"] for r in w.records if r["kind"] == "job_done"} == {"J0", "J1"}


def test_a_returning_agent_of_another_incarnation_or_epoch_is_refused():
    w = World()
    w.book.submit([Job("J0", (("T1",),))])
    agent = MobileAgent.from_bytes(w.out["J0:0:T1"].to_bytes(), site=w.site.prefix)
    agent.mode, agent.outcome = RETURNING, {"ok": True, "robot": "R1", "next": None}
    stale = MobileAgent.from_bytes(agent.to_bytes(), site=w.site.prefix)
    stale.inc = "other"
    with pytest.raises(AgentRejected, match="another distributor incarnation"):
        w.book.agent_returned(stale)
    stale.inc, stale.epoch = "inc1", 5
    with pytest.raises(AgentRejected, match="stale"):
        w.book.agent_returned(stale)
    with pytest.raises(AgentRejected, match="the book has no robot"):
        w.book.agent_returned(agent)  # no robot claimed it: no robot ran it
    w.book.claimed(w.book.jobs["J0"], agent, "R1")
    assert w.book.agent_returned(agent)
    assert not w.book.agent_returned(agent)  # compacted job: a retry is acked, nothing changes
    assert w.book.state_of("J0") == "done"
