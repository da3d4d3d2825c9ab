"""Waiting on an event instead of a fixed sleep: each helper polls a condition until it holds and
fails loudly, naming what it waited for, at the bound. The polling sleeps of the tests live here.
"""

from __future__ import annotations

import asyncio
import inspect
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Collection, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from teop_hw.transport import Outcome

ROOT = Path(__file__).resolve().parent.parent


async def until(cond: Callable[[], Any], timeout: float = 10.0, what: str = "condition", *,
                every: float = 0.02) -> Any:
    """The first truthy value of ``cond()`` (awaited when it is a coroutine); an
    AssertionError naming ``what`` after ``timeout`` s."""
    end = time.monotonic() + timeout
    while True:
        value = cond()
        if inspect.isawaitable(value):
            value = await value
        if value:
            return value
        assert time.monotonic() < end, f"{what} not reached in {timeout:g} s"
        await asyncio.sleep(every)


def until_sync(cond: Callable[[], Any], timeout: float = 10.0, what: str = "condition", *,
               every: float = 0.05) -> Any:
    """:func:`until` for a test that is not a coroutine (it watches processes and files)."""
    end = time.monotonic() + timeout
    while not (value := cond()):
        assert time.monotonic() < end, f"{what} not reached in {timeout:g} s"
        time.sleep(every)
    return value


def listening(endpoint: str) -> bool:
    """Whether a ``tcp/HOST:PORT`` endpoint accepts a connection now (a daemon's router is up)."""
    host, _, port = endpoint.partition("/")[2].rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=0.5).close()
    except OSError:
        return False
    return True


async def served(transport: Any, key: str, timeout: float = 10.0) -> None:
    """Until a query on ``key`` finds a receiver (a queryable's declaration has reached the
    router); the receiver's handler sees one ``b"ping"`` for each try."""
    async def reached() -> bool:
        return (await transport.ask(key, b"ping", timeout=1.0)).outcome is not Outcome.NO_RECEIVER

    await until(reached, timeout, f"a receiver on {key}", every=0.05)


async def routed(transport: Any, key_expr: str, timeout: float = 10.0) -> list[str]:
    """Until ``transport``'s session sees a liveliness token matching ``key_expr`` through the
    router: it is connected, and what it declared before (subscribers, queryables) has reached
    the router, which takes one session's messages in order. The tokens seen."""
    return await until(lambda: transport.alive(key_expr), timeout, f"a token on {key_expr}", every=0.05)


async def heard(send: Callable[[bytes], Any], payloads: Callable[[], Collection[bytes]],
                timeout: float = 10.0, what: str = "a subscription") -> None:
    """Until a subscription is live end to end: ``send`` probes (``b"probe-1"``, ...) until one
    arrives among ``payloads()``, then waits for the last one sent, so no probe comes later."""
    end = time.monotonic() + timeout
    n = 0
    while True:
        n += 1
        probe = b"probe-%d" % n
        send(probe)
        step = time.monotonic() + 0.2
        while probe not in payloads() and time.monotonic() < step:
            await asyncio.sleep(0.01)
        if probe in payloads():
            return
        assert time.monotonic() < end, f"{what} not live in {timeout:g} s"


def teop(*args: str, cwd: Path | None = None, env: dict[str, str] | None = None,
         **popen: Any) -> subprocess.Popen:
    """``python -m teop_hw ARGS`` as a daemon (stdin closed)."""
    return subprocess.Popen([sys.executable, "-m", "teop_hw", *args], cwd=cwd or ROOT,
                            env={**os.environ, **(env or {})}, stdin=subprocess.DEVNULL, **popen)


def stop(procs: Sequence[subprocess.Popen], grace_s: float = 20.0) -> None:
    """Stop daemons one by one in this order as an operator would (SIGINT), killing one that
    outlives ``grace_s``."""
    for p in procs:
        if p.poll() is not None:
            continue
        p.send_signal(signal.SIGINT)
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@contextmanager
def daemons() -> Iterator[list[subprocess.Popen]]:
    """A list to start daemons into; on the way out each is stopped (SIGINT, then kill), the
    last started first (hosts before the distributor they drain to)."""
    procs: list[subprocess.Popen] = []
    try:
        yield procs
    finally:
        stop(procs[::-1])


def started(proc: subprocess.Popen, endpoint: str, timeout: float = 60.0, what: str = "") -> None:
    """Until a daemon's router accepts connections on ``endpoint`` (fails at once if it exits)."""
    def up() -> bool:
        assert proc.poll() is None, f"{what or proc.args} exited with {proc.returncode} before listening"
        return listening(endpoint)

    until_sync(up, timeout, f"{what or 'the daemon'} listening on {endpoint}", every=0.1)
