"""Waiting on a condition instead of a fixed sleep: polls until it holds, fails loudly at the bound."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable
from typing import Any


async def until(cond: Callable[[], Any], timeout: float = 10.0, what: str = "condition", *,
                every: float = 0.02) -> Any:
    """The first truthy value of ``cond()``; an AssertionError naming ``what`` after ``timeout`` s."""
    end = time.monotonic() + timeout
    while not (value := cond()):
        assert time.monotonic() < end, f"{what} not reached in {timeout:g} s"
        await asyncio.sleep(every)
    return value


def listening(endpoint: str) -> bool:
    """Whether a ``tcp/HOST:PORT`` endpoint accepts a connection now (a daemon's router is up)."""
    host, _, port = endpoint.partition("/")[2].rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=0.5).close()
    except OSError:
        return False
    return True
