"""Issue 11's attacks, replayed against a signed site by a session with no key and one with a
stolen host key (R1's): each is refused, logged as ``message_rejected`` with its reason, and
the site's jobs still finish with a clean check.

Run with ``-s`` to see the attack table."""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

from teop_hw.checker import check_file
from teop_hw.events import records_of
from teop_hw.model import Job
from teop_hw.runner import SiteRun
from teop_hw.security import SiteSecurity
from teop_hw.transport import Transport

from .. import waits
from ..conftest import chain_site, kinds
from .conftest import agent, attackers, refused

EVIL = [{"task": "EVIL", "resources": ["psi1", "psi2", "psi3"], "program": [{"op": "wait", "seconds": 1e9}],
         "duration_s": 1e9}]
T2 = [{"task": "T2", "resources": ["psi2"], "program": [{"op": "sort"}], "duration_s": 0.2}]


def _mu_seq(prefix: str, version: int) -> bytes:
    return json.dumps({"v": 1, "type": "sequence", "id": "mu_seq-v999-1", "site": prefix,
                       "db": {"version": version, "edits": [[version, {"kind": "delete", "task": "T3"}]]},
                       "targets": ["R1", "R2", "R3"], "updated": [], "visits": {}, "hops": 0, "hop_seq": 1,
                       "released_ts": time.time(), "missed": [], "retries": 0}).encode()


def _batch(source: str, *records: dict[str, Any]) -> bytes:
    return json.dumps({"stream": f"{source}/evil.0", "source": source, "low": 1,
                       "records": [dict(r, id=f"{source}/evil.0/{i + 1}") for i, r in enumerate(records)]}).encode()


async def test_every_attack_of_the_issue_is_refused_logged_and_the_jobs_finish(tmp_path):
    site = chain_site(robots=3, jobs=4, tasks=3, seconds=0.2)
    sec = SiteSecurity.ephemeral(site)
    events = tmp_path / "ev.jsonl"
    p = site.prefix
    rows: list[tuple[str, str, str, str]] = []
    async with SiteRun(site, events_path=events, security=sec) as run:
        anon, thief = await attackers(sec, run.endpoint)
        follower = await sec.open_transport("operator", connect=[run.endpoint])
        naive = await Transport.open(p, connect=[run.endpoint])  # a follower without a guard
        followed: list[dict[str, Any]] = []
        naive_saw: list[bytes] = []
        follower.subscribe(f"{p}/log/**", lambda _k, b: followed.extend(records_of(b)))
        naive.subscribe(f"{p}/log/**", lambda _k, b: naive_saw.append(b))
        for t in (anon, thief, follower, naive):  # each session's declarations before it reached the router
            await waits.routed(t, f"{p}/alive/node/*")

        async def attempt(name: str, who: str, t: Transport, key: str, payload: bytes) -> None:
            answer = await t.ask(f"{p}/{key}", payload, timeout=2.0)
            assert refused(answer), (name, who, answer)
            reason = answer.reason.rsplit("rejected: ", 1)[-1][:90]
            rows.append((name, who, "refused", reason))
            # A guard logs at most 10 refusals a second (the flood below tests that); paced
            # under it, every refusal here must reach the log with its reason.
            await asyncio.sleep(0.15)  # the pacing is the point: under the budget, each refusal is logged

        try:
            # Before submission: a forged J4 agent with hop number 10^12 (duplicate-filter poisoning).
            for who, t in (("no key", anon), ("R1 key", thief)):
                await attempt("hop-number poisoning", who, t, "node/R2/inbox",
                              agent(p, "J4:0:T1", "J4", T2, hop_seq=10**12))
            run.distributor.submit(site.jobs)
            for who, t in (("no key", anon), ("R1 key", thief)):
                await attempt("forged agent EVIL to R3", who, t, "node/R3/inbox", agent(p, "EVIL:0:EVIL", "EVIL", EVIL))
                await attempt("forged agent EVIL to R2", who, t, "node/R2/inbox", agent(p, "EVIL:0:EVIL", "EVIL", EVIL))
                await attempt("forged release", who, t, "jdist/release",
                              json.dumps({"agent": "J1:0:T1", "epoch": 0, "inc": run.distributor.book.inc,
                                          "robot": "R2", "resources": ["psi1"]}).encode())
                await attempt("forged return of T2", who, t, "jdist/inbox",
                              agent(p, "J1:0:T2", "J1", T2, mode="returning", inc=run.distributor.book.inc,
                                    outcome={"ok": True, "robot": "R1"}))
                await attempt("mu_seq v999 delete T3", who, t, "node/R2/inbox", _mu_seq(p, 999))
                await attempt("forged job_done event", who, t, "events/inbox",
                              _batch("jdist", {"ts": time.time(), "kind": "job_done", "job": "J2"}))
                await attempt("non-event JSON in the log", who, t, "events/inbox", _batch("R1", {"robot": 5}))
                await attempt("control order pause", who, t, "jdist/control", b'{"op":"pause"}')
                await attempt("drain order to R2", who, t, "node/R2/control", b'{"op":"drain"}')
                await attempt("deeply nested JSON", who, t, "jdist/status", b"[" * 100_000 + b"]" * 100_000)
            # Replay: a message R1's key really signed, sent twice.
            assert thief.guard is not None
            sealed = thief.guard.seal(f"{p}/jdist/status", b"")
            first = await anon.ask(f"{p}/jdist/status", sealed, timeout=2.0)
            assert first.ok
            await attempt("replayed message", "R1 key (copy)", anon, "jdist/status", sealed)
            # Publications nobody answers: standing orders and the log's own stream.
            forged_orders = json.dumps({"version": 10**6, "inc": run.distributor.book.inc,
                                        "cancelled": ["J1", "J2", "J3", "J4"], "recalled": [], "fenced": []}).encode()
            forged_done = json.dumps({"ts": time.time(), "kind": "job_done", "job": "J3",
                                      "id": "jdist/evil.0/1"}).encode()
            for t in (anon, thief):
                t.publish(f"{p}/control/state", forged_orders)
                t.publish(f"{p}/log/jdist", forged_done)
            rows.append(("standing orders (cancel all) on control/state", "both", "dropped", "see log"))
            rows.append(("job_done on log/jdist (submit --wait)", "both", "dropped", "see log"))
            # Those two go through other sessions than the flood's: let them be refused and
            # logged before the flood spends the guards' report budget (10 a second).
            await waits.until(lambda: all(any(text in r.get("reason", "") for r in kinds(run.log.records, "message_rejected"))
                                          for text in ("may not speak for the distributor", "may not speak for the log")),
                              10.0, "both forged publications refused and logged")
            # A flood from both: the site keeps going.
            flood_end = time.monotonic() + 1.0
            sent = 0
            while time.monotonic() < flood_end:
                for _ in range(200):
                    anon.publish(f"{p}/control/state", b"{}")
                    thief.publish(f"{p}/state/R1", b'{"robot":"R1","state":null,"busy":true}')
                    sent += 2
                await asyncio.sleep(0)  # a yield, not a wait: the site runs between the flood's bursts
            rows.append(("flood", "both", f"{sent} messages in 1 s", "rate limit / not signed"))
            assert await run.log.wait_finished({"J1", "J2", "J3", "J4"}, timeout=60)
            run.distributor.submit([Job("late", site.jobs[0].sequences)])
            assert await run.log.wait_finished({"late"}, timeout=30)
            await run.log.settle(quiet_s=0.3)
        finally:
            for t in (anon, thief, follower, naive):
                await t.close()
    records = [json.loads(line) for line in events.read_text().splitlines()]
    done = {r["job"] for r in kinds(records, "job_done") if r["id"].startswith("jdist/")}
    assert done == {"J1", "J2", "J3", "J4", "late"}
    assert not [r for r in records if r["kind"] == "job_done" and not r["id"].startswith("jdist/")]
    assert not [r for r in records if r.get("robot") == 5 or r.get("task") == "EVIL" or r.get("job") == "EVIL"]
    starts = {(r["job"], r["task"]) for r in kinds(records, "task_start")}
    assert {(j, t) for j in ("J1", "J2", "J3", "J4") for t in ("T1", "T2", "T3")} <= starts  # T3 not deleted
    assert not kinds(records, "distributor_paused")
    rejected = kinds(records, "message_rejected")
    reasons = " | ".join(r["reason"] for r in rejected)
    for text in ("not signed", "hosts no neighbour of R3", "carries no grant", "does not host 'R2'",
                 "may not send to the distributor", "may not send to node R2", "nested deeper",
                 "replayed message", "may not speak for the distributor", "may not write records of 'jdist'",
                 "not an event", "may not speak for the log"):
        assert text in reasons, text
    assert {r["signer"] for r in rejected} >= {"", "R1"}
    assert all(r["key"] and r["node"] for r in rejected)
    report = check_file(events)
    assert report.ok, report.violations
    # The guarded follower saw only the log's own records; the naive one took the forgery.
    assert not [r for r in followed if r.get("id") == "jdist/evil.0/1"]
    assert [b for b in naive_saw if forged_done in b.split(b"\n")]
    print()
    print(f"{'attack':<48} {'attacker':<14} {'result':<22} reason")
    for name, who, result, reason in rows:
        print(f"{name:<48} {who:<14} {result:<22} {reason}")
    print(f"message_rejected records: {len(rejected)} (+{sum(r['suppressed'] for r in rejected)} suppressed)")
