"""A host frozen (SIGSTOP) across a hand-over and past the ack timeout, then resumed.

The first agent's first hand-over goes to the frozen host, so its outcome is unknown to
the sender for as long as the pause lasts: nothing may run twice, the checker stays clean
and, as nothing was lost for good, every job is done.
"""

from __future__ import annotations

import time
from collections import Counter

import pytest

from .harness import CONFIGS, FaultSite, Nemesis, judge

JOBS = [f"J-{i}" for i in range(1, 5)]


def _sleep_until(ts: float) -> None:
    time.sleep(max(0.0, ts - time.time()))  # the fault's schedule


def _pause_across_first_release(fs: FaultSite, node: str, seconds_after_release: float, bound_s: float):
    """Freeze ``node``'s host before the jobs arrive; thaw it ``seconds_after_release``
    after the first ``agent_released``. Returns the submit result."""
    nem = Nemesis(fs)
    proc = fs.hosts[node]
    nem.stop(proc)
    sub = fs.submit(fs.jobs_file(len(JOBS)), timeout_s=bound_s)
    first = fs.wait_event(lambda r: r.get("kind") == "agent_released", 20, what="first agent_released")
    _sleep_until(float(first["ts"]) + seconds_after_release)
    nem.cont(proc)
    return fs.submit_result(sub, bound_s + 5)


def _assert_nothing_ran_twice(records):
    starts = Counter((r["job"], r["task"]) for r in records if r["kind"] == "task_start")
    twice = {k: n for k, n in starts.items() if n > 1}
    assert not twice, f"tasks started more than once after a pause (nothing was lost): {twice}"


@pytest.mark.parametrize("past_s", [1.0, 3.0, pytest.param(10.0, marks=[pytest.mark.slow, pytest.mark.full_length])],
                         ids=["1s", "3s", "10s"])
def test_robot_host_paused_past_the_ack_timeout_runs_nothing_twice(make_site, past_s):
    fs = make_site(CONFIGS / "fault-chain2.toml").start()
    ack = fs.site.migration.ack_timeout_s
    res = _pause_across_first_release(fs, "R1", ack + past_s, bound_s=20 + past_s)
    v = judge(fs, JOBS, res)
    _assert_nothing_ran_twice(v.records)
    assert v.done == JOBS, f"no host was lost, yet jobs failed: {v.failed}"


@pytest.mark.parametrize("where_", ["loopback", pytest.param("netns", marks=pytest.mark.slow)])
def test_relay_host_paused_right_after_the_first_release(make_site, where_):
    """Issue 7, point 6: the relay frozen 2.5 s from the first release made order-1 run
    three times at once while ``teop submit --wait`` returned 0."""
    fs = make_site(CONFIGS / "fault-chain4.toml", where=where_).start(own=["X1"])
    jobs = [f"J-{i}" for i in range(1, 9)]
    nem = Nemesis(fs)
    relay = fs.hosts["X1"]
    nem.stop(relay)
    sub = fs.submit(fs.jobs_file(len(jobs)), timeout_s=25)
    first = fs.wait_event(lambda r: r.get("kind") == "agent_released", 20, what="first agent_released")
    _sleep_until(float(first["ts"]) + 2.5)
    nem.cont(relay)
    res = fs.submit_result(sub, 30)
    v = judge(fs, jobs, res)
    _assert_nothing_ran_twice(v.records)
    assert v.done == jobs, f"no host was lost, yet jobs failed: {v.failed}"


@pytest.mark.parametrize("frozen_s", [pytest.param(4.0, marks=[pytest.mark.slow, pytest.mark.full_length]), 8.0,
                                      pytest.param(20.0, marks=[pytest.mark.slow, pytest.mark.full_length])],
                         ids=["4s", "8s", "20s"])
def test_robot_host_frozen_mid_task_holds_its_ground_and_carries_on(make_site, frozen_s):
    """R1 frozen (SIGSTOP) during T2 for 4, 8 or 20 s, past lease + safety delay, then thawed:
    J_Dist declares it lost but keeps its zone held (it still stands there), R1 comes back
    before anyone cleared it and finishes T2 itself: every job done, none failed, nothing
    re-run, no task started in R1's zone while it stood there, and R1 moves again within 1 s
    of waking."""
    fs = make_site(CONFIGS / "fault-chain4.toml").start(own=["X1", "R1"])
    jobs = [f"J-{i}" for i in range(1, 9)]
    m = fs.site.migration
    sub = fs.submit(fs.jobs_file(len(jobs)), timeout_s=25 + frozen_s)
    hit = fs.wait_event(lambda r: r.get("kind") == "task_start" and r.get("robot") == "R1"
                        and r.get("task") == "T2", 20, what="T2 starting on R1")
    time.sleep(0.1)  # the fault's moment: 0.1 s into the task
    nem = Nemesis(fs)
    t_stop = nem.stop(fs.hosts["R1"])
    time.sleep(frozen_s)  # the fault's length
    t_cont = nem.cont(fs.hosts["R1"])
    v = judge(fs, jobs, fs.submit_result(sub, 30 + frozen_s))
    assert v.done == jobs, f"R1 came back; no job may fail: {v.failed}"
    _assert_nothing_ran_twice(v.records)
    assert not [r for r in v.records if r["kind"] == "task_start" and r.get("rerun")]
    if frozen_s > m.lease_s + m.safety_delay_s:
        (held,) = [r for r in v.records if r["kind"] == "resources_held" and r.get("cause") == "lost"]
        assert held["robot"] == "R1" and held["job"] == hit["job"]
        (back,) = [r for r in v.records if r["kind"] == "robot_resumed"]
        zones = set(held["resources"])
        intruders = [r for r in v.records if r["kind"] == "task_start" and r["robot"] != "R1"
                     and t_stop < float(r["ts"]) < float(back["ts"]) and zones & set(r["resources"])]
        assert not intruders, f"a task started in {sorted(zones)} while R1 stood there: {intruders}"
        end = next(r for r in v.records if r["kind"] == "task_end" and r["robot"] == "R1"
                   and r["job"] == hit["job"] and r["task"] == "T2")
        assert end["ok"] and float(end["ts"]) > t_cont, end
        print(f"\nfrozen {frozen_s:g} s: lost after {float(held['ts']) - t_stop:.2f} s, resumed "
              f"{float(back['ts']) - t_cont:.2f} s after SIGCONT")
        assert float(back["ts"]) - t_cont < 1.0, "R1 must move again within 1 s of waking"
