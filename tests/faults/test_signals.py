"""Operators' signals and mistakes: a node hosted twice, SIGINT to a robot host, SIGTERM
to the distributor. Nothing may be lost silently."""

from __future__ import annotations

import time

import pytest

from .. import waits
from .harness import CONFIGS, Nemesis, Record, judge

JOBS = [f"J-{i}" for i in range(1, 9)]
BOUND_S = 20.0


def errors(stderr: str) -> list[str]:
    """stderr's lines but the loud plain-TCP note a site without TLS gets beyond loopback."""
    return [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith(("WARNING: ", "INSECURE: "))]


def _nth_start(fs, n: int, robot: str | None = None) -> Record:
    seen: list[Record] = []

    def pred(r: Record) -> bool:
        if r.get("kind") == "task_start" and robot in (None, r.get("robot")) and r not in seen:
            seen.append(r)
        return len(seen) >= n

    return fs.wait_event(pred, 20, what=f"task_start #{n}" + (f" on {robot}" if robot else ""))


def test_a_node_hosted_twice_is_refused_with_one_line(make_site, where):
    """Across namespaces the second host runs on another PC: the refusal must come from
    the network (R1's liveliness), not from anything local to one machine's network stack."""
    fs = make_site(CONFIGS / "fault-chain2.toml", where=where, extra=("pc2",)).start()
    second = fs.start_host(["R1"], name="host-R1-again", member="pc2" if where == "netns" else None)
    rc = second.wait(15)
    assert rc is not None, "a second `teop host --node R1` is still running after 15 s: R1 is hosted twice"
    lines = errors(second.stderr)
    assert rc != 0 and len(lines) == 1 and "R1" in lines[0] and "Traceback" not in second.stderr, \
        f"want one line naming R1 and a non-zero exit, got rc={rc}:\n{second.stderr}"
    assert fs.hosts["R1"].alive, "the first host of R1 stopped"
    jobs = [f"J-{i}" for i in range(1, 5)]
    sub = fs.submit(fs.jobs_file(len(jobs)), timeout_s=BOUND_S)
    v = judge(fs, jobs, fs.submit_result(sub, BOUND_S + 5))
    assert v.done == jobs
    assert any(r["kind"] == "task_start" and r["robot"] == "R1" for r in v.records), "the first R1 host ran nothing"


def test_two_hosts_of_one_node_started_at_once_leave_one(make_site):
    """Two ``teop host --node R2`` started in the same instant (a check-then-declare race):
    exactly one keeps R2, the other is refused with one line."""
    fs = make_site(CONFIGS / "fault-chain2.toml")
    fs.start(groups=[["X1"], ["R1"]])
    a = fs.start_host(["R2"], name="host-R2-a")
    b = fs.start_host(["R2"], name="host-R2-b")
    fs.hosts.pop("R2", None)  # either may be the one that steps back
    fs.wait_alive(["R2"], 20)
    waits.until_sync(lambda: not (a.alive and b.alive), 15.0, "one of the two hosts of R2 stepping back", every=0.1)
    running = [p for p in (a, b) if p.alive]
    assert len(running) == 1, f"{len(running)} hosts of R2 run side by side" if running else "both hosts exited"
    refused = b if running[0] is a else a
    fs.hosts["R2"] = running[0]
    lines = errors(refused.stderr)
    assert refused.returncode != 0 and len(lines) == 1 and "R2" in lines[0], \
        f"want one line naming R2 and a non-zero exit, got rc={refused.returncode}:\n{refused.stderr}"
    jobs = [f"J-{i}" for i in range(1, 5)]
    sub = fs.submit(fs.jobs_file(len(jobs)), timeout_s=BOUND_S)
    v = judge(fs, jobs, fs.submit_result(sub, BOUND_S + 5))
    assert v.done == jobs


def test_submit_wait_gives_up_after_its_timeout(make_site):
    """``teop submit --wait --timeout S`` with no robot to run the jobs: exits non-zero
    within S (plus start-up), with one line, instead of waiting forever."""
    fs = make_site(CONFIGS / "fault-chain2.toml")
    fs.start(groups=[["X1"]])  # the robots never come up
    sub = fs.submit(fs.jobs_file(2), timeout_s=3)
    assert "--timeout" in sub.argv, "teop submit has no --timeout"
    t0 = time.monotonic()
    rc = sub.wait(20)
    took = time.monotonic() - t0
    assert rc is not None and rc != 0 and took < 15, f"rc={rc} after {took:.1f} s\n{sub.stdout}{sub.stderr}"
    assert "Traceback" not in sub.stderr


def test_sigint_to_a_robot_host_mid_task_loses_no_job(make_site, where):
    fs = make_site(CONFIGS / "fault-chain4.toml", where=where).start(own=["X1", "R2"])
    sub = fs.submit(fs.jobs_file(len(JOBS)), timeout_s=BOUND_S)
    hit = _nth_start(fs, 1, robot="R2")  # R2 takes the second job
    time.sleep(0.1)  # the fault's moment: 0.1 s into the task
    host = fs.hosts[hit["robot"]]
    Nemesis(fs).interrupt(host)
    rc = host.wait(15)
    assert rc is not None, f"{host.name} still runs 15 s after SIGINT"
    assert rc in (0, 130), f"{host.name} exited {rc} on SIGINT\n{host.diagnostics()}"
    v = judge(fs, JOBS, fs.submit_result(sub, BOUND_S + 5))
    key = (hit["job"], hit["task"], hit["robot"])
    assert any(r["kind"] == "task_end" and (r["job"], r["task"], r["robot"]) == key for r in v.records), \
        f"the task running at SIGINT never ended: {key} (its agent was dropped)"
    assert [j for j in JOBS if j != hit["job"] and j not in v.done] == [], f"other jobs failed: {v.failed}"


@pytest.mark.parametrize("state", [False, True], ids=["no-state", "state-file"])
def test_sigterm_to_the_distributor_accounts_for_every_job(make_site, where, state):
    if where == "netns" and state:
        pytest.skip("one namespace variant (without a state file) is enough")
    fs = make_site(CONFIGS / "fault-chain4.toml", where=where, state=state).start(own=["X1"])
    jd = fs.procs["jdist"]
    sub = fs.submit(fs.jobs_file(len(JOBS)), timeout_s=BOUND_S)
    _nth_start(fs, 4)
    Nemesis(fs).terminate(jd)
    rc = jd.wait(15)
    assert rc is not None, "teop jdist still runs 15 s after SIGTERM"
    assert rc >= 0, f"teop jdist died of signal {-rc} instead of stopping cleanly"
    ended = {r["job"] for r in fs.records() if r["kind"] in ("job_done", "job_failed")}
    kept = [j for j in JOBS if j not in ended]
    if not state:
        assert not kept, f"teop jdist stopped (rc {rc}) with jobs neither done nor failed: {kept}"
        # The jobs failed and J_Dist is gone: a fault submit --wait can see, so it need not wait out its timeout.
        assert sub.wait(10) is not None, "teop submit --wait still waits 10 s after J_Dist failed its jobs and stopped"
    elif kept:  # kept in the state file: a restart with it finishes them
        Nemesis(fs).restart(jd)
    v = judge(fs, JOBS, fs.submit_result(sub, BOUND_S + 5))
    if state:
        assert v.done == JOBS, f"jobs kept in the state file did not finish after the restart: {v.failed}"
