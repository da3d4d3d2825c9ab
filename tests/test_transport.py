"""The transport over real Zenoh sessions on loopback: the guard hook, direct callbacks.

Each test opens its own router on a free 127.0.0.1 port and client sessions through the
public Transport.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from typing import Any, AsyncIterator

import pytest

from teop_hw.errors import AgentRejected, MessageRejected
from teop_hw.transport import Outcome, Transport, open_session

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


async def _served(t: Transport, key: str, timeout: float = 5.0) -> None:
    """Wait until a query on ``key`` finds a receiver (declarations propagate)."""
    end = time.monotonic() + timeout
    while (await t.ask(key, b"ping", timeout=1.0)).outcome is Outcome.NO_RECEIVER:
        assert time.monotonic() < end, f"nobody serves {key}"
        await asyncio.sleep(0.05)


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
    await asyncio.sleep(0.3)
    a.publish(a.key("news", "1"), b"fresh")
    end = time.monotonic() + 5
    while not got and time.monotonic() < end:
        await asyncio.sleep(0.02)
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
    await asyncio.sleep(0.3)
    plain.publish(plain.key("beacon"), b"spoofed")
    end = time.monotonic() + 5
    while not rejects and time.monotonic() < end:
        await asyncio.sleep(0.02)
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
