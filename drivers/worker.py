"""One worker thread per robot for a blocking library (nxt-python, pyserial).

Neither library is thread-safe, and one robot's stuck read must not hold up another
robot's calls, so each robot gets its own thread (never a shared pool). Every call has a
timeout; a call that times out leaves its thread behind (the device read is bounded by
the device's own timeout, so the thread ends soon after) and the driver starts a new one.
"""

from __future__ import annotations

import asyncio
import queue
import threading
from typing import Any, Callable, TypeVar

T = TypeVar("T")
_Item = tuple[Callable[..., Any], tuple[Any, ...], asyncio.AbstractEventLoop, "asyncio.Future[Any]"]


def _settle(fut: "asyncio.Future[Any]", value: Any, exc: BaseException | None) -> None:
    if fut.done():  # the caller timed out or was cancelled
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(value)


class Worker:
    """A daemon thread running one robot's blocking calls in order."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._queue: queue.SimpleQueue[_Item | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    async def call(self, fn: Callable[..., T], *args: Any, timeout: float) -> T:
        """Run ``fn(*args)`` on the thread; raises TimeoutError after ``timeout`` seconds."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[T] = loop.create_future()
        self._queue.put((fn, args, loop, fut))
        return await asyncio.wait_for(fut, timeout)

    def stop(self) -> None:
        """Let the thread end after its current call."""
        self._queue.put(None)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            fn, args, loop, fut = item
            value: Any = None
            error: BaseException | None = None
            try:
                value = fn(*args)
            except BaseException as exc:  # handed to the awaiting caller, never lost here
                error = exc
            try:
                loop.call_soon_threadsafe(_settle, fut, value, error)
            except RuntimeError:  # the event loop is gone: nobody waits any more
                return
