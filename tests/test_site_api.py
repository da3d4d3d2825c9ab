"""The seam: the site state folded from records, the stream for late subscribers, and the
control facade on a real embedded site (every action acknowledged or refused with a reason)."""

from __future__ import annotations

import asyncio

import pytest

from teop_hw.sequence import Edit
from teop_hw.site_api import ControlError, SiteState, SiteStream, open_embedded, open_replay
from tests import waits
from tests.conftest import chain_site, kinds


def _records(t0: float = 1000.0) -> list[dict]:
    return [
        {"ts": t0, "kind": "robot_joined", "robot": "R1", "reason": "started"},
        {"ts": t0 + 0.1, "kind": "job_submitted", "job": "J1", "tasks": ["T1", "T2"], "sequences": [["T1", "T2"]]},
        {"ts": t0 + 0.2, "kind": "agent_released", "agent": "J1:0:T1", "job": "J1", "tasks": ["T1"],
         "resources": ["psi1"], "epoch": 0},
        {"ts": t0 + 0.3, "kind": "agent_hop", "agent": "J1:0:T1", "src": "jdist", "dst": "R1"},
        {"ts": t0 + 0.4, "kind": "task_start", "robot": "R1", "job": "J1", "task": "T1", "agent": "J1:0:T1",
         "resources": ["psi1"], "seq": 0},
    ]


def test_state_folds_records_into_robots_agents_jobs_and_the_ledger() -> None:
    site = chain_site(robots=2, jobs=1, tasks=2)
    state = SiteState.for_site(site)
    for rec in _records():
        state.apply(rec)
    assert state.robots["R1"].in_pool and state.robots["R1"].task == "T1"
    assert state.agents["J1:0:T1"].at == "R1" and state.agents["J1:0:T1"].resident
    assert state.held == {"psi1": "J1:0:T1"}
    assert state.jobs["J1"].status == "running" and state.jobs["J1"].progress == 0.0
    assert state.task_progress(state.robots["R1"], 1000.4 + site.tasks["T1"].duration_s / 2) == pytest.approx(0.5)
    state.apply({"ts": 1001.0, "kind": "task_end", "robot": "R1", "job": "J1", "task": "T1", "agent": "J1:0:T1",
                 "resources": ["psi1"], "seq": 0, "ok": True})
    state.apply({"ts": 1001.1, "kind": "agent_returned", "agent": "J1:0:T1", "job": "J1", "resources": ["psi1"]})
    assert state.held == {} and "J1:0:T1" not in state.agents and state.agents_returned == 1
    assert state.jobs["J1"].progress == 0.5
    assert [(b.robot, b.task, b.start, b.end) for b in state.bars] == [("R1", "T1", 1000.4, 1001.0)]
    state.apply({"ts": 1002.0, "kind": "robot_left", "robot": "R1", "reason": "battery"})
    assert not state.robots["R1"].in_pool and state.robots["R1"].left_reason == "battery"
    state.apply({"ts": 1002.1, "kind": "task_start", "robot": "R2"})  # malformed: kept, not folded
    assert state.events[-1]["robot"] == "R2" and state.robots["R2"].task is None


async def test_a_late_subscriber_gets_the_snapshot_then_every_later_record_once() -> None:
    site = chain_site(robots=2, jobs=1, tasks=2)
    stream = SiteStream(SiteState.for_site(site))
    recs = _records()
    for rec in recs[:3]:
        stream.push(rec)
    sub = stream.subscribe()
    assert "J1" in sub.snapshot.jobs and sub.snapshot.held == {"psi1": "J1:0:T1"}
    for rec in recs[3:]:
        stream.push({**rec, "id": f"x{rec['ts']}"})
        stream.push({**rec, "id": f"x{rec['ts']}"})  # the same record again (log/** and events/**)
    stream.close()
    got = [rec async for rec in sub]
    assert [r["kind"] for r in got] == ["agent_hop", "task_start"]
    assert stream.state.robots["R1"].task == "T1" and sub.snapshot.robots["R1"].task is None


async def test_embedded_control_submit_drain_resume_edit_and_refusals(tmp_path) -> None:
    site = chain_site(robots=2, jobs=1, tasks=3, seconds=0.05)
    async with open_embedded(site, events_path=tmp_path / "e.jsonl", time_scale=1.0) as (control, run):
        sub = control.events.subscribe()
        assert set(sub.snapshot.robots) == {"R1", "R2"}
        accepted = await control.submit([{"id": "extra", "sequences": [["T1", "T2", "T3"]]}])
        assert accepted == ["extra"]
        assert await run.log.wait_finished({"J1", "extra"}, timeout=30)
        with pytest.raises(ControlError, match="unknown task 'nope'"):
            await control.submit([{"id": "bad", "sequences": [["T1", "nope"]]}])
        with pytest.raises(ControlError, match="unknown robot 'R9'"):
            await control.drain("R9")
        with pytest.raises(ControlError, match="cannot follow itself"):
            await control.edit(Edit("insert", "T2", after="T2"))
        with pytest.raises(ControlError, match="unknown task 'nope'"):
            await control.edit(Edit("delete", "nope"))
        applied = await control.drain("R2")
        assert "R2" in applied or "drain" in applied
        await waits.until(lambda: not control.events.state.robots["R2"].in_pool, 10.0, "R2 out of the pool")
        await control.resume("R2")
        await waits.until(lambda: control.events.state.robots["R2"].in_pool, 10.0, "R2 back in the pool")
        version = await control.edit(Edit("move", "T3", after="T1"))
        assert version >= 1
        status = await control.status()
        assert sorted(status["robots"]) == ["R1", "R2"]
        sub.close()
    left = kinds(run.log.records, "robot_left")
    assert [r["robot"] for r in left] == ["R2"]
    assert any(r["robot"] == "R2" for r in kinds(run.log.records, "robot_joined") if r["reason"] != "started")


def test_replay_is_read_only_and_names_the_file(tmp_path) -> None:
    site = chain_site(robots=2, jobs=1, tasks=2)
    log = tmp_path / "run.jsonl"
    import json

    log.write_text("".join(json.dumps(r) + "\n" for r in _records()))
    control = open_replay(site, log)
    assert control.events.state.robots["R1"].task == "T1"
    with pytest.raises(ControlError, match="read-only"):
        asyncio.run(control.drain("R1"))
    with pytest.raises(Exception, match="no such file"):
        open_replay(site, tmp_path / "missing.jsonl")
