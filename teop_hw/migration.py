"""The one hand-over: how an agent (or any message that must not be lost or doubled) goes
from one node to another. Hosts, the distributor and mu_seq all send through :func:`hand_over`.

The sender keeps the agent until the receiver acknowledged it. A timeout is *not* a
refusal: after an unknown outcome the very same payload (same agent, epoch and hop id) goes
to the very same receiver again, until the outcome is known or the receiver is declared
dead (its liveliness token is gone). The receiver is idempotent on (agent, epoch, hop id),
so a retry of a hand-over it already took is acknowledged without running the agent twice.
Only an outcome that proves nobody took the agent (``NO_RECEIVER`` before any unknown
outcome, or ``REFUSED``) lets the sender try another neighbour. A receiver that died with
the outcome unknown leaves the agent *in doubt*: the sender drops its copy and the
distributor decides, after the dead node's lease and a safety delay, whether to re-issue it
with a higher epoch (see :mod:`teop_hw.distributor`).

:class:`Liveness` is the sender's view of which nodes are up, from their liveliness tokens.
"""

from __future__ import annotations

import asyncio
import enum
import logging
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

from .standing_orders import FENCE_MEMORY
from .transport import Outcome, Transport

log = logging.getLogger(__name__)


class Delivery(enum.Enum):
    """The end of one hand-over, as the sender knows it."""

    ACKED = "acked"
    """The receiver owns it now."""
    REFUSED = "refused"
    """The receiver said no (with a reason); the sender still owns it."""
    NO_RECEIVER = "no receiver"
    """Nobody is there (no queryable, or its liveliness token is absent); the sender owns it."""
    IN_DOUBT = "in doubt"
    """The receiver died while the outcome was unknown: it may own a copy."""


@dataclass(frozen=True)
class HandOver:
    delivery: Delivery
    reply: bytes = b""
    reason: str = ""
    attempts: int = 1

    @property
    def ok(self) -> bool:
        return self.delivery is Delivery.ACKED


async def hand_over(transport: Transport, key: str, payload: bytes, *, timeout: float,
                    alive: Callable[[], bool] | None = None, give_up_s: float | None = None,
                    retry_s: float = 0.05, retry_max_s: float = 1.0) -> HandOver:
    """Deliver ``payload`` to the queryable on ``key``, retrying only the same receiver.

    ``alive`` says whether the receiver is still up (its liveliness token); without it the
    sender retries an unknown outcome until ``give_up_s`` (forever when None), which is
    right for the distributor, which restarts but never moves."""
    if alive is not None and not alive():
        return HandOver(Delivery.NO_RECEIVER, reason="not alive")
    doubt = False
    attempts = 0
    delay = retry_s
    started = time.monotonic()
    while True:
        attempts += 1
        answer = await transport.ask(key, payload, timeout=timeout)
        if answer.outcome is Outcome.ACKED:
            return HandOver(Delivery.ACKED, answer.payload, attempts=attempts)
        if answer.outcome is Outcome.REFUSED:
            return HandOver(Delivery.REFUSED, reason=answer.reason, attempts=attempts)
        if answer.outcome is Outcome.NO_RECEIVER and not doubt:
            return HandOver(Delivery.NO_RECEIVER, reason=answer.reason, attempts=attempts)
        # Unknown (or the receiver vanished after an unknown outcome): same receiver again.
        doubt = True
        if alive is not None and not alive():
            return HandOver(Delivery.IN_DOUBT, reason=f"receiver died ({answer.reason})",
                            attempts=attempts)
        if give_up_s is not None and time.monotonic() - started > give_up_s:
            return HandOver(Delivery.IN_DOUBT, reason=f"no outcome after {give_up_s:g} s ({answer.reason})",
                            attempts=attempts)
        log.debug("hand-over to %s: %s; retrying the same receiver", key, answer.reason)
        await asyncio.sleep(delay)
        delay = min(retry_max_s, delay * 2)


class Liveness:
    """Which of some liveliness tokens exist, kept current by a token watch."""

    def __init__(self) -> None:
        self._alive: set[str] = set()
        self._changed: asyncio.Event | None = None
        self._listeners: list[Callable[[str, bool], None]] = []

    def watch(self, transport: Transport, key_expr: str) -> None:
        transport.watch_tokens(key_expr, self._on_token)

    def listen(self, listener: Callable[[str, bool], None]) -> None:
        """``listener(name, alive)`` after every change (the set is already updated)."""
        self._listeners.append(listener)

    def _on_token(self, key: str, alive: bool) -> None:
        name = key.rsplit("/", 1)[-1]
        if alive:
            self._alive.add(name)
        else:
            self._alive.discard(name)
        if self._changed is not None:
            self._changed.set()
        for listener in self._listeners:
            listener(name, alive)

    def __contains__(self, name: object) -> bool:
        return name in self._alive

    def names(self) -> set[str]:
        return set(self._alive)

    async def wait_change(self, timeout: float) -> None:
        if self._changed is None:
            self._changed = asyncio.Event()
        self._changed.clear()
        try:
            await asyncio.wait_for(self._changed.wait(), timeout)
        except asyncio.TimeoutError:
            pass


class HopFilter:
    """The receiver's memory of hand-overs taken: (agent, incarnation, epoch) -> last hop id.

    Bounded by time and count so a long run does not grow it: an entry is forgotten once no
    hand-over of it came for ``window_s`` (a sender retries an unknown outcome within its ack
    timeout plus back-off, and only while this node's liveliness token stands, so a retry
    never comes later than that), and never more than ``size`` entries (oldest first). Time
    here is the filter's own clock, which a gap between calls advances by at most GAP_S: a
    node paused or cut off for minutes still knows, when it resumes, the hand-overs it took
    just before (the retries queued meanwhile are refused as retries, not taken again)."""

    GAP_S = 1.0

    def __init__(self, size: int = 50_000, window_s: float = 60.0) -> None:
        self._last: OrderedDict[tuple, tuple[int, float]] = OrderedDict()
        self._size = size
        self.window_s = window_s
        self._clock = 0.0
        self._wall = time.monotonic()

    def __len__(self) -> int:
        return len(self._last)

    def _now(self) -> float:
        wall = time.monotonic()
        self._clock += min(max(0.0, wall - self._wall), self.GAP_S)
        self._wall = wall
        return self._clock

    def taken(self, key: tuple, hop: int) -> bool:
        """True if a hand-over with this hop id (or a later one) was taken for ``key``."""
        now = self._now()
        self._expire(now)
        last = self._last.get(key)
        if last is None or hop > last[0]:
            return False
        self._last[key] = (last[0], now)  # a retry: keep it while retries come
        self._last.move_to_end(key)
        return True

    def take(self, key: tuple, hop: int) -> None:
        """Remember that the hand-over ``hop`` of ``key`` was taken."""
        now = self._now()
        self._last[key] = (hop, now)
        self._last.move_to_end(key)
        if len(self._last) > self._size:
            self._last.popitem(last=False)
        self._expire(now)

    def _expire(self, now: float) -> None:
        last, cut = self._last, now - self.window_s
        while last:
            key = next(iter(last))
            if last[key][1] >= cut:
                return
            del last[key]


__all__ = ["FENCE_MEMORY", "Delivery", "HandOver", "HopFilter", "Liveness", "hand_over"]
