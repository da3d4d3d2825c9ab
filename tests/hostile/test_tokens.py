"""Fake liveliness tokens on a signed site without TLS: a token carries no signature, so the
distributor admits a robot to its pool only once a signed lease renewal proves its host, and a
token for a node the site file does not have as a robot is refused and logged."""

from __future__ import annotations

import asyncio

from teop_hw.runner import SiteRun
from teop_hw.security import SiteSecurity

from .. import waits
from ..conftest import chain_site, kinds
from .conftest import attackers


async def _settle(check, timeout: float = 5.0) -> bool:
    return bool(await waits.until(check, timeout, "the pool settling", every=0.05))


async def test_fake_tokens_never_enter_the_pool(tmp_path):
    site = chain_site(robots=3, jobs=2, tasks=2, seconds=0.1)
    sec = SiteSecurity.ephemeral(site)
    async with SiteRun(site, events_path=tmp_path / "ev.jsonl", security=sec) as run:
        dist = run.distributor
        assert dist is not None and run.log is not None
        assert await _settle(lambda: dist.book.robots == {"R1", "R2", "R3"})
        await run.stop_host("R3")
        assert await _settle(lambda: "R3" not in dist.book.robots)
        anon, _thief = await attackers(sec, run.endpoint)
        p = site.prefix
        for fake in ("R3", "R9", "X1"):  # a site robot that is down, a stranger, a relay
            anon.declare_token(f"{p}/alive/robot/{fake}")
        await asyncio.sleep(1.5)  # the behaviour under test: nothing joins for longer than a lease renewal period
        assert dist.book.robots == {"R1", "R2"}, dist.book.robots
        ids = set(dist.submit(site.jobs))
        assert await run.log.wait_finished(ids, timeout=30)
        await run.log.settle()
        records = list(run.log.records)
        await anon.close()
        await _thief.close()
    rejected = [r for r in kinds(records, "message_rejected") if "liveliness token" in r.get("reason", "")]
    assert {r["key"].rsplit("/", 1)[-1] for r in rejected} == {"R9", "X1"}, rejected
    assert {r["robot"] for r in kinds(records, "task_start")} <= {"R1", "R2"}
    assert len(kinds(records, "job_done")) == 2 and not kinds(records, "job_failed")
