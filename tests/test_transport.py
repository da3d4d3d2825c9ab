"""The transport over real Zenoh sessions on loopback: the guard hook, direct callbacks.

Each test opens its own router on a free 127.0.0.1 port and client sessions through the
public Transport.
"""

from __future__ import annotations

import asyncio
import socket
import threading
from typing import Any, AsyncIterator

import pytest

from teop_hw.errors import AgentRejected, MessageRejected
from teop_hw.transport import Outcome, Transport, open_session
from tests import waits

PREFIX = "teop/tr-test"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Tagged:
    """A toy guard: a sealed payload is ``tag|key|payload``; anything else is rejected."""

    def __init__(self, tag: bytes) -> None:
        self.tag = tag
        self.sealed: list[str] = []

    def seal(self, key: str, payload: bytes) -> bytes:
        self.sealed.append(key)
        return self.tag + b"|" + key.encode() + b"|" + payload

    def open(self, key: str, payload: bytes) -> bytes:
        head = self.tag + b"|" + key.encode() + b"|"
        if not payload.startswith(head):
            raise MessageRejected("bad tag")
        return payload[len(head):]


class Net:
    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.router: Any = None
        self.transports: list[Transport] = []

    async def open(self, **kw: Any) -> Transport:
        t = await Transport.open(PREFIX, connect=[self.endpoint], **kw)
        self.transports.append(t)
        return t


@pytest.fixture
async def net() -> AsyncIterator[Net]:
    n = Net()
    n.router = await asyncio.to_thread(open_session, mode="router", listen=[n.endpoint])
    try:
        yield n
    finally:
        await asyncio.gather(*(t.close() for t in n.transports), return_exceptions=True)
        await asyncio.to_thread(n.router.close)


_served = waits.served


async def test_guarded_sessions_seal_and_open_every_payload(net: Net) -> None:
    rejects: list[tuple[str, str]] = []
    a = await net.open(guard=Tagged(b"k1"))
    b = await net.open(guard=Tagged(b"k1"), on_reject=lambda k, r: rejects.append((k, r)))
    seen: list[bytes] = []

    async def echo(payload: bytes, _key: str) -> bytes:
        seen.append(payload)
        if payload == b"no":
            raise AgentRejected("not this one")
        return b"got " + payload

    b.serve(b.key("echo"), echo)
    await _served(a, a.key("echo"))
    answer = await a.ask(a.key("echo"), b"hello", timeout=2.0)
    assert answer.outcome is Outcome.ACKED and answer.payload == b"got hello"
    assert b"hello" in seen  # the handler saw the opened payload, not the sealed one
    refused = await a.ask(a.key("echo"), b"no", timeout=2.0)
    assert refused.outcome is Outcome.REFUSED and refused.reason == "not this one"
    assert await a.gather(a.key("echo"), b"all", timeout=2.0) == [(a.key("echo"), b"got all")]

    got: list[tuple[str, bytes]] = []
    b.subscribe(b.key("news", "*"), lambda k, p: got.append((k, p)))
    await waits.heard(lambda p: a.publish(a.key("news", "0"), p), lambda: [p for _k, p in got])
    got.clear()
    a.publish(a.key("news", "1"), b"fresh")
    await waits.until(lambda: got, 5.0, "the publication")
    assert got == [(a.key("news", "1"), b"fresh")]
    assert rejects == []


async def test_a_message_the_guard_rejects_is_dropped_and_reported(net: Net) -> None:
    rejects: list[tuple[str, str]] = []
    good = await net.open(guard=Tagged(b"k1"), on_reject=lambda k, r: rejects.append((k, r)))
    stranger = await net.open(guard=Tagged(b"other"))
    plain = await net.open()
    ran: list[bytes] = []

    async def handler(payload: bytes, _key: str) -> bytes:
        ran.append(payload)
        return b"ok"

    good.serve(good.key("inbox"), handler)
    await _served(plain, plain.key("inbox"))
    rejects.clear()
    answer = await stranger.ask(stranger.key("inbox"), b"forged", timeout=2.0)
    # The refusal is sealed with the receiver's key: the stranger cannot vouch for it.
    assert answer.outcome is Outcome.UNKNOWN and "refusal rejected" in answer.reason
    answer = await plain.ask(plain.key("inbox"), b"unsigned", timeout=2.0)
    assert answer.outcome is Outcome.REFUSED and answer.reason.endswith("rejected: bad tag")
    assert ran == []
    assert [k for k, _ in rejects] == [good.key("inbox")] * 2 and rejects[0][1] == "bad tag"

    rejects.clear()
    got: list[bytes] = []
    good.subscribe(good.key("beacon"), lambda _k, p: got.append(p))
    friend = await net.open(guard=Tagged(b"k1"))
    await waits.heard(lambda p: friend.publish(friend.key("beacon"), p), lambda: got)
    got.clear()
    plain.publish(plain.key("beacon"), b"spoofed")
    await waits.until(lambda: rejects, 5.0, "the rejection")
    assert got == [] and rejects == [(good.key("beacon"), "bad tag")]


async def test_query_callbacks_start_no_thread(net: Net) -> None:
    """Callbacks are direct (indirect=False): a query costs no Python thread."""
    a = await net.open()
    b = await net.open()

    async def handler(payload: bytes, _key: str) -> bytes:
        return payload

    b.serve(b.key("echo"), handler)
    await _served(a, a.key("echo"))
    before = threading.active_count()
    started = 0
    original = threading.Thread.start

    def counting(self: threading.Thread) -> None:
        nonlocal started
        started += 1
        original(self)

    threading.Thread.start = counting  # type: ignore[method-assign]
    try:
        for i in range(30):
            answer = await a.ask(a.key("echo"), str(i).encode(), timeout=2.0)
            assert answer.ok and answer.payload == str(i).encode()
    finally:
        threading.Thread.start = original  # type: ignore[method-assign]
    assert started == 0
    assert threading.active_count() <= before


async def test_handles_share_one_session_and_a_local_query_stays_in_the_process(net: Net) -> None:
    base = await net.open()
    sessions = Transport.sessions_open()
    a, b = base.share(), base.share()
    remote = await net.open()
    assert Transport.sessions_open() == sessions + 1  # `remote` only: handles open none
    ran: list[bytes] = []

    async def inbox(payload: bytes, _key: str) -> bytes:
        ran.append(payload)
        if payload == b"no":
            raise AgentRejected("full")
        return b"ack"

    b.serve(b.key("node", "B", "inbox"), inbox)
    sent = a.stats()["remote_asks"]
    answer = await a.ask(a.key("node", "B", "inbox"), b"agent", timeout=1.0)
    assert answer.ok and answer.payload == b"ack" and ran == [b"agent"]
    refused = await a.ask(a.key("node", "B", "inbox"), b"no", timeout=1.0)
    assert refused.outcome is Outcome.REFUSED and refused.reason == "full"
    stats = a.stats()
    assert stats["local_asks"] == 2 and stats["remote_asks"] == sent  # nothing went out
    await _served(remote, remote.key("node", "B", "inbox"))  # still reachable from outside
    with pytest.raises(Exception, match="already served"):
        a.serve(a.key("node", "B", "inbox"), inbox)

    # One subscriber per key expression, however many handles listen.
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
    await waits.until(lambda: got_a and got_b, 5.0, "the publication")
    assert got_a == [b"free"] and got_b == [b"free"]

    # A handle that closes takes only its own: B's inbox and token go, A still hears.
    seen: list[tuple[str, bool]] = []
    b.declare_token(b.key("alive", "node", "B"))
    a.watch_tokens(a.key("alive", "node", "*"), lambda k, alive: seen.append((k, alive)))
    late: list[tuple[str, bool]] = []
    await waits.until(lambda: seen, 5.0, "the token")
    base.watch_tokens(base.key("alive", "node", "*"), lambda k, alive: late.append((k, alive)))
    await waits.until(lambda: late, 5.0, "the token's history")
    assert late == [(b.key("alive", "node", "B"), True)]  # a later watcher learns what is there
    await b.close()
    await waits.until(lambda: (b.key("alive", "node", "B"), False) in seen, 5.0, "the token vanishing")
    gone = await a.ask(a.key("node", "B", "inbox"), b"agent", timeout=1.0)
    assert gone.outcome is Outcome.NO_RECEIVER
    remote.publish(remote.key("state", "R1"), b"busy")
    await waits.until(lambda: len(got_a) >= 2, 5.0, "the next publication")
    assert got_a == [b"free", b"busy"] and got_b == [b"free"]
    await a.close()
    await base.close()
    assert Transport.sessions_open() == sessions  # the last handle closed the session


async def test_a_local_receiver_that_answers_late_is_an_unknown_outcome(net: Net) -> None:
    base = await net.open()
    a, b = base.share(), base.share()
    took: list[bytes] = []
    go = asyncio.Event()

    async def slow(payload: bytes, _key: str) -> bytes:
        await go.wait()
        took.append(payload)  # it acts after the asker stopped waiting
        return b"ack"

    b.serve(b.key("slow"), slow)
    answer = await a.ask(a.key("slow"), b"x", timeout=0.1)
    assert answer.outcome is Outcome.UNKNOWN
    go.set()
    await waits.until(lambda: took == [b"x"], 5.0, "the late receiver acting")
    await a.close()
    await b.close()


async def test_a_site_spread_over_two_routers_reaches_across() -> None:
    """A router per PC: sessions on different routers linked router to router still query,
    publish and watch each other's tokens."""
    ep_a, ep_b = f"tcp/127.0.0.1:{_free_port()}", f"tcp/127.0.0.1:{_free_port()}"
    router_a = await asyncio.to_thread(open_session, mode="router", listen=[ep_a])
    router_b = await asyncio.to_thread(open_session, mode="router", listen=[ep_b], connect=[ep_a])
    ta = await Transport.open(PREFIX, connect=[ep_a])
    tb = await Transport.open(PREFIX, connect=[ep_b])
    try:
        async def handler(payload: bytes, _key: str) -> bytes:
            return b"A got " + payload

        ta.serve(ta.key("node", "A", "inbox"), handler)
        tokens: list[tuple[str, bool]] = []
        ta.watch_tokens(ta.key("alive", "node", "*"), lambda k, alive: tokens.append((k, alive)))
        got: list[bytes] = []
        ta.subscribe(ta.key("state", "*"), lambda _k, p: got.append(p))
        tb.declare_token(tb.key("alive", "node", "B"))
        await _served(tb, tb.key("node", "A", "inbox"))
        answer = await tb.ask(tb.key("node", "A", "inbox"), b"agent", timeout=2.0)
        assert answer.ok and answer.payload == b"A got agent"
        await waits.heard(lambda p: tb.publish(tb.key("state", "R0"), p), lambda: got)
        got.clear()
        tb.publish(tb.key("state", "R1"), b"free")
        await waits.until(lambda: got and tokens, 5.0, "the publication and the token")
        assert got == [b"free"] and tokens == [(tb.key("alive", "node", "B"), True)]
    finally:
        await ta.close()
        await tb.close()
        await asyncio.to_thread(router_b.close)
        await asyncio.to_thread(router_a.close)


async def test_gather_returns_every_reply_even_on_one_key(net: Net) -> None:
    """Two hosts claiming one node answer on the same key: both answers must arrive (Zenoh's
    default consolidation would keep one per key, and a twin would go unnoticed)."""
    a, b = await net.open(), await net.open()

    async def mine(_p: bytes, _k: str) -> bytes:
        return b"A"

    async def theirs(_p: bytes, _k: str) -> bytes:
        return b"B"

    a.serve(a.key("node", "R1", "owner"), mine)
    b.serve(b.key("node", "R1", "owner"), theirs)
    await _served(a, a.key("node", "R1", "owner"))

    async def both() -> bool:
        return len(await b.gather(b.key("node", "R1", "owner"), timeout=1.0)) == 2

    await waits.until(both, 10.0, "both owners answering")  # b's own queryable is local; a's travels
    for _ in range(10):
        got = sorted(p for _k, p in await b.gather(b.key("node", "R1", "owner"), timeout=1.0))
        assert got == [b"A", b"B"]


def test_session_config_shared_memory_limits_and_extra_settings() -> None:
    import json

    from teop_hw.errors import TransportError
    from teop_hw.transport import sessions_for, zenoh_config

    cfg = zenoh_config(mode="router", listen=["tcp/127.0.0.1:0"])
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False  # off unless asked
    cfg = zenoh_config(mode="router", shm=True, max_sessions=sessions_for(3000),
                       extra={"transport/unicast/max_links": "2"})
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is True
    assert json.loads(cfg.get_json("transport/unicast/max_sessions")) == 2 * 3000 + 64
    assert json.loads(cfg.get_json("transport/unicast/max_links")) == 2
    assert sessions_for(10) == 1000  # never below Zenoh's own default
    with pytest.raises(TransportError, match="transport/unicast/max_links"):
        zenoh_config(mode="client", extra={"transport/unicast/max_links": "not json"})
