"""Algorithm 1's packing (cases A, B, C) and the resource ledger."""

from __future__ import annotations

import pytest

from teop_hw.config import site_from_dict
from teop_hw.ledger import ResourceLedger
from teop_hw.model import FREE, Job, RobotState
from teop_hw.packing import group_shared, pack_job


def _site(task_resources: dict[str, list[str]]):
    resources = sorted({r for rs in task_resources.values() for r in rs})
    return site_from_dict({
        "site": {"name": "p"},
        "distributor": {"neighbours": ["R1"]},
        "resources": [{"id": r} for r in resources],
        "tasks": [{"id": t, "resources": rs, "duration_s": 1, "program": [{"op": "sort"}]}
                  for t, rs in task_resources.items()],
        "nodes": [{"id": "R1", "kind": "robot", "driver": "timed", "neighbours": ["X"]},
                  {"id": "X", "kind": "relay", "neighbours": ["R1"]}],
    })


def test_case_a_one_agent_per_task_with_chained_states():
    site = _site({"T1": ["a"], "T2": ["b"], "T3": ["c"]})
    agents = pack_job(Job("J", (("T1", "T2", "T3"),)), site.tasks, site.prefix)
    assert [a.task_ids for a in agents] == [["T1"], ["T2"], ["T3"]]
    assert agents[0].serves == FREE
    assert agents[0].sets == RobotState("J", 0, "T2") == agents[1].serves
    assert agents[1].sets == RobotState("J", 0, "T3") == agents[2].serves
    assert agents[2].sets == FREE
    assert [a.resources for a in agents] == [["a"], ["b"], ["c"]]


def test_case_b_independent_sequences_each_start_free():
    site = _site({"T1": ["a"], "T2": ["b"], "T3": ["c"], "T4": ["d"], "T5": ["e"]})
    agents = pack_job(Job("J", (("T1", "T2", "T3"), ("T4", "T5"))), site.tasks, site.prefix)
    heads = [a for a in agents if a.serves == FREE]
    assert sorted(a.task_ids[0] for a in heads) == ["T1", "T4"]
    t5 = next(a for a in agents if a.task_ids == ["T5"])
    assert t5.serves == RobotState("J", 1, "T5") and t5.sets == FREE
    assert {a.seq for a in agents if a.task_ids[0] in ("T4", "T5")} == {1}


def test_case_c_tasks_sharing_resources_go_in_one_agent():
    site = _site({"T1": ["a"], "T2": ["a"], "T3": ["b"]})
    agents = pack_job(Job("J", (("T1", "T2", "T3"),)), site.tasks, site.prefix)
    assert [a.task_ids for a in agents] == [["T1", "T2"], ["T3"]]
    assert agents[0].serves == FREE and agents[0].sets == RobotState("J", 0, "T3")


def test_case_c_reduction_when_resource_sets_intersect():
    # T1 {a,b}, T2 {c}, T3 {b}: T1 and T3 share b, so T1..T3 run on one robot in one agent.
    site = _site({"T1": ["a", "b"], "T2": ["c"], "T3": ["b"], "T4": ["d"]})
    assert group_shared(["T1", "T2", "T3", "T4"], site.tasks) == [["T1", "T2", "T3"], ["T4"]]
    agents = pack_job(Job("J", (("T1", "T2", "T3", "T4"),)), site.tasks, site.prefix)
    assert agents[0].resources == ["a", "b", "c"]


def test_overlapping_spans_merge_transitively():
    site = _site({"T1": ["a"], "T2": ["b"], "T3": ["a", "c"], "T4": ["c"], "T5": ["d"]})
    assert group_shared(["T1", "T2", "T3", "T4", "T5"], site.tasks) == [
        ["T1", "T2", "T3", "T4"], ["T5"]]


def test_ledger_one_holder_per_resource():
    ledger = ResourceLedger()
    ledger.acquire("mu1", ["a", "b"])
    with pytest.raises(RuntimeError):
        ledger.acquire("mu2", ["b"])
    assert ledger.holder("b") == "mu1"
    assert sorted(ledger.release("mu1")) == ["a", "b"]
    ledger.acquire("mu2", ["b"])
    assert ledger.snapshot() == {"b": "mu2"}
