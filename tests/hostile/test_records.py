"""Issue 19's attacks 7, 8 and 15 on the site's records, by a session holding R1's stolen host key:
forged physical evidence, a telemetry or beacon that names a record's kind, and a flood of new
event streams. Each is refused and logged, the log stays clean (``teop check``) and every job
ends.

Run with ``-s`` to see the figures."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any, Callable

import pytest

from drivers import make_driver
from sim_backend.world_server import WorldServer
from teop_hw import events
from teop_hw.checker import check_file, check_records
from teop_hw.config import load_site, restrict_robots
from teop_hw.errors import MessageRejected
from teop_hw.events import EventLog
from teop_hw.runner import SiteRun, free_port
from teop_hw.security import SiteSecurity
from teop_hw.site_api import open_embedded
from teop_hw.transport import Transport, open_session

from .. import waits
from ..conftest import chain_site, kinds
from .conftest import attackers, refused

ROOT = Path(__file__).resolve().parents[2]
STREAMS = 3000


def _batch(source: str, stream: str, *records: dict[str, Any]) -> bytes:
    return json.dumps({"stream": f"{source}/{stream}", "source": source, "low": 1,
                       "records": [dict(r, id=f"{source}/{stream}/{i + 1}") for i, r in enumerate(records)]}).encode()


def _refusals(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Refusals as the guard reports them and as the log writes its own."""
    return [r for r in records if r["kind"] in ("message_rejected", "message_refused")]


async def test_forged_evidence_and_a_flood_of_streams_are_refused_logged_and_the_jobs_finish(tmp_path):
    site = chain_site(robots=3, jobs=4, tasks=3, seconds=0.3)
    sec = SiteSecurity.ephemeral(site)
    path = tmp_path / "ev.jsonl"
    p = site.prefix
    now = time.time()
    async with SiteRun(site, events_path=path, security=sec) as run:
        assert run.log is not None and run.distributor is not None
        anon, thief = await attackers(sec, run.endpoint)
        world = await sec.open_transport("world", connect=[run.endpoint])
        for t in (anon, thief, world):
            await waits.routed(t, f"{p}/alive/node/*")
        inbox = f"{p}/events/inbox"
        try:
            run.distributor.submit(site.jobs)
            # Attack 7: fabricated physical evidence, as R1 and as the world.
            collision = {"ts": now, "kind": "collision", "robots": ["R1", "R2"], "zone": "psi1"}
            shared = {"ts": now, "kind": "zone_shared", "robots": ["R2", "R3"], "zone": "psi2"}
            tries = [("R1", "e7.0", collision), ("R1", "e7.1", shared), ("world", "e7.2", collision),
                     ("R1", "e7.3", {"ts": now, "kind": "agent_returned", "agent": "J1:0:T1", "job": "J1"}),
                     ("R1", "e7.4", {"ts": now, "kind": "log_started", "site": p}),
                     ("R1", "e7.5", {"ts": now, "kind": "live_status", "status": {"jobs": {"J1": "done"}}})]
            for source, stream, rec in tries:
                before = len(_refusals(run.log.records))
                answer = await thief.ask(inbox, _batch(source, stream, rec), timeout=2.0)
                assert refused(answer), (source, rec["kind"], answer)
                await _logged(run, before)  # one at a time, under the guard's report budget: each one logged
            # The world's own key writes its records, and only those.
            poses = {"ts": now, "kind": "world_poses", "sim_time_s": 0.0, "robots": {}}
            assert (await world.ask(inbox, _batch("world", "w.0", poses), timeout=2.0)).ok
            start = {"ts": now, "kind": "task_start", "robot": "R1", "job": "J1", "task": "T1", "resources": ["psi1"]}
            assert refused(await world.ask(inbox, _batch("world", "w.1", start), timeout=2.0))
            # Attack 15: a new stream a batch, 3,000 of them.
            before = run.log.streams
            t0 = time.monotonic()
            answers = []
            for chunk in range(0, STREAMS, 100):
                answers += await asyncio.gather(*(
                    thief.ask(inbox, _batch("R1", f"flood.{i}", {"ts": time.time(), "kind": "noise", "robot": "R1"}),
                              timeout=5.0) for i in range(chunk, chunk + 100)))
            flood_s = time.monotonic() - t0
            accepted = sum(1 for a in answers if a.ok)
            after = run.log.streams
            assert after - before <= events.STREAMS_PER_SOURCE, (before, after)
            assert accepted <= events.STREAMS_PER_SOURCE and STREAMS - accepted == sum(1 for a in answers if refused(a))
            # R1's own streams were there before the flood: its records still reach the log.
            assert await run.log.wait_finished({"J1", "J2", "J3", "J4"}, timeout=60)
            await run.log.settle(quiet_s=0.3)
        finally:
            for t in (anon, thief, world):
                await t.close()
    records = [json.loads(line) for line in path.read_text().splitlines()]
    assert {r["job"] for r in kinds(records, "job_done")} == {"J1", "J2", "J3", "J4"}
    assert not kinds(records, "collision") and not kinds(records, "zone_shared")
    assert not [r for r in records if r["kind"] in ("agent_returned", "log_started") and r["id"].startswith("R1/")]
    assert not [r for r in records if r["kind"] == "task_start" and r["id"].startswith("world/")]
    assert kinds(records, "world_poses"), "the world's key could not write its own records"
    assert {r["robot"] for r in kinds(records, "task_start")} >= {"R1"}  # R1's real work is logged
    rejected = [r for r in _refusals(records) if "new stream" not in r["reason"]]
    reasons = " | ".join(r["reason"] for r in rejected)
    for text in ("may not write collision records as 'R1' (only 'world' writes them)",
                 "may not write zone_shared records as 'R1'", "may not write records of 'world'",
                 "may not write agent_returned records as 'R1' (only 'jdist' writes them)",
                 "may not write log_started records", "the world writes only its own records",
                 "live_status record (a console's own kind, never logged)"):
        assert text in reasons, text
    assert {r["signer"] for r in rejected} >= {"R1", "world"}
    flood = [r for r in kinds(records, "message_refused") if "new stream" in r["reason"]]
    assert flood and all(r["signer"] == "R1" and r["key"].endswith("events/inbox") for r in flood)
    assert sum(1 + r["suppressed"] for r in flood) <= STREAMS - accepted
    report = check_file(path)
    assert report.ok, report.violations
    # The same evidence planted in the file (as a log without a guard would take it): the checker
    # counts none of it, and says so; J4's job_done written by R1 does not end J4.
    end = records[-1]["ts"]
    planted = [r for r in records if not (r["kind"] == "job_done" and r["job"] == "J4")] + [
        {"ts": end, "kind": "collision", "robots": ["R1", "R2"], "zone": "psi1", "id": "R1/plant.0/1"},
        {"ts": end, "kind": "zone_shared", "robots": ["R2", "R3"], "zone": "psi2", "id": "R2/plant.0/1"},
        {"ts": end, "kind": "job_done", "job": "J4", "id": "R1/plant.0/2"}]
    forged = check_records(planted).violations
    assert len([v for v in forged if "written by host" in v]) == 3, forged
    assert not [v for v in forged if "physical safety" in v], forged
    assert [v for v in forged if "nothing lost" in v and "J4" in v], forged
    print(f"\nattack 15: {STREAMS} new streams in {flood_s:.1f} s: {accepted} accepted, {STREAMS - accepted} refused; "
          f"the log remembers {after} streams (before the flood {before}); "
          f"{len(flood)} message_refused records (+{sum(r['suppressed'] for r in flood)} counted)")
    print(f"attack 7: {len(rejected)} refusals logged; jobs done {len(kinds(records, 'job_done'))}/4, check clean")


def _signed(tmp_path: Path) -> Any:
    text = (ROOT / "configs" / "paper-warehouse-timed.toml").read_text()
    (tmp_path / "site.toml").write_text(text + f'\n[security]\nmode = "sign"\nkeys = "{tmp_path / "keys"}"\n')
    return load_site(tmp_path / "site.toml")


async def _until_finished(run: Any, jobs: int, timeout: float = 90.0) -> None:
    await waits.until(lambda: len(run.log.finished) >= jobs, timeout, f"{jobs} jobs finished", every=0.2)


async def _logged(run: Any, before: int) -> None:
    """Until more refusals are in the log than ``before``."""
    await waits.until(lambda: len(_refusals(run.log.records)) > before, 10.0, "the refusal logged")


async def _refused_publication(run: Any, send: Callable[[], None], text: str, timeout: float = 20.0) -> None:
    """Publish again until the log holds a refusal naming ``text`` (the first may find no route yet)."""
    def logged() -> bool:
        if any(text in r["reason"] for r in _refusals(run.log.records)):
            return True
        send()
        return False

    await waits.until(logged, timeout, f"a refusal naming {text!r}", every=0.2)


async def test_telemetry_and_beacons_cannot_set_a_record_kind_or_speak_for_other_robots(tmp_path):
    """Attack 8: R1's key puts ``kind: job_done`` in telemetry and ``job_failed`` in its beacon,
    and telemetry for R2: the console shows none of it and logs the refusals."""
    site = _signed(tmp_path)
    first, second = (j.id for j in site.jobs[:2])
    async with open_embedded(site, events_path=tmp_path / "ev.jsonl", time_scale=0.1) as (control, run):
        assert run.security is not None and run.log is not None
        anon, thief = await attackers(run.security, run.endpoint)
        p = site.prefix
        try:
            fakes = [("telemetry/robots", {"kind": "job_done", "job": first, "robots": {}}, "telemetry with 'kind'"),
                     ("telemetry/robots", {"robots": {"R2": {"battery_mv": 1, "link": "forged"}}}, "telemetry of 'R2'"),
                     ("telemetry/robots", {"robots": {}, "sim_time_s": 1e6}, "the world's sim_time_s"),
                     ("state/R1", {"robot": "R1", "kind": "job_failed", "job": second, "reason": "forged",
                                   "state": None, "busy": False, "accepting": True}, "a beacon with 'kind'"),
                     ("state/R1", {"robot": "R1", "state": None, "busy": False, "id": "jdist/x.0/1"},
                      "a beacon with 'id'")]
            for key, d, text in fakes:  # one at a time, under the guard's report budget: each refusal logged
                await _refused_publication(run, lambda key=key, d=d: thief.publish(f"{p}/{key}", json.dumps(d).encode()),
                                           text)
            state = control.events.state
            assert state.jobs[first].status not in ("done", "failed"), state.jobs[first]
            assert state.jobs[second].status != "failed", state.jobs[second]
            assert state.robots["R2"].battery_mv != 1 and state.robots["R2"].link != "forged"
            assert state.sim_time_s != 1e6
            await _until_finished(run, len(site.jobs))
            await run.log.settle(quiet_s=0.3)
            records = list(run.log.records)
        finally:
            for t in (anon, thief):
                await t.close()
    assert len(kinds(records, "job_done")) == len(site.jobs)
    reasons = " | ".join(r["reason"] for r in _refusals(records) if r["signer"] == "R1")
    for text in ("telemetry with 'kind'", "telemetry of 'R2'", "the world's sim_time_s",
                 "a beacon with 'kind'", "a beacon with 'id'"):
        assert text in reasons, text
    assert check_file(tmp_path / "ev.jsonl").ok


async def test_the_console_keeps_its_own_kind_for_beacons_and_telemetry_on_a_plain_site(tmp_path):
    """Without keys anyone may publish; still no payload sets a record's kind in the console."""
    site = load_site(ROOT / "configs" / "paper-warehouse-timed.toml")
    first = site.jobs[0].id
    async with open_embedded(site, events_path=tmp_path / "ev.jsonl", time_scale=0.1) as (control, run):
        assert run.log is not None
        t = await Transport.open(site.prefix, connect=[run.endpoint])
        try:
            state = control.events.state

            def sent_and_seen() -> bool:  # again until it arrives: the first may find no route yet
                t.publish(f"{site.prefix}/telemetry/robots",
                          json.dumps({"kind": "job_done", "job": first, "robots": {"R1": {"link": "seen"}}}).encode())
                t.publish(f"{site.prefix}/state/R2", json.dumps({"robot": "R2", "kind": "job_failed", "job": first,
                                                                 "state": None, "busy": False}).encode())
                return state.robots["R1"].link == "seen"

            await waits.until(sent_and_seen, 10.0, "the telemetry arriving", every=0.1)  # as telemetry
            assert state.jobs[first].status not in ("done", "failed")
        finally:
            await t.close()
        await _until_finished(run, len(site.jobs))


async def test_a_new_stream_waits_for_an_idle_one_to_be_forgotten(tmp_path, monkeypatch):
    """The log's bound on streams by count and time: at the bound a new stream is refused (and
    logged) until one has been silent for ``STREAM_IDLE_S``; then the oldest is forgotten."""
    monkeypatch.setattr(events, "STREAMS_PER_SOURCE", 3)
    monkeypatch.setattr(events, "STREAM_IDLE_S", 1.0)
    site = chain_site(robots=1, jobs=0)
    async with SiteRun(site, events_path=tmp_path / "ev.jsonl") as run:
        assert run.log is not None
        t = await Transport.open(site.prefix, connect=[run.endpoint])
        try:
            inbox = f"{site.prefix}/events/inbox"

            async def send(stream: str, n: int = 1) -> bool:
                rec = {"ts": time.time(), "kind": "noise", "n": n}
                return (await t.ask(inbox, json.dumps({"stream": f"RX/{stream}", "source": "RX", "low": n,
                                                       "records": [dict(rec, id=f"RX/{stream}/{n}")]}).encode(),
                                    timeout=2.0)).ok

            assert all([await send("a"), await send("b"), await send("c")])
            assert not await send("d")  # three streams of RX, none silent yet
            await asyncio.sleep(0.6)  # the behaviour under test: time passes, a falls silent
            assert await send("b", 2) and await send("c", 2)  # b and c keep talking
            await asyncio.sleep(0.5)  # the behaviour under test: a has been silent 1.1 s, b and c 0.5 s
            assert await send("d")  # a is forgotten to make room
            assert not await send("e")
            assert run.log.streams <= 3 + 3  # RX's three, the site's own sinks
            refusals = kinds(list(run.log.records), "message_refused")
        finally:
            await t.close()
    assert refusals and "'RX' writes 3 streams, none silent for 1 s" in refusals[0]["reason"]
    assert refusals[0]["key"].endswith("events/inbox")


async def test_a_stream_cannot_make_the_log_remember_unbounded_gaps(tmp_path, monkeypatch):
    """One stream leaving gaps (ids 2, 4, 6 ... never 1, 3, 5) would grow the set of ids the
    log remembers above its floor: past ``SEEN_ABOVE_MAX`` the batch is refused."""
    monkeypatch.setattr(events, "SEEN_ABOVE_MAX", 50)
    site = chain_site(robots=1, jobs=0)
    async with SiteRun(site, events_path=tmp_path / "ev.jsonl") as run:
        assert run.log is not None
        t = await Transport.open(site.prefix, connect=[run.endpoint])
        try:
            inbox = f"{site.prefix}/events/inbox"
            recs = [{"ts": time.time(), "kind": "noise", "id": f"RX/gaps/{2 * i + 2}"} for i in range(60)]
            gaps = await t.ask(inbox, json.dumps({"stream": "RX/gaps", "source": "RX", "low": 0,
                                                  "records": recs}).encode(), timeout=2.0)
            run_ok = await t.ask(inbox, json.dumps({"stream": "RX/run", "source": "RX", "low": 1, "records": [
                {"ts": time.time(), "kind": "noise", "id": f"RX/run/{i + 1}"} for i in range(500)]}).encode(),
                timeout=2.0)
            written = list(run.log.records)
        finally:
            await t.close()
    assert refused(gaps) and "ids unwritten below its highest" in gaps.reason
    assert run_ok.ok  # 500 ids in a row leave no gap
    assert not [r for r in written if r.get("id", "").startswith("RX/gaps/")]
    assert len([r for r in written if r.get("id", "").startswith("RX/run/")]) == 500



async def test_the_worlds_own_key_writes_the_physical_records_of_a_signed_site(tmp_path):
    """``teop world`` on a signed site: its collision, links and summary reach the log under the
    world's key (the one source the log takes them from), as the unsigned world's do."""
    site = load_site(ROOT / "configs" / "paper-warehouse.toml")
    sec = SiteSecurity.ephemeral(site)
    path = tmp_path / "ev.jsonl"
    sock = tmp_path / "w.sock"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = await asyncio.to_thread(open_session, mode="router", listen=[endpoint])
    base = Transport(site.prefix, router, asyncio.get_running_loop())
    log = EventLog(sec.share(base, "log"), path)
    log.start()
    srv = WorldServer(site, sock, time_scale=0.05, poses_every_s=0, connect=[endpoint], security=sec)
    await srv.start()
    r1 = make_driver("world", "R1", {"socket": str(sock), "slot": 1})
    r2 = make_driver("world", "R2", {"socket": str(sock), "slot": 2})
    try:
        await r1.connect()
        await r2.connect()
        x, y, h = srv.world.robots["R2"].pose
        srv.world.place("R1", x, y - 14.0, h)  # nose to tail: the next step they touch
        for _ in range(10):
            await r1.set_wheel_speeds(60, 60)
            await r1.control_tick()
        await r1.close()
        await r2.close()
        await srv.close()  # flushes, with the world's summary
        await log.settle()
    finally:
        await r1.close()
        await r2.close()
        await srv.close()
        log.close()
        await base.close()
    records = [json.loads(line) for line in path.read_text().splitlines()]
    collision = next(r for r in records if r["kind"] == "collision")
    assert sorted(collision["robots"]) == ["R1", "R2"] and collision["id"].startswith("world/")
    assert [r["kind"] for r in records].count("world_link") == 4
    assert any(r["kind"] == "world_summary" for r in records)
    assert not _refusals(records)


async def test_the_log_never_writes_a_consoles_own_kind(tmp_path):
    """A ``live_status`` in the log would reach every console as J_Dist's status: even on a
    site without keys the log writes none (the rest of the batch is written and acknowledged)."""
    site = chain_site(robots=1, jobs=0)
    async with SiteRun(site, events_path=tmp_path / "ev.jsonl") as run:
        assert run.log is not None
        t = await Transport.open(site.prefix, connect=[run.endpoint])
        try:
            forged = {"ts": time.time(), "kind": "live_status", "status": {"jobs": {"J1": "done"}}}
            noise = {"ts": time.time(), "kind": "noise"}
            answer = await t.ask(f"{site.prefix}/events/inbox", _batch("R1", "x.0", noise, forged), timeout=2.0)
            await run.log.settle(quiet_s=0.2)
            written = list(run.log.records)
        finally:
            await t.close()
    assert answer.ok
    assert [r["kind"] for r in written if r.get("id", "").startswith("R1/")] == ["noise"]
    refusal = kinds(written, "message_refused")
    assert refusal and "a console's own kind" in refusal[0]["reason"] and refusal[0]["signer"] == "R1"


async def test_a_follower_remembers_a_bounded_number_of_streams(tmp_path, monkeypatch):
    """A console following the log dedupes by stream too: past ``STREAMS_MAX`` it forgets the
    least recently used stream and still shows every record."""
    monkeypatch.setattr(events, "STREAMS_MAX", 20)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = await asyncio.to_thread(open_session, mode="router", listen=[endpoint])
    base = Transport("teop/follow", router, asyncio.get_running_loop())
    pub = await Transport.open("teop/follow", connect=[endpoint])
    ft = await Transport.open("teop/follow", connect=[endpoint])
    follower = EventLog(ft, None, follow=True)
    try:
        follower.start()
        await waits.heard(lambda probe: pub.publish("teop/follow/log/R0", json.dumps(
            {"ts": time.time(), "kind": probe.decode(), "id": f"R0/{probe.decode()}.0/1"}).encode()),
            lambda: [r["kind"].encode() for r in follower.records])
        probes = len(follower.records)
        for i in range(200):
            pub.publish("teop/follow/log/R1", json.dumps({"ts": time.time(), "kind": "noise",
                                                          "id": f"R1/s{i}.0/1"}).encode())
        await waits.until(lambda: len(follower.records) >= probes + 200, 10.0, "200 records followed")
        assert len(follower.records) == probes + 200 and follower.streams <= 20
    finally:
        await pub.close()
        await ft.close()
        await base.close()


def test_a_hosts_own_telemetry_and_beacon_pass_and_another_robots_do_not():
    """What ``teop host`` publishes for its own robots is taken; the same for another PC's robot,
    or with a record's field, is refused with the reason."""
    site = chain_site(robots=2, jobs=0)
    sec = SiteSecurity.ephemeral(site)
    r1, console = sec.guard("R1"), sec.guard("operator")
    p = site.prefix

    def opened(key: str, d: dict[str, Any]) -> str:
        try:
            console.open(f"{p}/{key}", r1.seal(f"{p}/{key}", json.dumps(d).encode()))
        except MessageRejected as exc:
            return exc.reason
        return "ok"

    assert opened("telemetry/robots", {"robots": {"R1": {"driver": "TimedRobot", "battery_mv": 7900}}}) == "ok"
    assert opened("state/R1", {"robot": "R1", "state": None, "busy": False, "accepting": True}) == "ok"
    assert "telemetry of 'R2'" in opened("telemetry/robots", {"robots": {"R2": {"battery_mv": 1}}})
    assert "with 'ts'" in opened("telemetry/robots", {"robots": {}, "ts": 1.0})
    assert "the state of 'R2'" in opened("state/R1", {"robot": "R2", "state": None, "busy": False})
    assert "may not speak for node R2" in opened("state/R2", {"robot": "R2", "state": None, "busy": False})


@pytest.mark.slow
async def test_in_the_physical_warehouse_forged_evidence_is_refused_and_the_physics_stays_clean(tmp_path):
    """Attack 7 on a signed site that runs in the pymunk world: R1's key writes a collision and
    a zone_shared; the log has only what the world saw (nothing), the world recorded no breach,
    the jobs end and the check is clean."""
    site = restrict_robots(load_site(ROOT / "configs" / "paper-warehouse.toml"), 2)
    sec = SiteSecurity.ephemeral(site)
    path = tmp_path / "ev.jsonl"
    jobs = {j.id for j in site.jobs[:2]}
    async with SiteRun(site, events_path=path, time_scale=0.02, security=sec) as run:
        assert run.log is not None and run.distributor is not None and run.world is not None
        anon, thief = await attackers(sec, run.endpoint)
        try:
            await waits.routed(thief, f"{site.prefix}/alive/node/*")
            run.distributor.submit(site.jobs[:2])
            inbox = f"{site.prefix}/events/inbox"
            for i, (source, kind) in enumerate((("R1", "collision"), ("R1", "zone_shared"), ("world", "zone_shared"))):
                rec = {"ts": time.time(), "kind": kind, "robots": ["R1", "R2"], "zone": "rack", "sim_time_s": 1.0}
                before = len(_refusals(run.log.records))
                assert refused(await thief.ask(inbox, _batch(source, f"w7.{i}", rec), timeout=2.0))
                await _logged(run, before)  # one at a time: each refusal is logged
            assert await run.log.wait_finished(jobs, timeout=240)
            await run.log.settle(quiet_s=0.3)
            breaches = list(run.world.breaches)
        finally:
            for t in (anon, thief):
                await t.close()
    records = [json.loads(line) for line in path.read_text().splitlines()]
    assert breaches == [] and not kinds(records, "collision") and not kinds(records, "zone_shared")
    assert {r["job"] for r in kinds(records, "job_done")} == jobs
    reasons = " | ".join(r["reason"] for r in _refusals(records) if r["signer"] == "R1")
    assert "may not write collision records as 'R1'" in reasons and "may not write records of 'world'" in reasons
    report = check_file(path)
    assert report.ok, report.violations
