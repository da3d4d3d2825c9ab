"""The job book's parts on their own: the typed task outcome (same bytes as the dict it stands
for), the standing orders, the edit checks, and the idempotent submit over a real Zenoh session."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import pytest

from teop_hw import protocol as wire
from teop_hw.agent import MobileAgent
from teop_hw.config import load_site
from teop_hw.distributor import JobDistributor
from teop_hw.edit_check import validate_edit
from teop_hw.errors import AgentRejected, MigrationError
from teop_hw.gen import write_ring
from teop_hw.jobbook_state import JobState, SeqPlan, submission_digest
from teop_hw.model import Job
from teop_hw.packing import pack_job
from teop_hw.runner import SiteRun
from teop_hw.sequence import Edit, EditError
from teop_hw.standing_orders import StandingOrders
from teop_hw.state_store import StateStore
from teop_hw.transport import Transport

# The outcomes hosts write (host.py commence_execution / update_state, agent.py's recall), key
# order included: a typed outcome must encode to exactly these bytes.
OUTCOMES = [
    {"ok": True, "robot": "R1", "next": "T3", "stdb_version": 2, "now": ["T1", "T2", "T3"]},
    {"ok": True, "robot": "R1", "next": None, "stdb_version": 0, "now": []},
    {"ok": True, "robot": "R2"},
    {"ok": False, "robot": "R1", "task": "T2", "reason": "motor A stalled"},
    {"ok": False, "fenced": True, "robot": "R1", "task": "T2", "reason": "fenced: lease ran out"},
    {"ok": False, "reason": "recalled by the distributor", "cancelled": True},
]


@pytest.mark.parametrize("outcome", OUTCOMES)
def test_a_typed_outcome_encodes_to_the_bytes_of_todays_dict(outcome: dict, tmp_path: Path) -> None:
    typed = wire.outcome_of(outcome)
    assert wire.encode(typed) == wire.encode(outcome)
    assert msgspec.to_builtins(typed) == outcome
    # and inside an agent on the wire: what travels decodes to the same typed outcome
    site = load_site(write_ring(tmp_path / "ring.toml", 10, jobs=1, tasks=1, duration_s=0.01))
    agent = pack_job(Job("J1", (("T1",),)), site.tasks, site.prefix)[0]
    agent.outcome = outcome
    back = MobileAgent.from_bytes(agent.to_bytes(), site=site.prefix)
    assert wire.outcome_of(back.outcome) == typed and back.outcome == outcome


def test_absent_next_differs_from_a_null_next_and_a_bad_field_is_one_line() -> None:
    assert wire.outcome_of({"ok": True, "robot": "R1"}).next is msgspec.UNSET
    assert wire.outcome_of({"ok": True, "robot": "R1", "next": None}).next is None
    assert wire.outcome_of(None) == wire.TaskOutcome(ok=False)
    with pytest.raises(AgentRejected, match=r"malformed agent outcome: .*stdb_version") as err:
        wire.outcome_of({"ok": True, "robot": "R1", "stdb_version": "two"})
    assert "\n" not in str(err.value)


def test_standing_orders_keep_a_cancel_while_a_robot_may_still_be_booked_for_it() -> None:
    orders = StandingOrders()
    orders.cancel("J1")
    orders.recall("J1:0:T2")
    orders.fence("J1:0:T1", "inc1", 2)
    orders.fence("J1:0:T1", "inc1", 1)  # a lower epoch never lowers a fence
    assert orders.version == 4 and orders.fenced == {("J1:0:T1", "inc1"): 2}
    state = orders.state("inc1", running=["J1"])
    assert (state.cancelled, state.recalled, state.fenced) == (["J1"], ["J1:0:T2"], [("J1:0:T1", "inc1", 2)])
    assert orders.state("inc1", running=[]).recalled == []  # an ended job's recalls say nothing
    orders.forget("J1", ["J1:0:T1", "J1:0:T2"], booked=["R1"])
    assert orders.recalled == set() and orders.cancelled == {"J1"}  # R1 may still wait for J1
    orders.robot_seen("R1", "J1")
    assert orders.cancelled == {"J1"}
    orders.robot_seen("R1", None)  # R1 is free now: the cancel can go
    assert orders.cancelled == set() and orders.cancel_waits == {}
    again = StandingOrders.from_json(json.loads(json.dumps(orders.to_json())))
    assert again.fenced == orders.fenced and again.version == orders.version + 1  # new to hosts


def test_fences_are_bounded_oldest_first() -> None:
    orders = StandingOrders(limit=3)
    for i in range(5):
        orders.fence(f"a{i}", "inc", 1)
    assert [a for a, _ in orders.fenced] == ["a2", "a3", "a4"]


def test_an_edit_that_would_break_a_running_job_is_refused_by_the_pure_check(tmp_path: Path) -> None:
    site = load_site(write_ring(tmp_path / "ring.toml", 10, jobs=1, tasks=3, duration_s=0.01))
    seq = list(site.jobs[0].sequences[0])
    js = JobState(Job("J1", (tuple(seq),)), 0, [SeqPlan(list(seq), {t: float(i) for i, t in enumerate(seq)})])
    with pytest.raises(EditError, match="cyclic"):
        validate_edit(Edit("insert", seq[0], after=seq[1]), site.tasks, [js], site.resources, frozenset())
    with pytest.raises(EditError, match="unknown task"):
        validate_edit(Edit("delete", "nope"), site.tasks, [js], site.resources, frozenset())
    assert validate_edit(Edit("delete", seq[1]), site.tasks, [js], site.resources, frozenset()) is None


def test_the_digest_is_the_submitted_content() -> None:
    assert submission_digest(Job("a", (("T1", "T2"),))) == submission_digest(Job("b", (("T1", "T2"),)))
    assert submission_digest(Job("a", (("T1", "T2"),))) != submission_digest(Job("a", (("T2", "T1"),)))


async def test_a_retried_submit_is_acked_and_a_different_one_under_its_id_refused(tmp_path: Path) -> None:
    site = load_site(write_ring(tmp_path / "ring.toml", 10, jobs=1, tasks=2, duration_s=0.01))
    tasks = sorted(site.tasks)
    first = {"source": "retry-test", "jobs": [{"id": "x1", "sequences": [tasks[:2]]}]}
    other = {"source": "retry-test", "jobs": [{"id": "x1", "sequences": [tasks[1::-1]]}]}
    async with SiteRun(site, events_path=tmp_path / "ev.jsonl") as run:
        assert run.log is not None and run.distributor is not None
        client = await Transport.open(site.prefix, connect=[run.endpoint])
        try:
            key = client.key(wire.JDIST_SUBMIT)

            async def submit(body: dict) -> dict:
                return json.loads(await client.request(key, json.dumps(body).encode(), timeout=5.0))

            assert await submit(first) == {"accepted": ["x1"]}
            assert await submit(first) == {"accepted": ["x1"]}  # a retry after an unknown outcome
            with pytest.raises(MigrationError, match="duplicate job id"):
                await submit(other)
            assert await run.log.wait_finished({"x1"}, timeout=30)
            assert await submit(first) == {"accepted": ["x1"]}  # ended and compacted: still the same one
            with pytest.raises(MigrationError, match="duplicate job id"):
                await submit(other)
            # a batch with the repeat and a new job: both acked, the new one taken once
            batch = {"source": "retry-test", "jobs": first["jobs"] + [{"id": "x2", "sequences": [tasks[:2]]}]}
            assert await submit(batch) == {"accepted": ["x1", "x2"]}
            assert await run.log.wait_finished({"x2"}, timeout=30)
        finally:
            await client.close()
    submitted = [r["job"] for r in run.log.records if r["kind"] == "job_submitted"]
    assert submitted == ["x1", "x2"]  # each job once, however often it was sent


async def test_a_restarted_distributor_still_knows_a_repeat_from_its_state_file(tmp_path: Path) -> None:
    site = load_site(write_ring(tmp_path / "ring.toml", 10, jobs=1, tasks=2, duration_s=0.01))
    running, ended = Job("r1", (("T1", "T2"),)), Job("e1", (("T1", "T2"),))
    async with SiteRun(site, events_path=tmp_path / "ev.jsonl") as run:
        assert run.log is not None and run.distributor is not None
        jd = run.distributor
        jd.store = StateStore(tmp_path / "jd.state")
        assert jd.submit([ended]) == ["e1"]
        assert await run.log.wait_finished({"e1"}, timeout=30)
        jd.book.pause(True)  # r1 stays in the book, not yet released
        assert jd.submit([running]) == ["r1"]
        again = JobDistributor(site, jd.transport)
        assert StateStore(tmp_path / "jd.state").load(again) and again.restored
        assert "e1" in again.book.ended and "r1" in again.book.jobs
        for job in (running, ended):
            assert again.book.repeats(job)
            assert not again.book.repeats(Job(job.id, (("T2", "T1"),)))
