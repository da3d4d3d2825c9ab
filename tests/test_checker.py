"""`teop check`: a clean log passes; each planted violation is caught; a log that proves
nothing is refused with exit 2 and one line.

Most logs here are written by hand with :class:`Log` so each test plants exactly one fault;
one comes from a real run, and hypothesis builds correct pipelines to mutate.
"""

from __future__ import annotations

import asyncio
import json
import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teop_hw.checker import _SCHEMA, check_file, check_records
from teop_hw.runner import run_site

from .conftest import chain_site


class Log:
    """A hand-written event log: every call appends records like the real components do."""

    def __init__(self) -> None:
        self.recs: list[dict[str, Any]] = []
        self.t = 0.0

    def add(self, kind: str, ts: float | None = None, **fields: Any) -> dict[str, Any]:
        rec = {"ts": self.t if ts is None else ts, "kind": kind, **fields,
               "id": f"test/0/{len(self.recs) + 1}"}
        self.recs.append(rec)
        return rec

    def at(self, t: float) -> "Log":
        self.t = t
        return self

    def job(self, job: str, *seqs: list[str]) -> None:
        self.add("job_submitted", job=job, tasks=[t for s in seqs for t in s], sequences=list(seqs))

    def release(self, agent: str, resources: list[str], epoch: int = 0, **extra: Any) -> None:
        self.add("agent_released", agent=agent, job=agent.split(":")[0], tasks=[], resources=resources,
                 epoch=epoch, **extra)

    def ret(self, agent: str, resources: list[str], ok: bool = True, ts: float | None = None) -> None:
        self.add("agent_returned", ts=ts, agent=agent, job=agent.split(":")[0], resources=resources, ok=ok)

    def task(self, robot: str, job: str, task: str, res: list[str], start: float, end: float | None,
             *, ok: bool = True, seq: int = 0, agent: str | None = None, epoch: int = 0,
             rerun: bool = False, release: bool = True) -> str:
        """One task on ``robot``: its agent released just before, returned just after."""
        agent = agent or f"{job}:{seq}:{task}"
        if release:
            self.release(agent, res, epoch=epoch, ts=start - 0.05)
        fields = dict(robot=robot, job=job, task=task, agent=agent, resources=res, seq=seq, epoch=epoch)
        if rerun:
            fields["rerun"] = True
        self.add("task_start", ts=start, **fields)
        if end is not None:
            self.add("task_end", ts=end, **fields, ok=ok)
            if release and ok:  # a failed attempt's agent returns with its job's failure
                self.ret(agent, res, ts=end + 0.01)
        return agent

    def write(self, path: Path) -> Path:
        path.write_text("".join(json.dumps(r) + "\n" for r in self.recs))
        return path


def _violations(recs: list[dict[str, Any]], *, tolerance_s: float = 0.0) -> list[str]:
    return check_records([dict(r) for r in recs], tolerance_s=tolerance_s).violations


def _only(violations: list[str], invariant: int) -> None:
    assert violations, "nothing caught"
    assert all(v.startswith(f"invariant {invariant} ") for v in violations), violations


def _cli(path: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teop_hw", "check", str(path), *extra],
                          capture_output=True, text=True, timeout=60)


def two_jobs_pipelined() -> Log:
    """J1 and J2 of T1 (psi1), T2 (psi2) on R1 and R2: a correct pipeline."""
    log = Log()
    log.job("J1", ["T1", "T2"])
    log.job("J2", ["T1", "T2"])
    log.task("R1", "J1", "T1", ["psi1"], 1.0, 2.0)
    log.task("R1", "J1", "T2", ["psi2"], 2.1, 3.0)
    log.task("R2", "J2", "T1", ["psi1"], 2.2, 3.1)
    log.task("R2", "J2", "T2", ["psi2"], 3.2, 4.0)
    log.add("job_done", ts=3.5, job="J1")
    log.add("job_done", ts=4.5, job="J2")
    return log


# -- clean logs ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def run_log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("log") / "clean.jsonl"
    site = chain_site(robots=2, jobs=3, tasks=3, seconds=0.05)
    res = asyncio.run(run_site(site, events_path=path))
    assert res.report.ok, res.report.violations
    return path


def test_a_real_run_passes(run_log):
    assert check_file(run_log).ok
    out = _cli(run_log)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "ok (3 jobs, 9 tasks" in out.stdout


def test_a_hand_written_pipeline_passes():
    assert _violations(two_jobs_pipelined().recs) == []


# -- invariants 1-6 -------------------------------------------------------------------------------------
def test_resource_overlap_is_caught():
    log = two_jobs_pipelined()
    start = next(r for r in log.recs if r["kind"] == "task_start" and r["job"] == "J2" and r["task"] == "T1")
    start["ts"] = 1.9  # J2's T1 takes psi1 while J1's T1 still holds it
    v = _violations(log.recs)
    assert any(x.startswith("invariant 1 (mutual exclusion): psi1 held by R1") for x in v), v


def test_robot_running_two_tasks_at_once_is_caught():
    log = Log()
    log.job("J1", ["T1", "T2"])
    log.task("R1", "J1", "T1", ["psi1"], 1.0, 2.0)
    log.task("R1", "J1", "T2", ["psi2"], 1.5, 3.0)
    log.add("job_done", ts=3.5, job="J1")
    v = _violations(log.recs)
    assert any(x.startswith("invariant 2") for x in v)
    assert any(x.startswith("invariant 3") and "before T1 ended" in x for x in v)


def test_sequence_on_two_robots_is_caught():
    log = Log()
    log.job("J1", ["T1", "T2"])
    log.task("R1", "J1", "T1", ["psi1"], 1.0, 2.0)
    log.task("R2", "J1", "T2", ["psi2"], 2.1, 3.0)
    log.add("job_done", ts=3.5, job="J1")
    _only(_violations(log.recs), 3)
    assert "stays on one robot" in _violations(log.recs)[0]


def test_task_run_twice_is_caught():
    log = two_jobs_pipelined()
    log.task("R2", "J2", "T2", ["psi2"], 5.0, 5.5)
    v = _violations(log.recs)
    assert any("invariant 4" in x and "ran 2 times" in x for x in v)
    assert any("invariant 4" in x and "without being logged as a re-run" in x for x in v)


def test_lost_job_and_missing_task_are_caught(tmp_path):
    log = two_jobs_pipelined()
    log.recs = [r for r in log.recs if not (r["kind"] == "job_done" and r["job"] == "J2")]
    out = _cli(log.write(tmp_path / "bad.jsonl"))
    assert out.returncode == 1
    assert "invariant 5 (nothing lost): job J2 was submitted and never ended" in out.stdout
    log = two_jobs_pipelined()
    log.recs = [r for r in log.recs if not (r.get("job") == "J1" and r.get("task") == "T2")]
    v = _violations(log.recs)
    assert any("invariant 4" in x and "task T2 never ran" in x for x in v)


def test_physical_breach_is_caught():
    log = two_jobs_pipelined()
    log.add("collision", ts=2.5, robots=["R1", "R2"], zone="rack", sim_time_s=12.0)
    _only(_violations(log.recs), 6)


# -- invariant 7: job binding ----------------------------------------------------------------------------
def test_a_robot_interleaving_two_jobs_is_caught(tmp_path):
    """R1 runs J1.T1, J2.T1, J1.T2, J2.T2: no overlap, order kept, ledger clean, yet wrong."""
    log = Log()
    log.job("J1", ["T1", "T2"])
    log.job("J2", ["T1", "T2"])
    log.task("R1", "J1", "T1", ["psi1"], 1.0, 2.0)
    log.task("R1", "J2", "T1", ["psi1"], 2.2, 3.0)
    log.task("R1", "J1", "T2", ["psi2"], 3.2, 4.0)
    log.task("R1", "J2", "T2", ["psi2"], 4.2, 5.0)
    log.add("job_done", ts=4.1, job="J1")
    log.add("job_done", ts=5.1, job="J2")
    v = _violations(log.recs)
    _only(v, 7)
    assert "R1 starts T1 of J2 while booked for sequence 0 of J1" in v[0]
    out = _cli(log.write(tmp_path / "bound.jsonl"))
    assert out.returncode == 1 and "invariant 7 (job binding)" in out.stdout


def test_a_robot_is_free_after_its_sequence_a_failure_or_its_loss():
    log = Log()
    log.job("J1", ["T1", "T2"])
    log.job("J2", ["T1"])
    log.job("J3", ["T1"])
    log.task("R1", "J1", "T1", ["psi1"], 1.0, 2.0, ok=False)  # failed: J1 fails, R1 is free
    log.add("job_failed", ts=2.05, job="J1", reason="T1 failed")
    log.ret("J1:0:T1", ["psi1"], ok=False, ts=2.06)
    log.task("R1", "J2", "T1", ["psi1"], 2.2, 3.0)
    log.add("job_done", ts=3.1, job="J2")
    log.task("R1", "J3", "T1", ["psi1"], 3.2, 4.0)  # J2's sequence ended with its last task
    log.add("job_done", ts=4.1, job="J3")
    assert _violations(log.recs) == []


def test_independent_sequences_of_one_job_book_two_robots():
    log = Log()
    log.job("J1", ["T1", "T2"], ["T3"])
    log.task("R1", "J1", "T1", ["a"], 1.0, 2.0)
    log.task("R1", "J1", "T3", ["c"], 2.1, 2.5, seq=1)  # R1 is booked for sequence 0
    log.task("R1", "J1", "T2", ["b"], 2.6, 3.0)
    log.add("job_done", ts=3.1, job="J1")
    _only(_violations(log.recs), 7)


def test_an_edit_that_shortens_a_sequence_frees_its_robot():
    log = Log()
    log.job("J1", ["T1", "T2"])
    log.job("J2", ["T1"])
    log.task("R1", "J1", "T1", ["psi1"], 1.0, 2.0)
    log.add("job_replanned", ts=2.1, job="J1", sequences=[["T1"]], version=1)  # T2 deleted
    log.add("job_done", ts=2.2, job="J1")
    log.task("R1", "J2", "T1", ["psi1"], 2.3, 3.0)
    log.add("job_done", ts=3.1, job="J2")
    assert _violations(log.recs) == []


# -- invariant 8: ledger custody ---------------------------------------------------------------------------
def test_a_resource_released_to_two_agents_is_caught():
    log = Log()
    log.job("J1", ["T1"])
    log.job("J2", ["T1"])
    log.release("J1:0:T1", ["psi1"], ts=0.9)
    log.release("J2:0:T1", ["psi1"], ts=0.95)  # before J1's agent came back
    log.task("R1", "J1", "T1", ["psi1"], 1.0, 2.0, release=False)
    log.ret("J1:0:T1", ["psi1"], ts=2.01)
    log.task("R2", "J2", "T1", ["psi1"], 2.1, 3.0, release=False)
    log.ret("J2:0:T1", ["psi1"], ts=3.01)
    log.add("job_done", ts=2.05, job="J1")
    log.add("job_done", ts=3.05, job="J2")
    v = _violations(log.recs)
    _only(v, 8)
    assert "psi1 released to J2:0:T1 while J1:0:T1" in v[0]


def test_mid_task_release_and_fencing_hand_a_resource_on():
    log = Log()
    log.job("J1", ["T1"])
    log.job("J2", ["T1"])
    log.job("J3", ["T1"])
    log.release("J1:0:T1", ["psi1", "spot"], ts=0.9)
    log.add("task_start", ts=1.0, robot="R1", job="J1", task="T1", agent="J1:0:T1",
            resources=["psi1", "spot"], seq=0, epoch=0)
    log.add("resource_released", ts=1.5, agent="J1:0:T1", job="J1", robot="R1", resources=["spot"])
    log.release("J2:0:T1", ["spot"], ts=1.6)  # the hand-off spot, left mid-task
    log.add("task_start", ts=1.7, robot="R2", job="J2", task="T1", agent="J2:0:T1", resources=["spot"],
            seq=0, epoch=0)
    log.add("task_end", ts=2.0, robot="R1", job="J1", task="T1", agent="J1:0:T1",
            resources=["psi1", "spot"], seq=0, epoch=0, ok=True)
    log.ret("J1:0:T1", ["psi1"], ts=2.01)
    log.add("task_end", ts=2.2, robot="R2", job="J2", task="T1", agent="J2:0:T1", resources=["spot"],
            seq=0, epoch=0, ok=True)
    log.ret("J2:0:T1", ["spot"], ts=2.21)
    # J3's agent is lost with its robot R3: fenced, its psi1 goes on to the re-issued copy
    log.release("J3:0:T1", ["psi1"], ts=2.3)
    log.add("task_start", ts=2.4, robot="R3", job="J3", task="T1", agent="J3:0:T1", resources=["psi1"],
            seq=0, epoch=0)
    # psi1 is a data lock (physical = false): nobody stands in it, so it goes on at once
    log.add("robot_lost", ts=5.0, robot="R3", reason="no lease renewal", agent="J3:0:T1", data_locks=["psi1"])
    log.add("agent_fenced", ts=5.0, agent="J3:0:T1", job="J3", epoch=0, resources=["psi1"], reason="lost")
    log.release("J3:0:T1", ["psi1"], epoch=1, ts=5.01, reissued=True, rerun=True)
    log.add("task_start", ts=5.2, robot="R1", job="J3", task="T1", agent="J3:0:T1", resources=["psi1"],
            seq=0, epoch=1, rerun=True)
    log.add("task_end", ts=5.6, robot="R1", job="J3", task="T1", agent="J3:0:T1", resources=["psi1"],
            seq=0, epoch=1, rerun=True, ok=True)
    log.ret("J3:0:T1", ["psi1"], ts=5.61)
    for job, ts in (("J1", 2.05), ("J2", 2.25), ("J3", 5.7)):
        log.add("job_done", ts=ts, job=job)
    assert _violations(log.recs) == []


def test_a_reissue_without_fencing_and_a_stale_copy_are_caught():
    log = Log()
    log.job("J1", ["T1"])
    log.release("J1:0:T1", ["psi1"], epoch=0, ts=0.9)
    log.release("J1:0:T1", ["psi1"], epoch=1, ts=0.95)  # a second copy, the first never fenced
    log.task("R1", "J1", "T1", ["psi1"], 1.0, 2.0, epoch=1, release=False)
    log.ret("J1:0:T1", ["psi1"], ts=2.01)
    log.add("job_done", ts=2.1, job="J1")
    v = _violations(log.recs)
    _only(v, 8)
    assert "epoch 1 while its epoch 0 copy" in v[0]
    # A fenced copy (epoch 0) that starts a task after the fence has no custody.
    log = Log()
    log.job("J1", ["T1"])
    log.release("J1:0:T1", ["psi1"], epoch=0, ts=0.9)
    log.add("agent_fenced", ts=1.0, agent="J1:0:T1", job="J1", epoch=0, resources=["psi1"], reason="x")
    log.release("J1:0:T1", ["psi1"], epoch=1, ts=1.01)
    log.task("R2", "J1", "T1", ["psi1"], 1.1, 2.0, epoch=1, release=False)
    log.ret("J1:0:T1", ["psi1"], ts=2.01)
    log.add("job_done", ts=2.1, job="J1")
    assert _violations(log.recs) == []
    log.task("R1", "J1", "T1", ["psi1"], 1.5, 1.6, epoch=0, release=False, rerun=True)
    v = _violations(log.recs)
    assert any(x.startswith("invariant 8") and "not released to J1:0:T1 epoch 0" in x for x in v), v


def test_a_task_on_a_resource_never_released_to_its_agent_is_caught():
    log = two_jobs_pipelined()
    start = next(r for r in log.recs if r["kind"] == "task_start" and r["job"] == "J2" and r["task"] == "T2")
    start["resources"] = ["psi2", "psi9"]
    v = _violations(log.recs)
    _only(v, 8)
    assert "using psi9, which the ledger had not released to J2:0:T2" in v[0]


# -- open intervals and re-runs --------------------------------------------------------------------------------
def test_a_task_never_ended_holds_its_resource_to_the_end_of_the_log():
    log = Log()
    log.job("J1", ["T1"])
    log.job("J2", ["T1"])
    log.release("J1:0:T1", ["psi1"], ts=0.9)
    log.add("task_start", ts=1.0, robot="R1", job="J1", task="T1", agent="J1:0:T1", resources=["psi1"],
            seq=0, epoch=0)
    log.add("agent_returned", ts=1.5, agent="J1:0:T1", job="J1", resources=["psi1"], ok=True)  # a lie
    log.task("R2", "J2", "T1", ["psi1"], 2.0, 3.0)
    log.task("R1", "J2", "T9", ["psi9"], 4.0, 4.5, release=False)  # R1 later does something else
    log.add("job_done", ts=3.1, job="J2")
    log.add("job_failed", ts=3.2, job="J1", reason="x")
    v = _violations(log.recs)
    assert any(x.startswith("invariant 1") and "psi1 held by R1" in x and "open" in x for x in v), v
    assert any(x.startswith("invariant 2") and "R1 runs T1 of J1" in x for x in v), v
    assert any(x.startswith("invariant 5") and "never ended it" in x for x in v), v


def test_a_task_interrupted_by_a_lost_robot_is_closed_and_re_run_elsewhere():
    log = Log()
    log.job("J1", ["T1", "T2"])
    log.task("R1", "J1", "T1", ["psi1"], 1.0, 2.0)
    log.release("J1:0:T2", ["psi2"], ts=2.05)
    log.add("task_start", ts=2.1, robot="R1", job="J1", task="T2", agent="J1:0:T2", resources=["psi2"],
            seq=0, epoch=0)
    log.add("robot_lost", ts=6.0, robot="R1", reason="no lease renewal for 4.0 s", agent="J1:0:T2",
            data_locks=["psi2"])
    log.add("agent_fenced", ts=6.0, agent="J1:0:T2", job="J1", epoch=0, resources=["psi2"], reason="lost")
    log.release("J1:0:T2", ["psi2"], epoch=1, ts=6.01)
    log.task("R2", "J1", "T2", ["psi2"], 6.1, 7.0, epoch=1, rerun=True, release=False)
    log.ret("J1:0:T2", ["psi2"], ts=7.01)
    log.add("job_done", ts=7.1, job="J1")
    assert _violations(log.recs) == []
    # Without the robot_lost/agent_fenced records the same log breaks three invariants.
    bare = [r for r in log.recs if r["kind"] not in ("robot_lost", "agent_fenced")]
    v = _violations(bare)
    assert {x.split(" (")[0] for x in v} >= {"invariant 3", "invariant 4", "invariant 5"}, v


def test_re_runs_only_after_a_failed_or_interrupted_attempt_that_ended():
    def log_with(first_ok: bool | None, second_start: float, rerun: bool = True) -> list[str]:
        log = Log()
        log.job("J1", ["T1"])
        log.release("J1:0:T1", ["psi1"], ts=0.9)
        log.add("task_start", ts=1.0, robot="R1", job="J1", task="T1", agent="J1:0:T1",
                resources=["psi1"], seq=0, epoch=0)
        if first_ok is not None:
            log.add("task_end", ts=2.0, robot="R1", job="J1", task="T1", agent="J1:0:T1",
                    resources=["psi1"], seq=0, epoch=0, ok=first_ok)
        log.add("agent_returned", ts=9.0, agent="J1:0:T1", job="J1", resources=[], ok=True)
        log.add("task_start", ts=second_start, robot="R1", job="J1", task="T1", agent="J1:0:T1",
                resources=["psi1"], seq=0, epoch=0, **({"rerun": True} if rerun else {}))
        log.add("task_end", ts=second_start + 1, robot="R1", job="J1", task="T1", agent="J1:0:T1",
                resources=["psi1"], seq=0, epoch=0, ok=True)
        log.add("job_done", ts=9.5, job="J1")
        return _violations(log.recs)

    assert log_with(False, 3.0) == []
    assert any("re-run at line" in v and "after it succeeded" in v for v in log_with(True, 3.0))
    assert any("without being logged as a re-run" in v for v in log_with(False, 3.0, rerun=False))
    assert any("had not ended" in v for v in log_with(None, 3.0))  # the first attempt never ended


# -- records that are no evidence --------------------------------------------------------------------------
def test_duplicate_ids_count_once_and_a_forged_repeat_is_a_problem():
    log = two_jobs_pipelined()
    start = next(r for r in log.recs if r["kind"] == "task_start")
    recs = log.recs + [dict(start)]  # a retried hand-over delivered twice
    report = check_records([dict(r) for r in recs])
    assert report.ok and report.duplicates == 1
    forged = dict(start, robot="R9")
    v = _violations(log.recs + [forged])
    assert any(x.startswith("invariant 0") and "repeats line" in x for x in v)


@pytest.mark.parametrize("line, why", [
    ('{"robot": 5}', "not an event record"),
    ('[1, 2]', "not an event record"),
    ('{"ts": true, "kind": "task_start"}', "not an event record"),
    ('{"ts": NaN, "kind": "job_done", "job": "J1"}', "not an event record"),
    ('{"ts": 1.5, "kind": "task_start", "robot": "R1", "job": "J1", "task": "T1", "resources": "psi1"}',
     "field 'resources' must be a list of strings"),
    ('{"ts": 1.5, "kind": "task_end", "robot": "R1", "job": "J1", "task": "T1", "ok": "yes"}',
     "field 'ok' must be true or false"),
    ('{"ts": 1.5, "kind": "job_done"}', "lacks the field 'job'"),
    ('not json', "not JSON"),
    ('[' * 5000 + ']' * 5000, "nested too deeply"),
])
def test_a_line_that_is_no_event_is_a_problem_never_evidence(tmp_path, line, why):
    log = two_jobs_pipelined()
    path = log.write(tmp_path / "bad.jsonl")
    with path.open("a") as fh:
        fh.write(line + "\n")
    out = _cli(path)
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert "invariant 0 (log):" in out.stdout and why in out.stdout, out.stdout


def test_a_line_cut_by_a_crash_before_a_restart_is_a_note(tmp_path):
    log = two_jobs_pipelined()
    path = log.write(tmp_path / "ev.jsonl")
    text = path.read_text().splitlines()
    text.insert(4, '{"ts": 2.15, "kind": "task_st')
    text.insert(5, json.dumps({"ts": 2.16, "kind": "log_started", "site": "t", "version": "x", "pid": 1}))
    path.write_text("\n".join(text) + "\n")
    report = check_file(path)
    assert report.ok and report.notes == ["line 5: a record cut off by a crash of the log's writer"]


# -- logs that prove nothing: exit 2, one line -----------------------------------------------------------
def _refused(out: subprocess.CompletedProcess, why: str) -> None:
    assert out.returncode == 2, out.stdout + out.stderr
    assert out.stderr.count("\n") == 1 and why in out.stderr and "Traceback" not in out.stderr
    assert out.stdout == ""


def test_logs_that_prove_nothing_are_refused(tmp_path):
    (tmp_path / "empty.jsonl").write_text("")
    _refused(_cli(tmp_path / "empty.jsonl"), "empty: no event records")
    (tmp_path / "blank.jsonl").write_text("\n\n  \n")
    _refused(_cli(tmp_path / "blank.jsonl"), "empty")
    (tmp_path / "garbage.jsonl").write_text("x\ny\n")
    _refused(_cli(tmp_path / "garbage.jsonl"), "no event records (2 bad lines)")
    (tmp_path / "bin.jsonl").write_bytes(b"\x00\x01\x02" * 100)
    _refused(_cli(tmp_path / "bin.jsonl"), "binary data")
    (tmp_path / "latin.jsonl").write_bytes(b'{"ts": 1, "kind": "\xe9"}\n')
    _refused(_cli(tmp_path / "latin.jsonl"), "not UTF-8")
    _refused(_cli(tmp_path), "is a directory")
    _refused(_cli(tmp_path / "nope.jsonl"), "no such file")
    _refused(_cli(Path("/dev/null")), "not a regular file")
    log = Log()
    log.add("log_started", site="t", version="x", pid=1)
    log.add("agent_hop", agent="A", src="R1", dst="R2")
    _refused(_cli(log.write(tmp_path / "nojob.jsonl")), "no job_submitted record: the log proves nothing")
    path = two_jobs_pipelined().write(tmp_path / "cut.jsonl")
    path.write_text(path.read_text()[:-20])
    _refused(_cli(path), "truncated")


def test_a_bad_tolerance_is_refused(tmp_path):
    path = two_jobs_pipelined().write(tmp_path / "ev.jsonl")
    for bad in ("-1", "nan", "inf", "1e308"):
        _refused(_cli(path, "--tolerance", bad), "--tolerance")


def test_tolerance_forgives_clock_skew():
    log = two_jobs_pipelined()
    start = next(r for r in log.recs if r["kind"] == "task_start" and r["job"] == "J2" and r["task"] == "T1")
    start["ts"] = 1.95  # R2's clock runs 250 ms behind the distributor's and R1's
    assert _violations(log.recs)
    assert _violations(log.recs, tolerance_s=0.3) == []


# -- properties ----------------------------------------------------------------------------------------
@st.composite
def pipelines(draw) -> tuple[list[dict[str, Any]], random.Random]:
    """A correct schedule: jobs of 1-3 sequences over a few resources on 1-4 robots."""
    robots = [f"R{i}" for i in range(1, draw(st.integers(1, 4)) + 1)]
    resources = [f"r{i}" for i in range(draw(st.integers(1, 4)))]
    seed = draw(st.integers(0, 2**32 - 1))
    rnd = random.Random(seed)
    log = Log()
    free_robot = {r: 0.0 for r in robots}
    free_res = {r: 0.0 for r in resources}
    n = 0
    for j in range(1, draw(st.integers(1, 5)) + 1):
        job = f"J{j}"
        seqs = [[f"T{n + k}" for k in range(rnd.randint(1, 3))] for _ in range(rnd.randint(1, 2))]
        n += 10
        log.job(job, *seqs)
        log.recs[-1]["ts"] = 0.0
        end_of_job = 0.0
        for s, seq in enumerate(seqs):
            robot = min(robots, key=lambda r: free_robot[r])
            t = free_robot[robot]
            for task in seq:
                res = rnd.sample(resources, rnd.randint(1, len(resources)))
                # the agent is released 0.05 s before its start, after the last holder returned
                start = max([t] + [free_res[r] + 0.06 for r in res]) + rnd.uniform(0.0, 0.2)
                end = start + rnd.uniform(0.05, 1.0)
                log.task(robot, job, task, res, start, end, seq=s)
                for r in res:
                    free_res[r] = end + 0.01  # the agent's return
                t = end
            free_robot[robot] = t + 0.001
            end_of_job = max(end_of_job, t)
        log.add("job_done", ts=end_of_job + 0.02, job=job)
    return log.recs, rnd


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pipelines())
def test_any_correct_pipeline_passes_in_any_order_with_duplicates(case):
    recs, rnd = case
    assert _violations(recs) == []
    shuffled = [dict(r) for r in recs] + [dict(r) for r in rnd.sample(recs, min(3, len(recs)))]
    rnd.shuffle(shuffled)  # arrival order and retried deliveries do not matter
    report = check_records(shuffled)
    assert report.ok, report.violations


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pipelines())
def test_any_dropped_task_end_is_caught(case):
    recs, rnd = case
    ends = [i for i, r in enumerate(recs) if r["kind"] == "task_end"]
    drop = rnd.choice(ends)
    v = _violations([r for i, r in enumerate(recs) if i != drop])
    assert any(x.startswith("invariant 5") and "never ended it" in x for x in v), v


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pipelines())
def test_any_overlap_on_a_shared_resource_is_caught(case):
    recs, rnd = case
    starts = [r for r in recs if r["kind"] == "task_start"]
    pairs = [(a, b) for a in starts for b in starts
             if a["robot"] != b["robot"] and a["ts"] < b["ts"] and set(a["resources"]) & set(b["resources"])]
    if not pairs:
        return
    a, b = rnd.choice(pairs)
    end_a = next(r for r in recs if r["kind"] == "task_end" and r["agent"] == a["agent"])
    b["ts"] = (a["ts"] + end_a["ts"]) / 2  # b starts while a still holds the resource
    v = _violations(recs)
    assert any(x.startswith("invariant 1") for x in v), v


_value = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
                      lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                                     max_size=3),
                      max_leaves=8)
_field_names = sorted({f for spec in _SCHEMA.values() for f in spec} | {"reason", "id"})


@settings(max_examples=200, deadline=None)
@given(st.lists(st.fixed_dictionaries(
    {"ts": st.floats(0, 100), "kind": st.sampled_from(sorted(_SCHEMA))},
    optional={f: _value | st.sampled_from(["R1", "J1", "T1", "psi1", "J1:0:T1"])
              | st.just(["psi1"]) | st.just([["T1"]]) for f in _field_names}), max_size=30))
def test_arbitrary_records_never_crash_the_checker(recs):
    report = check_records(recs)
    assert isinstance(report.ok, bool)


def _forged_hand_off(forgery: dict[str, Any]) -> list[str]:
    """J1's T1 runs on R2 holding bay; a planted record (``forgery``) frees bay while it runs,
    and J2's agent then takes bay on R1 (issue 19's attacks 1-3, as their logs would read)."""
    log = Log()
    log.job("J1", ["T1"])
    log.job("J2", ["T1"])
    log.release("J1:0:T1", ["bay"], ts=0.9)
    log.add("task_start", ts=1.0, robot="R2", job="J1", task="T1", agent="J1:0:T1", resources=["bay"],
            seq=0, epoch=0)
    log.add(ts=1.2, agent="J1:0:T1", job="J1", **forgery)
    log.release("J2:0:T1", ["bay"], ts=1.3)
    log.add("task_start", ts=1.4, robot="R1", job="J2", task="T1", agent="J2:0:T1", resources=["bay"],
            seq=0, epoch=0)
    log.add("task_end", ts=3.0, robot="R2", job="J1", task="T1", agent="J1:0:T1", resources=["bay"],
            seq=0, epoch=0, ok=True)
    log.ret("J1:0:T1", ["bay"], ts=3.01)
    log.add("task_end", ts=3.2, robot="R1", job="J2", task="T1", agent="J2:0:T1", resources=["bay"],
            seq=0, epoch=0, ok=True)
    log.ret("J2:0:T1", ["bay"], ts=3.21)
    log.add("job_done", ts=3.3, job="J1")
    log.add("job_done", ts=3.4, job="J2")
    return _violations(log.recs)


@pytest.mark.parametrize("forgery, text", [
    ({"kind": "resource_released", "robot": "R1", "resources": ["bay"]}, "names R1, but its task ran on R2"),
    ({"kind": "resource_released", "resources": ["bay"]}, "names no robot"),
    ({"kind": "agent_returned", "robot": "R1", "resources": ["bay"], "ok": False}, "names R1, but its task ran on R2"),
    ({"kind": "agent_returned", "resources": ["bay"], "ok": False}, "names no robot while its task runs on R2"),
])
def test_a_release_or_return_not_from_the_agents_robot_is_flagged_and_frees_nothing(forgery, text):
    found = _forged_hand_off(forgery)
    assert any(v.startswith("invariant 8 (ledger custody)") and text in v for v in found), found
    # it freed nothing: bay went to J2's agent while J1's still held it
    assert any("bay released to J2:0:T1 while J1:0:T1" in v for v in found), found


def test_the_same_release_and_return_from_the_agents_robot_are_clean():
    log = Log()
    log.job("J1", ["T1"])
    log.release("J1:0:T1", ["bay", "psi1"], ts=0.9)
    log.add("task_start", ts=1.0, robot="R2", job="J1", task="T1", agent="J1:0:T1", resources=["bay", "psi1"],
            seq=0, epoch=0)
    log.add("resource_released", ts=1.2, agent="J1:0:T1", job="J1", robot="R2", resources=["bay"])
    log.add("task_end", ts=3.0, robot="R2", job="J1", task="T1", agent="J1:0:T1", resources=["bay", "psi1"],
            seq=0, epoch=0, ok=True)
    log.add("agent_returned", ts=3.01, agent="J1:0:T1", job="J1", resources=["psi1"], ok=True, robot="R2")
    log.add("job_done", ts=3.3, job="J1")
    assert _violations(log.recs) == []
