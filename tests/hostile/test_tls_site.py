"""A signed site over Zenoh TLS with mutual authentication and access control, its hosts on a
client session of their own (a second PC, as far as Zenoh can tell): jobs run; a session with
no certificate cannot connect; one with the hosts' stolen certificate and key cannot forge."""

from __future__ import annotations

import json

import pytest

from teop_hw.checker import check_file
from teop_hw.distributor import JobDistributor
from teop_hw.errors import TransportError
from teop_hw.events import EventLog
from teop_hw.keys import init, issue, load_pc, zenoh_tls
from teop_hw.runner import free_port, start_hosts, stop_hosts
from teop_hw.security import SiteGuard
from teop_hw.transport import Transport

from .. import waits
from ..conftest import chain_site, kinds


async def test_a_tls_site_runs_and_keeps_out_who_has_no_certificate(tmp_path):
    site = chain_site(robots=2, jobs=3, tasks=2, seconds=0.1)
    nodes = sorted(site.nodes)
    keys = tmp_path / "keys"
    init(keys, site.prefix)
    issue(keys, "pc1", nodes=nodes)
    dist_sec = load_pc(keys / "jdist", _plan(site))
    pc_sec = load_pc(keys / "pc1", _plan(site))
    ep = f"tls/127.0.0.1:{free_port()}"
    pcs = {"pc1": nodes}
    router = await Transport.open(site.prefix, mode="router", listen=[ep],
                                  extra=zenoh_tls(keys / "jdist", acl=True, plan=dist_sec.plan, pcs=pcs))
    events = tmp_path / "ev.jsonl"
    log = EventLog(dist_sec.share(router, "jdist"), events)
    log.start()
    dist = JobDistributor(site, dist_sec.share(router, "jdist"))
    await dist.start()
    pc = await Transport.open(site.prefix, connect=[ep], extra=zenoh_tls(keys / "pc1", acl=False))
    hosts = []
    try:
        hosts = await start_hosts(site, nodes, [ep], time_scale=1.0, transport=pc, security=pc_sec)
        await waits.until(lambda: {"R1", "R2"} <= dist.book.robots, 60.0, "R1 and R2 in the pool")
        with pytest.raises(TransportError):  # no certificate: no session at all
            await Transport.open(site.prefix, connect=[ep], extra={
                "transport/link/tls/root_ca_certificate": json.dumps(str(keys / "ca.crt"))})
        # The hosts' PC certificate and signing key stolen: TLS lets it in, the guard does not.
        thief = await Transport.open(site.prefix, connect=[ep], extra=zenoh_tls(keys / "pc1", acl=False),
                                     guard=SiteGuard(pc_sec.signer_for("R1"), pc_sec.trust, pc_sec.plan))
        try:
            dist.submit(site.jobs)
            answer = await thief.ask(site.prefix + "/jdist/control", b'{"op":"pause"}', timeout=2.0)
            assert answer.outcome.value == "refused" and "may not send to the distributor" in answer.reason
            bad = json.dumps({"stream": "jdist/x.0", "source": "jdist", "low": 1, "records": [
                {"ts": 1.0, "kind": "job_done", "job": "J1", "id": "jdist/x.0/1"}]}).encode()
            answer = await thief.ask(site.prefix + "/events/inbox", bad, timeout=2.0)
            assert answer.outcome.value == "refused" and "may not write records of 'jdist'" in answer.reason
            assert await log.wait_finished({"J1", "J2", "J3"}, timeout=30)
            # Replies pass the access control, on wildcard queries too (recovery's audit, the beacons).
            for node in nodes:
                custody = await dist.transport.gather(f"{site.prefix}/node/{node}/custody", timeout=1.0)
                assert [json.loads(p)["node"] for _k, p in custody] == [node]
            assert await dist.transport.gather(site.prefix + "/node/*/custody", timeout=1.0)
            assert await dist.transport.gather(site.prefix + "/state/*", timeout=1.0)
            await log.settle(quiet_s=0.3)
        finally:
            await thief.close()
    finally:
        await stop_hosts(hosts)
        await pc.close()
        await dist.stop()
        log.close()
        await router.close()
    records = [json.loads(line) for line in events.read_text().splitlines()]
    assert {r["job"] for r in kinds(records, "job_done")} == {"J1", "J2", "J3"}
    assert len(kinds(records, "task_end")) == 6
    assert kinds(records, "message_rejected")
    report = check_file(events)
    assert report.ok, report.violations


def _plan(site):
    from teop_hw.security import SitePlan

    return SitePlan.of(site)
