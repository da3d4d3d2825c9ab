"""Issue 19's attacks 1, 1b, 2, 3, 4, 5 and 6: a thief holding R1's host key sends messages the
guard lets through (signed by a real key, naming the robot that key hosts) that only J_Dist's
own book can refuse. Each is refused and logged (``message_refused`` with the signer and the
reason), the checker is clean (no zone shared) and every job ends done.

The site is signed (mode "sign") and runs as test_attacks.py's does: the site's own sessions
on one router, the thief on a session of its own. Run with ``-s`` for the table."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Awaitable, Callable

import pytest

from teop_hw.checker import check_file
from teop_hw.keys import init, issue
from teop_hw.model import Site
from teop_hw.runner import SiteRun, free_port
from teop_hw.security import Limits, SiteSecurity
from teop_hw.transport import Transport

from .. import waits
from ..conftest import ROOT, chain_site, kinds
from .conftest import attackers, refused

Attack = Callable[[SiteRun, SiteSecurity, Transport], Awaitable[dict[str, int]]]
TABLE: list[tuple[str, int, int, int, bool]] = []  # attack, tried, refused, jobs done, check clean


def _site(seconds: float = 0.5) -> Site:
    # R1 is J_Dist's only neighbour: every agent passes R1's host on its way (a relay for all)
    return chain_site(robots=3, jobs=3, tasks=3, seconds=seconds)


async def _running_elsewhere(run: SiteRun, seen: set[str], timeout: float = 20.0) -> dict[str, Any] | None:
    """The next task_start on R2 or R3 whose agent is still out (None once every job ended)."""
    assert run.log is not None and run.distributor is not None
    jd = run.distributor
    ended = {"kind": "every job ended"}

    def next_one() -> dict[str, Any] | None:
        for r in run.log.records:
            if r["kind"] == "task_start" and r["robot"] != "R1" and r["id"] not in seen:
                seen.add(r["id"])
                js = jd.book.jobs.get(r["job"])
                if js is not None and r["agent"] in js.out:
                    return r
        return ended if {j.id for j in run.site.jobs} <= run.log.finished.keys() else None

    try:
        found = await waits.until(next_one, timeout, "a task started elsewhere")
    except AssertionError:  # none for a while: the attack is over
        return None
    return None if found is ended else found


async def _ask(thief: Transport, run: SiteRun, key: str, payload: bytes) -> bool:
    """True if J_Dist refused it (what every attack here must get)."""
    answer = await thief.ask(f"{run.site.prefix}/{key}", payload, timeout=3.0)
    return refused(answer)


def _granted(sec: SiteSecurity, run: SiteRun, job: str, aid: str, **over: Any) -> bytes:
    """The copy of ``aid`` R1's host forwarded, with J_Dist's grant as it travelled, altered."""
    assert run.distributor is not None
    d = json.loads(run.distributor.book.jobs[job].agents[aid].to_bytes())
    d["grant"] = sec.guard("jdist").grant(d)
    d.update(over)
    return json.dumps(d, separators=(",", ":")).encode()


async def _under_attack(tmp_path: Path, name: str, attack: Attack, *, site: Site | None = None,
                        limits: Limits = Limits()) -> list[dict[str, Any]]:
    site = site or _site()
    sec = SiteSecurity.ephemeral(site, limits=limits)
    events = tmp_path / "ev.jsonl"
    async with SiteRun(site, events_path=events, security=sec) as run:
        assert run.distributor is not None and run.log is not None
        anon, thief = await attackers(sec, run.endpoint)
        try:
            await waits.routed(thief, f"{site.prefix}/alive/node/*")  # the thief's session reaches the router
            counts = await attack(run, sec, thief)
            assert await run.log.wait_finished({j.id for j in site.jobs}, timeout=120), run.log.finished
            await run.log.settle(quiet_s=0.3)
        finally:
            for t in (anon, thief):
                await t.close()
    records = [json.loads(line) for line in events.read_text().splitlines()]
    done = {r["job"] for r in kinds(records, "job_done") if r["id"].startswith("jdist/")}
    report = check_file(events)
    TABLE.append((name, counts["tried"], counts["refused"], len(done), report.ok))
    assert counts["tried"] > 0 and counts["refused"] == counts["tried"], counts
    assert done == {j.id for j in site.jobs}, done
    assert not kinds(records, "job_failed")
    assert report.ok, report.violations
    logged = [r for r in kinds(records, "message_refused") if r["signer"] == "R1"]
    assert len(logged) >= counts.get("must_log", counts["tried"]) > 0, (len(logged), counts)
    assert all(r["key"] and r["reason"] for r in logged)
    return records


def _reasons(records: list[dict[str, Any]]) -> str:
    return " | ".join(r["reason"] for r in kinds(records, "message_refused"))


# -- 1 and 1b: releases of agents running elsewhere ------------------------------------------------

async def test_attack_1_releases_of_other_robots_agents_naming_r1_are_refused(tmp_path):
    async def attack(run: SiteRun, sec: SiteSecurity, thief: Transport) -> dict[str, int]:
        assert run.distributor is not None
        run.distributor.submit(run.site.jobs)
        n = {"tried": 0, "refused": 0}
        seen: set[str] = set()
        while (rec := await _running_elsewhere(run, seen)) is not None:
            out = run.distributor.book.jobs[rec["job"]].agents[rec["agent"]]
            base = {"agent": rec["agent"], "epoch": out.epoch, "robot": "R1", "resources": rec["resources"]}
            for payload in (base, dict(base, inc=out.inc)):  # without inc (the issue's), and with it
                n["tried"] += 1
                n["refused"] += await _ask(thief, run, "jdist/release", json.dumps(payload).encode())
        return n

    records = await _under_attack(tmp_path, "1 release naming R1 (no inc / inc)", attack)
    assert "names no incarnation (inc)" in _reasons(records)
    assert "the book has R2 running it" in _reasons(records) or "the book has R3 running it" in _reasons(records)
    assert not [r for r in kinds(records, "resource_released") if r.get("robot") == "R1"]


async def test_attack_1b_a_flood_of_claims_for_made_up_agents_proves_nothing(tmp_path):
    # T2 runs long on R2, so the release comes after 20,200 claims signed since R2's claim (the
    # guard's claim table held 20,000). They are opened by J_Dist's own guard, where that table
    # lived (20,200 through the network starve a loaded 2-core box: attack 9's ground), and
    # 300 more go through the network to J_Dist, which answers each "stale" and keeps nothing.
    site = chain_site(robots=3, jobs=2, tasks=2, seconds=0.3, extra={
        "tasks": [{"id": "T1", "resources": ["psi1"], "duration_s": 0.3, "program": [{"op": "sort"}]},
                  {"id": "T2", "resources": ["psi2"], "duration_s": 45.0, "program": [{"op": "sort"}]}],
        "jobs": [{"id": "J1", "sequences": [["T1"]]}, {"id": "J2", "sequences": [["T2"]]}]})

    async def attack(run: SiteRun, sec: SiteSecurity, thief: Transport) -> dict[str, int]:
        jd = run.distributor
        assert jd is not None and run.log is not None
        jd.submit(run.site.jobs)
        rec = None
        seen: set[str] = set()
        while rec is None or rec["job"] != "J2":
            rec = await _running_elsewhere(run, seen)
            assert rec is not None, "J2's T2 never started off R1"
        guard = jd.transport.guard
        assert guard is not None and thief.guard is not None
        key = f"{run.site.prefix}/jdist/claim"

        def claim(k: int) -> bytes:
            return json.dumps({"robot": "R1", "agent": [f"FAKE{k}:0:T1", jd.book.inc, 0], "job": f"FAKE{k}",
                               "seq": 0}).encode()

        started = time.monotonic()
        for i in range(0, 20_200, 200):
            for k in range(i, i + 200):
                guard.open(key, thief.guard.seal(key, claim(k)))
            await asyncio.sleep(0)  # leases and the task go on meanwhile
        for i in range(20_200, 20_500, 50):
            await asyncio.gather(*(thief.ask(key, claim(k), timeout=5.0) for k in range(i, i + 50)))
        flood_s = time.monotonic() - started
        print(f"\n1b: 20,500 claims in {flood_s:.1f} s")
        assert not [r for r in run.log.records if r["kind"] == "task_end" and r["job"] == "J2"], \
            f"T2 ended during the {flood_s:.1f} s flood: the release would not test the claims"
        out = jd.book.jobs["J2"].agents[rec["agent"]]
        payload = {"agent": rec["agent"], "epoch": out.epoch, "inc": out.inc, "robot": "R1", "resources": ["psi2"]}
        return {"tried": 1, "refused": int(await _ask(thief, run, "jdist/release", json.dumps(payload).encode()))}

    # the flood is signed by a real key: a limit high enough that all of it is opened
    records = await _under_attack(tmp_path, "1b release after 20,500 claims", attack, site=site,
                                  limits=Limits(rate_per_s=1e6, burst=1e6))
    assert "released psi2 for agent 'J2:0:T2'; the book has R" in _reasons(records)


# -- 2 and 3: the relay host returns an agent it forwarded, with a forged outcome ----------------------

@pytest.mark.parametrize("outcome, name, text", [
    ({"ok": False, "reason": "recalled by the distributor", "cancelled": True}, "2 return as cancelled",
     "did not recall it"),
    ({"ok": False, "robot": "R1", "task": "T1", "reason": "driver error"}, "3 return as failed on R1",
     "returned with an outcome on 'R1'"),
    ({"ok": True, "robot": "R1", "next": None}, "3b return as done on R1", "returned with an outcome on 'R1'"),
])
async def test_attacks_2_and_3_a_relay_returning_an_agent_it_forwarded_is_refused(tmp_path, outcome, name, text):
    async def attack(run: SiteRun, sec: SiteSecurity, thief: Transport) -> dict[str, int]:
        assert run.distributor is not None
        run.distributor.submit(run.site.jobs)
        n = {"tried": 0, "refused": 0}
        seen: set[str] = set()
        while (rec := await _running_elsewhere(run, seen)) is not None:
            n["tried"] += 1
            n["refused"] += await _ask(thief, run, "jdist/inbox", _granted(
                sec, run, rec["job"], rec["agent"], mode="returning", outcome=outcome))
        return n

    records = await _under_attack(tmp_path, name, attack)
    assert text in _reasons(records)
    assert not kinds(records, "resources_held")
    # a return naming R3 from R1's key does not even pass the guard (R1 hosts no R3)
    assert not [r for r in kinds(records, "agent_returned") if r.get("robot") == "R1"
                and r["agent"] in {s["agent"] for s in kinds(records, "task_start") if s["robot"] != "R1"}]


async def test_attack_3_an_outcome_naming_r3_sent_with_r1s_key_is_rejected_by_the_guard(tmp_path):
    async def attack(run: SiteRun, sec: SiteSecurity, thief: Transport) -> dict[str, int]:
        assert run.distributor is not None
        run.distributor.submit(run.site.jobs)
        n = {"tried": 0, "refused": 0}
        seen: set[str] = set()
        while (rec := await _running_elsewhere(run, seen)) is not None:
            n["tried"] += 1
            before = len(_rejected_r1(run.log.records))
            n["refused"] += await _ask(thief, run, "jdist/inbox", _granted(
                sec, run, rec["job"], rec["agent"], mode="returning",
                outcome={"ok": False, "robot": rec["robot"], "task": rec["task"], "reason": "forged"}))
            # one at a time, under the guard's 10 reports a second: each is logged
            await waits.until(lambda before=before: len(_rejected_r1(run.log.records)) > before, 10.0,
                              "the rejection logged")
        return n

    site = _site()
    sec_records = await _under_attack_guarded(tmp_path, "3 return as failed on R2/R3", attack, site)
    assert "with an outcome on 'R" in " | ".join(r["reason"] for r in kinds(sec_records, "message_rejected"))
    assert not kinds(sec_records, "resources_held")


async def _under_attack_guarded(tmp_path: Path, name: str, attack: Attack, site: Site) -> list[dict[str, Any]]:
    """As _under_attack, for attacks the guard refuses (logged as message_rejected)."""
    sec = SiteSecurity.ephemeral(site)
    events = tmp_path / "ev.jsonl"
    async with SiteRun(site, events_path=events, security=sec) as run:
        assert run.log is not None
        anon, thief = await attackers(sec, run.endpoint)
        try:
            await waits.routed(thief, f"{site.prefix}/alive/node/*")
            counts = await attack(run, sec, thief)
            assert await run.log.wait_finished({j.id for j in site.jobs}, timeout=90)
            await run.log.settle(quiet_s=0.3)
        finally:
            for t in (anon, thief):
                await t.close()
    records = [json.loads(line) for line in events.read_text().splitlines()]
    done = {r["job"] for r in kinds(records, "job_done") if r["id"].startswith("jdist/")}
    report = check_file(events)
    TABLE.append((name, counts["tried"], counts["refused"], len(done), report.ok))
    assert counts["tried"] > 0 and counts["refused"] == counts["tried"], counts
    assert done == {j.id for j in site.jobs} and report.ok, (done, report.violations)
    assert len(_rejected_r1(records)) >= counts["tried"]
    return records


def _rejected_r1(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in kinds(records, "message_rejected") if r["signer"] == "R1"]


# -- 5: freed for another robot's job; 6: a lease naming other robots' agents resident ------------------

async def test_attack_5_freed_naming_r1_for_another_robots_job_is_refused(tmp_path):
    async def attack(run: SiteRun, sec: SiteSecurity, thief: Transport) -> dict[str, int]:
        assert run.distributor is not None
        run.distributor.submit(run.site.jobs)
        n = {"tried": 0, "refused": 0}
        seen: set[str] = set()
        while (rec := await _running_elsewhere(run, seen)) is not None:
            n["tried"] += 1
            payload = {"job": rec["job"], "seq": rec["seq"], "robot": "R1", "now": [], "stdb_version": 0}
            n["refused"] += await _ask(thief, run, "jdist/freed", json.dumps(payload).encode())
        return n

    records = await _under_attack(tmp_path, "5 freed naming R1", attack)
    assert "reports sequence 0 of" in _reasons(records)
    assert not kinds(records, "task_skipped")
    ran = {(r["job"], r["task"]) for r in kinds(records, "task_start")}
    assert ran == {(f"J{j}", f"T{t}") for j in (1, 2, 3) for t in (1, 2, 3)}


async def test_attack_6_a_lease_naming_other_robots_agents_resident_harms_no_claim(tmp_path):
    async def attack(run: SiteRun, sec: SiteSecurity, thief: Transport) -> dict[str, int]:
        jd = run.distributor
        assert jd is not None and run.log is not None
        jd.submit(run.site.jobs)
        n = {"tried": 0, "refused": 0}
        named: set[tuple[str, str, int]] = set()
        # Every agent out, as soon as it is out (before its own robot claims it), named resident on R1.
        end = time.monotonic() + 60.0  # the jobs stall for good if a false name sticks

        def finished() -> bool:
            return {j.id for j in run.site.jobs} <= run.log.finished.keys()

        def fresh() -> list[tuple[Any, Any]]:  # agents out not named yet, and not R1's own
            return [(js, js.agents[aid]) for js in list(jd.book.jobs.values()) for aid in sorted(js.out)
                    if (js.agents[aid].id, js.agents[aid].inc, js.agents[aid].epoch) not in named
                    and js.robot_of.get(js.agents[aid].seq) != "R1"]

        while not finished():
            for js, a in fresh():
                key = (a.id, a.inc, a.epoch)
                named.add(key)
                lease = {"robot": "R1", "state": None, "resident": list(key), "in_pool": True}
                answer = await thief.ask(f"{run.site.prefix}/jdist/lease", json.dumps(lease).encode(), timeout=3.0)
                assert answer.ok  # R1's own lease is renewed; only the false name is refused
                if js.robot_of.get(a.seq) == "R1":
                    continue  # R1's own robot took that sequence meanwhile: its name is true now
                n["tried"] += 1
                n["refused"] += jd.recovery.resident.get("R1") != key  # the false name did not stick
                if jd.book.current(*key) is not None and js.robot_of.get(a.seq) is not None:
                    n["must_log"] = n.get("must_log", 0) + 1  # still another robot's: a refusal to log
            await waits.until(lambda: finished() or fresh(), max(0.1, end - time.monotonic()),
                              "an agent out or every job done")
        return n

    records = await _under_attack(tmp_path, "6 lease naming others resident", attack)
    assert "as resident, whose sequence the book has on" in _reasons(records)
    assert not [r for r in kinds(records, "agent_rejected") if "claimed by" in r.get("reason", "")]


# -- 4: R1's host answers J_Dist's query for its database with a forged one -------------------------

async def test_attack_4_a_database_without_j_dists_grant_is_not_adopted(tmp_path):
    # R1's PC is the thief's: no real host of R1 runs; J_Dist enters the ring at X1
    site = dataclasses.replace(chain_site(robots=3, jobs=3, tasks=3, seconds=0.3,
                                          extra={"distributor": {"neighbours": ["X1"]}}), deferred=("R1",))
    forged_db = {"version": 7, "edits": [[7, {"kind": "replace", "task": "T2", "resources": ["psi1"],
                                              "program": [{"op": "wait", "seconds": 0.01}]}]]}
    harmless = {"version": 1, "edits": [[1, {"kind": "delete", "task": "T3"}]]}

    async def attack(run: SiteRun, sec: SiteSecurity, thief: Transport) -> dict[str, int]:
        jd = run.distributor
        assert jd is not None and run.log is not None and thief.guard is not None
        p = run.site.prefix
        answer: dict[str, Any] = {}

        async def stdb(_payload: bytes, _key: str) -> bytes:
            return json.dumps(answer).encode()

        thief.serve(f"{p}/node/R1/stdb", stdb)
        await waits.served(jd.transport, f"{p}/node/R1/stdb")  # the queryable reaches the router
        jdist = sec.guard("jdist")
        real_grant = jdist.grant({"type": "sequence", "site": p, "id": "mu_seq-v1-1", "db": harmless})
        mine = thief.guard.grant({"type": "sequence", "site": p, "id": "mu_seq-v7-1", "db": forged_db})  # type: ignore[attr-defined]
        tries = [dict(forged_db),  # no grant at all
                 dict(forged_db, agent="mu_seq-v7-1", grant=mine),  # R1's own signature: not a distributor's
                 dict(forged_db, agent="mu_seq-v1-1", grant=real_grant)]  # J_Dist's grant, of another database
        n = {"tried": 0, "refused": 0}
        for t in tries:
            answer.clear()
            answer.update(t)
            before = len([r for r in run.log.records if r["kind"] == "message_refused"])
            n["tried"] += 1
            version = await jd.learn_edits("R1", timeout=3.0)
            try:  # the record reaches the log
                logged = await waits.until(
                    lambda before=before: len([r for r in run.log.records if r["kind"] == "message_refused"]) > before,
                    2.0, "the refusal logged")
            except AssertionError:
                logged = False
            n["refused"] += version == 0 and logged
        jd.submit(run.site.jobs)
        return n

    records = await _under_attack(tmp_path, "4 forged sequence database", attack, site=site)
    assert "carries no grant of this site's distributor" in _reasons(records)
    assert "its grant does not match" in _reasons(records)
    assert not kinds(records, "sequence_adopted") and not kinds(records, "sequence_released")
    ran = {(r["job"], r["task"]): r["resources"] for r in kinds(records, "task_start")}
    assert ran[("J1", "T2")] == ["psi2"] and ("J1", "T3") in ran  # the site's own sequence ran


async def test_a_database_under_j_dists_grant_is_adopted_from_a_robot(tmp_path):
    """The other side of attack 4: a restarted J_Dist learns a granted database from a robot."""
    site = dataclasses.replace(chain_site(robots=2, jobs=1, tasks=3, seconds=0.1,
                                          extra={"distributor": {"neighbours": ["X1"]}}), deferred=("R1",))
    sec = SiteSecurity.ephemeral(site)
    db = {"version": 1, "edits": [[1, {"kind": "delete", "task": "T3"}]]}
    async with SiteRun(site, events_path=tmp_path / "ev.jsonl", security=sec) as run:
        jd = run.distributor
        assert jd is not None
        _anon, r1 = await attackers(sec, run.endpoint)
        try:
            grant = sec.guard("jdist").grant({"type": "sequence", "site": site.prefix, "id": "mu_seq-v1-1", "db": db})
            body = json.dumps(dict(db, agent="mu_seq-v1-1", grant=grant)).encode()

            async def stdb(_payload: bytes, _key: str) -> bytes:
                return body

            r1.serve(f"{site.prefix}/node/R1/stdb", stdb)
            await waits.served(jd.transport, f"{site.prefix}/node/R1/stdb")
            assert await jd.learn_edits("R1", timeout=3.0) == 1
        finally:
            for t in (_anon, r1):
                await t.close()


def test_a_restarted_teop_jdist_adopts_the_edit_the_hosts_keep_under_its_grant(tmp_path):
    """Item 2 across processes: ``teop jdist`` and ``teop host`` with their own keys; an
    operator's edit reaches the robots with J_Dist's grant, which their host keeps; a J_Dist
    restarted without --state adopts it from them, checking that grant."""
    from .test_daemons_tls import JOBS, SITE, _teop

    keys = tmp_path / "ca"
    init(keys, "teop/tlslab")
    issue(keys, "pc1", nodes=["R1", "R2", "X1"])
    issue(keys, "operator", roles=["operator"])
    sites = {}
    for pc in ("jdist", "pc1", "operator"):
        sites[pc] = tmp_path / f"site-{pc}.toml"
        sites[pc].write_text(SITE.format(keys=keys / pc))
    (tmp_path / "jobs.toml").write_text(JOBS)
    ep = f"tls/127.0.0.1:{free_port()}"
    first, second = tmp_path / "ev1.jsonl", tmp_path / "ev2.jsonl"
    procs: list[subprocess.Popen] = []

    def wait_for(path: Path, pred: Callable[[dict[str, Any]], bool], what: str, timeout: float = 30.0) -> None:
        waits.until_sync(lambda: path.exists() and any(pred(json.loads(line)) for line in path.read_text().splitlines()
                                                       if line.strip()), timeout, f"{what} in {path.name}", every=0.1)

    def stop(proc: subprocess.Popen) -> None:
        waits.stop([proc])

    try:
        procs.append(jdist := _teop("jdist", str(sites["jdist"]), "--listen", ep, "--events", str(first)))
        waits.started(jdist, ep, 30.0, "teop jdist")
        procs.append(_teop("host", str(sites["pc1"]), "--connect", ep, "--node", "R1", "--node", "R2",
                           "--node", "X1"))
        wait_for(first, lambda r: r["kind"] == "robot_joined" and r.get("robot") == "R2", "R2 joining")
        ed = subprocess.run([sys.executable, "-m", "teop_hw", "edit", "insert", "X", "--after", "T1", "--program",
                             '[{op = "sort"}]', "--resources", "psi2", "--duration", "0.1",
                             "--site", str(sites["operator"]), "--connect", ep],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert ed.returncode == 0, ed.stdout + ed.stderr
        for robot in ("R1", "R2"):
            wait_for(first, lambda r, robot=robot: r["kind"] == "sequence_updated" and r.get("robot") == robot
                     and r.get("version") == 1, f"version 1 on {robot}")
        stop(jdist)
        procs.append(_teop("jdist", str(sites["jdist"]), "--listen", ep, "--events", str(second)))
        wait_for(second, lambda r: r["kind"] == "sequence_adopted" and r.get("version") == 1,
                 "the new J_Dist adopting version 1")
        submit = subprocess.run([sys.executable, "-m", "teop_hw", "submit", str(tmp_path / "jobs.toml"),
                                 "--site", str(sites["operator"]), "--connect", ep, "--wait", "--timeout", "40"],
                                cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert submit.returncode == 0, submit.stdout + submit.stderr
    finally:
        for proc in reversed(procs):
            stop(proc)
    records = [json.loads(line) for line in second.read_text().splitlines()]
    assert not kinds(records, "message_refused")
    ran = [r["task"] for r in kinds(records, "task_start") if r["job"] == "order-1"]
    assert ran == ["T1", "X", "T2"], ran  # the edit the robots kept is the sequence that ran
    report = check_file(second)
    assert report.ok, report.violations


def test_zz_print_the_table():
    print()
    print(f"{'attack':<40} {'tried':>6} {'refused':>8} {'jobs done':>10} {'check clean':>12}")
    for name, tried, ref, done, clean in TABLE:
        print(f"{name:<40} {tried:>6} {ref:>8} {done:>10} {str(clean):>12}")
