"""The loopback seam: a receiver whose acknowledgement comes after the sender's ack timeout.

R1's host runs in this process on a :class:`Transport` whose queryable on R1's inbox
answers late (a real Zenoh queryable that sleeps): either it takes the agent at once and
acknowledges 0.6 s later, or it stalls 0.6 s and then takes it. The ack timeout is 0.3 s.
J_Dist, the relay and R2 are real ``teop`` processes. Whatever the sender decides while
the outcome is unknown, no task may run twice and the checker must stay clean.
"""

from __future__ import annotations

import asyncio
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from drivers import make_driver
from teop_hw.host import Host
from teop_hw.transport import ReplyHandler, Transport

from .harness import CONFIGS, judge

JOBS = [f"J-{i}" for i in range(1, 5)]
ACK_TIMEOUT_S = 0.3
LATE_S = 0.6
STALLS = 2  # the first hand-over and its first retry are both late


class LateInbox(Transport):
    """A transport whose inbox queryable of one node answers its first STALLS queries late."""

    node = ""
    take_first = True
    stalls = STALLS
    delayed = 0

    def serve(self, key: str, handler: ReplyHandler) -> None:
        if not key.endswith(f"/{self.node}/inbox"):
            super().serve(key, handler)
            return

        async def late(payload: bytes, asked: str) -> bytes:
            if self.delayed >= self.stalls:
                return await handler(payload, asked)
            self.delayed += 1
            if self.take_first:  # owns the agent now, the ack is what is late
                reply = await handler(payload, asked)
                await asyncio.sleep(LATE_S)  # the injected fault: the ack is late
                return reply
            await asyncio.sleep(LATE_S)  # the whole receiver stalls, then takes it
            return await handler(payload, asked)

        super().serve(key, late)


def _site_with_short_ack(tmp: Path) -> Path:
    text = (CONFIGS / "fault-chain2.toml").read_text()
    assert "ack_timeout_s = 0.5\n" in text
    path = tmp / "late-ack.toml"
    path.write_text(text.replace("ack_timeout_s = 0.5\n", f"ack_timeout_s = {ACK_TIMEOUT_S}\n"))
    return path


@pytest.mark.parametrize("take_first", [True, False], ids=["ack-late", "take-late"])
async def test_a_late_acknowledgement_makes_no_second_copy(make_site, tmp_path, take_first):
    fs = make_site(_site_with_short_ack(tmp_path))
    await asyncio.to_thread(fs.start, [["X1"], ["R2"]])  # R1 is hosted here, behind the slow inbox
    site = fs.site
    transport = await LateInbox.open(site.prefix, connect=[fs.endpoint])
    transport.node, transport.take_first = "R1", take_first
    node = site.nodes["R1"]
    assert node.robot is not None
    host: Any = Host(site, node, transport, driver=make_driver(node.robot.driver, "R1", node.robot.options),
                     time_scale=1.0)
    try:
        await host.start()
        await asyncio.to_thread(fs.wait_alive, ["R1"], 15)
        sub = fs.submit(fs.jobs_file(len(JOBS)), timeout_s=20)
        res = await asyncio.to_thread(fs.submit_result, sub, 25)
    finally:
        await host.stop()
        await transport.close()
    v = await asyncio.to_thread(judge, fs, JOBS, res)
    assert transport.delayed == STALLS, f"only {transport.delayed} hand-overs reached R1: the fault never happened"
    starts = Counter((r["job"], r["task"]) for r in v.records if r["kind"] == "task_start")
    assert not {k: n for k, n in starts.items() if n > 1}, f"a late ack made a second copy run: {starts}"
    assert v.done == JOBS, f"nothing was lost, yet jobs failed: {v.failed}"
