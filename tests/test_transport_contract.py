"""One contract, two wires: the same assertions run on the Zenoh transport (a real router on
127.0.0.1) and on the in-memory one, so a test that runs on memory tests what Zenoh would do.
The faults only the in-memory wire can inject (seeded delays and losses) are tested after."""

from __future__ import annotations

import asyncio
from typing import Any, AsyncIterator

import pytest

from teop_hw.checker import check_records
from teop_hw.errors import AgentRejected, MessageRejected, MigrationError
from teop_hw.memory_transport import MemoryNetwork, intersects
from teop_hw.migration import Delivery, hand_over
from teop_hw.runner import free_port
from teop_hw.transport import Outcome, Transport, open_session
from tests import waits
from tests.conftest import chain_site, kinds, memory_run

PREFIX = "teop/contract"


class Tagged:
    """A toy guard: a sealed payload is ``tag|key|payload``; anything else is rejected."""

    def __init__(self, tag: bytes) -> None:
        self.tag = tag

    def seal(self, key: str, payload: bytes) -> bytes:
        return self.tag + b"|" + key.encode() + b"|" + payload

    def open(self, key: str, payload: bytes) -> bytes:
        head = self.tag + b"|" + key.encode() + b"|"
        if not payload.startswith(head):
            raise MessageRejected("bad tag")
        return payload[len(head):]


class Wire:
    """Processes on one network: ``open()`` is a new process (a new session)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.network = MemoryNetwork(seed=7)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router: Any = None
        self.handles: list[Transport] = []

    async def open(self, **kw: Any) -> Transport:
        if self.kind == "zenoh":
            t = await Transport.open(PREFIX, connect=[self.endpoint], **kw)
        else:
            t = await self.network.open(PREFIX, **kw)
        self.handles.append(t)
        return t


@pytest.fixture(params=["zenoh", "memory"])
async def wire(request: pytest.FixtureRequest) -> AsyncIterator[Wire]:
    w = Wire(request.param)
    if w.kind == "zenoh":
        w.router = await asyncio.to_thread(open_session, mode="router", listen=[w.endpoint])
    try:
        yield w
    finally:
        await asyncio.gather(*(t.close() for t in w.handles), return_exceptions=True)
        if w.router is not None:
            await asyncio.to_thread(w.router.close)


async def test_a_query_is_acked_refused_or_finds_no_receiver(wire: Wire) -> None:
    a, b = await wire.open(), await wire.open()
    seen: list[bytes] = []

    async def inbox(payload: bytes, _key: str) -> bytes:
        seen.append(payload)
        if payload == b"no":
            raise AgentRejected("full")
        if payload == b"bad":
            raise ValueError("not an agent")
        return b"took " + payload

    assert (await a.ask(a.key("node", "B", "inbox"), b"x", timeout=1.0)).outcome is Outcome.NO_RECEIVER
    b.serve(b.key("node", "B", "inbox"), inbox)
    await waits.served(a, a.key("node", "B", "inbox"))
    seen.clear()
    answer = await a.ask(a.key("node", "B", "inbox"), b"agent", timeout=2.0)
    assert answer.outcome is Outcome.ACKED and answer.ok and answer.payload == b"took agent"
    refused = await a.ask(a.key("node", "B", "inbox"), b"no", timeout=2.0)
    assert refused.outcome is Outcome.REFUSED and refused.reason == "full" and not refused.ok
    assert (await a.ask(a.key("node", "B", "inbox"), b"bad", timeout=2.0)).reason == "not an agent"
    assert seen == [b"agent", b"no", b"bad"]
    assert await a.request(a.key("node", "B", "inbox"), b"again", timeout=2.0) == b"took again"
    with pytest.raises(MigrationError, match="refused: full"):
        await a.request(a.key("node", "B", "inbox"), b"no", timeout=2.0)
    with pytest.raises(MigrationError, match="no one answers"):
        await a.request(a.key("node", "C", "inbox"), b"x", timeout=1.0)
    await b.close()
    await waits.until(lambda: _no_receiver(a, a.key("node", "B", "inbox")), 10.0, "the inbox gone")


async def _no_receiver(t: Transport, key: str) -> bool:
    return (await t.ask(key, b"x", timeout=1.0)).outcome is Outcome.NO_RECEIVER


async def test_a_receiver_that_answers_late_is_an_unknown_outcome_and_still_acts(wire: Wire) -> None:
    a, b = await wire.open(), await wire.open()
    took: list[bytes] = []
    go = asyncio.Event()

    async def slow(payload: bytes, _key: str) -> bytes:
        if payload != b"ping":
            await go.wait()  # answers only after the asker stopped waiting
        took.append(payload)
        return b"ack"

    b.serve(b.key("slow"), slow)
    await waits.served(a, a.key("slow"))
    answer = await a.ask(a.key("slow"), b"x", timeout=0.2)
    assert answer.outcome is Outcome.UNKNOWN
    go.set()
    await waits.until(lambda: b"x" in took, 5.0, "the late receiver acting")
    # hand_over retries the same receiver after an unknown outcome, and is acked then.
    sent = await hand_over(a, a.key("slow"), b"y", timeout=2.0)
    assert sent.delivery is Delivery.ACKED and sent.attempts == 1


async def test_a_wildcard_queryable_answers_on_the_asked_key_and_gather_gets_every_reply(wire: Wire) -> None:
    a, b, c = await wire.open(), await wire.open(), await wire.open()

    async def state(_p: bytes, key: str) -> bytes:
        return key.rsplit("/", 1)[-1].encode()

    async def mine(_p: bytes, _k: str) -> bytes:
        return b"A"

    async def theirs(_p: bytes, _k: str) -> bytes:
        return b"B"

    b.serve(b.key("state", "*"), state)
    await waits.served(a, a.key("state", "R7"))
    assert (await a.ask(a.key("state", "R7"), b"", timeout=2.0)).payload == b"R7"
    a.serve(a.key("node", "R1", "owner"), mine)
    b.serve(b.key("node", "R1", "owner"), theirs)
    await waits.served(c, c.key("node", "R1", "owner"))

    async def both() -> list[bytes]:
        got = sorted(p for _k, p in await c.gather(c.key("node", "R1", "owner"), timeout=1.0))
        return got if got == [b"A", b"B"] else []

    await waits.until(both, 10.0, "both owners answering")
    for _ in range(5):  # two answers on one key, every time (no consolidation)
        assert sorted(p for _k, p in await c.gather(c.key("node", "R1", "owner"), timeout=1.0)) == [b"A", b"B"]
    assert await c.gather(c.key("node", "R9", "owner"), timeout=0.5) == []


async def test_handles_share_a_process_and_a_local_query_stays_in_it(wire: Wire) -> None:
    base = await wire.open()
    a, b = base.share(), base.share()
    remote = await wire.open()
    ran: list[bytes] = []

    async def inbox(payload: bytes, _key: str) -> bytes:
        ran.append(payload)
        return b"ack"

    b.serve(b.key("node", "B", "inbox"), inbox)
    assert a.local(a.key("node", "B", "inbox")) and not remote.local(remote.key("node", "B", "inbox"))
    sent = a.stats()["remote_asks"]
    answer = await a.ask(a.key("node", "B", "inbox"), b"agent", timeout=1.0)
    assert answer.ok and ran == [b"agent"]
    assert a.stats()["local_asks"] == 1 and a.stats()["remote_asks"] == sent
    await waits.served(remote, remote.key("node", "B", "inbox"))  # still reachable from outside
    with pytest.raises(Exception, match="already served"):
        a.serve(a.key("node", "B", "inbox"), inbox)
    assert a.session_local("pool", dict) is b.session_local("pool", dict)
    assert remote.session_local("pool", dict) is not a.session_local("pool", dict)
    await b.close()
    gone = await a.ask(a.key("node", "B", "inbox"), b"agent", timeout=1.0)
    assert gone.outcome is Outcome.NO_RECEIVER  # b took its inbox with it; a and base stay
    assert a.stats()["handles"] == 2


async def test_publications_reach_every_matching_subscriber_one_subscription_per_key_expression(wire: Wire) -> None:
    base = await wire.open()
    a, b = base.share(), base.share()
    remote = await wire.open()
    got_a: list[bytes] = []
    got_b: list[bytes] = []
    a.subscribe(a.key("state", "*"), lambda _k, p: got_a.append(p))
    b.subscribe(b.key("state", "*"), lambda _k, p: got_b.append(p))
    assert base.stats()["subscribers"] == 1
    await waits.heard(lambda p: remote.publish(remote.key("state", "R0"), p), lambda: got_b)
    await waits.until(lambda: got_a[-1:] == got_b[-1:], 5.0, "both listeners")
    got_a.clear()
    got_b.clear()
    remote.publish(remote.key("state", "R1"), b"free")
    remote.publish(remote.key("other", "R1"), b"elsewhere")
    await waits.until(lambda: got_a and got_b, 5.0, "the publication")
    base.publish(base.key("state", "R2"), b"mine")  # the publisher's own process hears it too
    await waits.until(lambda: len(got_a) == 2, 5.0, "a local publication")
    assert got_a == got_b == [b"free", b"mine"]
    await b.close()
    remote.publish(remote.key("state", "R1"), b"busy")
    await waits.until(lambda: len(got_a) == 3, 5.0, "the next publication")
    assert got_a == [b"free", b"mine", b"busy"] and got_b == [b"free", b"mine"]


async def test_liveliness_tokens_appear_vanish_and_a_late_watch_learns_what_is_there(wire: Wire) -> None:
    a, b = await wire.open(), await wire.open()
    seen: list[tuple[str, bool]] = []
    a.watch_tokens(a.key("alive", "node", "*"), lambda k, alive: seen.append((k, alive)))
    b.declare_token(b.key("alive", "node", "B"))
    await waits.until(lambda: seen, 5.0, "the token")
    assert seen == [(b.key("alive", "node", "B"), True)]
    assert await a.alive(a.key("alive", "node", "*")) == [a.key("alive", "node", "B")]
    late: list[tuple[str, bool]] = []
    b.watch_tokens(b.key("alive", "node", "*"), lambda k, alive: late.append((k, alive)))
    await waits.until(lambda: late, 5.0, "the token's history")
    assert late == [(b.key("alive", "node", "B"), True)]
    b.undeclare_token(b.key("alive", "node", "B"))
    await waits.until(lambda: len(seen) == 2, 5.0, "the token vanishing")
    assert seen[1] == (b.key("alive", "node", "B"), False)
    b.declare_token(b.key("alive", "node", "B"))
    await waits.until(lambda: len(seen) == 3, 5.0, "the token again")
    await b.close()  # a process that goes takes its tokens
    await waits.until(lambda: len(seen) == 4, 10.0, "the closed process's token")
    assert seen[2:] == [(a.key("alive", "node", "B"), True), (a.key("alive", "node", "B"), False)]
    assert await a.alive(a.key("alive", "node", "*")) == []


async def test_guarded_handles_seal_and_open_and_a_rejected_message_is_dropped_and_reported(wire: Wire) -> None:
    rejects: list[tuple[str, str]] = []
    good = await wire.open(guard=Tagged(b"k1"), on_reject=lambda k, r: rejects.append((k, r)))
    friend = await wire.open(guard=Tagged(b"k1"))
    stranger = await wire.open(guard=Tagged(b"other"))
    plain = await wire.open()
    ran: list[bytes] = []

    async def handler(payload: bytes, _key: str) -> bytes:
        ran.append(payload)
        return b"ok " + payload

    good.serve(good.key("inbox"), handler)
    await waits.served(friend, friend.key("inbox"))
    ran.clear()
    rejects.clear()
    answer = await friend.ask(friend.key("inbox"), b"hello", timeout=2.0)
    assert answer.ok and answer.payload == b"ok hello" and ran == [b"hello"]  # opened, not sealed
    assert await friend.gather(friend.key("inbox"), b"all", timeout=2.0) == [(friend.key("inbox"), b"ok all")]
    answer = await stranger.ask(stranger.key("inbox"), b"forged", timeout=2.0)
    # The refusal is sealed with the receiver's key: the stranger cannot vouch for it.
    assert answer.outcome is Outcome.UNKNOWN and "refusal rejected" in answer.reason
    answer = await plain.ask(plain.key("inbox"), b"unsigned", timeout=2.0)
    assert answer.outcome is Outcome.REFUSED and answer.reason.endswith("rejected: bad tag")
    assert ran == [b"hello", b"all"]
    await waits.until(lambda: len(rejects) == 2, 5.0, "the rejections reported")
    assert rejects == [(good.key("inbox"), "bad tag")] * 2

    got: list[bytes] = []
    rejects.clear()
    good.subscribe(good.key("beacon"), lambda _k, p: got.append(p))
    await waits.heard(lambda p: friend.publish(friend.key("beacon"), p), lambda: got)
    got.clear()
    plain.publish(plain.key("beacon"), b"spoofed")
    friend.publish(friend.key("beacon"), b"signed")
    await waits.until(lambda: got and rejects, 5.0, "the signed beacon and the rejection")
    assert got == [b"signed"] and rejects == [(good.key("beacon"), "bad tag")]


# -- the in-memory wire's injected faults ----------------------------------------------------------


async def _inbox_site(seed: int, **fault: Any) -> tuple[MemoryNetwork, Transport, Transport, list[bytes]]:
    net = MemoryNetwork(seed=seed)
    net.fault("**/inbox", **fault)
    a, b = await net.open(PREFIX), await net.open(PREFIX)
    took: list[bytes] = []

    async def inbox(payload: bytes, _key: str) -> bytes:
        if payload not in took:  # idempotent on the payload, as a host is on (agent, epoch, hop)
            took.append(payload)
        return b"ack"

    b.serve(b.key("inbox"), inbox)
    return net, a, b, took


async def test_a_delay_longer_than_the_timeout_is_unknown_while_the_receiver_acts() -> None:
    net, a, b, took = await _inbox_site(1, delay_s=0.15)
    answer = await a.ask(a.key("inbox"), b"late", timeout=0.1)
    assert answer.outcome is Outcome.UNKNOWN and took == []
    await waits.until(lambda: took == [b"late"], 2.0, "the delayed query arriving")
    answer = await a.ask(a.key("inbox"), b"in time", timeout=1.0)  # 0.3 s round trip < 1 s
    assert answer.ok
    await a.close()
    await b.close()


async def test_losses_are_seeded_a_lost_query_never_acts_a_lost_reply_did() -> None:
    net, a, _b, took = await _inbox_site(3, lose_queries=1.0)
    assert (await a.ask(a.key("inbox"), b"q", timeout=0.05)).outcome is Outcome.UNKNOWN
    assert took == [] and net.lost == 1
    net, a, _b, took = await _inbox_site(3, lose_replies=1.0)
    assert (await a.ask(a.key("inbox"), b"q", timeout=0.05)).outcome is Outcome.UNKNOWN
    assert took == [b"q"] and net.lost == 1

    async def outcomes(seed: int) -> list[str]:
        _net, a, _b, _took = await _inbox_site(seed, lose_queries=0.3, lose_replies=0.3)
        return [(await a.ask(a.key("inbox"), b"%d" % i, timeout=0.02)).outcome.value for i in range(40)]

    first = await outcomes(11)
    assert first == await outcomes(11)  # the same seed, the same losses
    assert first != await outcomes(12)
    assert 5 < first.count("unknown") < 35 and "acked" in first


async def test_hand_over_gets_an_agent_through_a_lossy_wire_exactly_once() -> None:
    net, a, _b, took = await _inbox_site(1, lose_queries=0.5, lose_replies=0.5)
    sent = await hand_over(a, a.key("inbox"), b"agent", timeout=0.02, retry_s=0.001, retry_max_s=0.005)
    assert sent.delivery is Delivery.ACKED and took == [b"agent"]
    assert sent.attempts > 1 and net.lost == sent.attempts - 1  # every unknown outcome was a loss


async def test_samples_can_be_delayed_and_lost_and_faults_heal() -> None:
    net = MemoryNetwork(seed=2)
    rule = net.fault("teop/contract/beacon/*", delay_s=0.05, lose_samples=0.5)
    a, b = await net.open(PREFIX), await net.open(PREFIX)
    got: list[bytes] = []
    b.subscribe(b.key("beacon", "*"), lambda _k, p: got.append(p))
    for i in range(40):
        a.publish(a.key("beacon", "R1"), b"%d" % i)
    assert got == []  # nothing before the delay
    await waits.until(lambda: len(got) == 40 - net.lost, 2.0, "the delayed samples")
    assert 5 < net.lost < 35
    net.heal(rule)
    a.publish(a.key("beacon", "R1"), b"clear")
    await waits.until(lambda: got[-1:] == [b"clear"], 1.0, "a sample on a healed wire")
    with pytest.raises(ValueError):
        net.fault(lose_queries=1.5)


def test_key_expressions_intersect_as_zenoh_says() -> None:
    assert intersects("a/*/c", "a/b/c") and intersects("a/**", "a") and intersects("a/**/d", "a/b/c/d")
    assert intersects("**", "x/y") and intersects("a/*", "a/**")
    assert not intersects("a/*", "a/b/c") and not intersects("a/*/c", "a/b/d") and not intersects("a/b", "a")


async def test_a_site_runs_on_the_in_memory_wire_without_a_zenoh_session() -> None:
    """What the memory wire is for: the distributor and the hosts, their whole protocol, and
    not one Zenoh session (so no router, no port)."""
    site = chain_site(robots=2, jobs=3, tasks=3, seconds=0.05)
    sessions = Transport.sessions_open()
    async with memory_run(site, events_path=None) as run:
        assert run.endpoint == "" and Transport.sessions_open() == sessions
        assert run.distributor.submit(site.jobs) == [j.id for j in site.jobs]
        assert await run.log.wait_finished({j.id for j in site.jobs}, timeout=30)
        await run.log.settle()
        records = list(run.log.records)
        assert Transport.sessions_open() == sessions
    report = check_records(records)
    assert report.ok, report.violations
    assert {r["job"] for r in kinds(records, "job_done")} == {j.id for j in site.jobs}
    assert kinds(records, "agent_hop")  # the agents walked the ring, hop by hop
