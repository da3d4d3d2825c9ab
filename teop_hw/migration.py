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
from typing import AbstractSet, Callable, Protocol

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


class Hopper(Protocol):
    """What :func:`send_agent` reads and writes of an agent (a mobile agent or mu_seq)."""

    id: str
    hop_seq: int
    hops: int

    def to_bytes(self) -> bytes: ...


@dataclass(frozen=True)
class Sent:
    """Where :func:`send_agent` left the agent: ``dst`` took it (or is in doubt), or None
    when every receiver it could try refused or was absent (the sender still owns it)."""

    dst: str | None
    result: HandOver | None = None

    @property
    def in_doubt(self) -> bool:
        return self.result is not None and self.result.delivery is Delivery.IN_DOUBT


TAKEN = frozenset({Delivery.ACKED, Delivery.IN_DOUBT})
"""The outcomes that end a walk to neighbours: the agent is theirs (or may be)."""
ANSWERED = TAKEN | {Delivery.REFUSED}
"""The outcomes that end a send to the distributor, which never moves: a refusal is its word."""

RETRY_S = (0.05, 2.0)  # back-off of a send that waits for an absent receiver: first and longest


async def send_agent(transport: Transport, agent: Hopper, choose: Callable[[AbstractSet[str]], str | None],
                     key_of: Callable[[str], str], *, timeout: float,
                     alive_of: Callable[[str], Callable[[], bool]] | None = None,
                     ends: AbstractSet[Delivery] = TAKEN, wait: bool = False, count_hop: bool = True,
                     skipped: Callable[[str, HandOver], None] | None = None) -> Sent:
    """Hand ``agent`` to the receiver ``choose(tried)`` names, the next one after each that
    proves it did not take it (refused, or nobody there), until one takes it or none is left.

    The hop bookkeeping is here: each receiver tried gets a new hop id (``hop_seq``) and
    counts a hop, taken back when that receiver did not take the agent; a retry of the same
    receiver (inside :func:`hand_over`, or in a later round after ``wait``) resends the same
    bytes, the same hop id. The in-doubt rule too: a receiver that died with the outcome
    unknown ends the walk (its copy may run; the caller reports the doubt). ``ends``: the
    outcomes that end the send (TAKEN, or ANSWERED for the distributor); ``wait``: when no
    receiver is left, back off and start again with all of them (the distributor restarts,
    never moves); ``count_hop``: False for a message that is no hop of the agent's walk
    (mu_seq's report home)."""
    sent: dict[str, bytes] = {}

    def payload_of(dst: str) -> bytes:
        agent.hops += int(count_hop)  # counted while under way; taken back if not taken
        if dst not in sent:
            agent.hop_seq += 1
            sent[dst] = agent.to_bytes()
        return sent[dst]

    def not_taken(dst: str, res: HandOver) -> None:
        agent.hops -= int(count_hop)  # that receiver did not take it: no hop happened
        log.debug("hop of %s to %s: %s (%s)", agent.id, dst, res.delivery.value, res.reason)
        if skipped is not None:
            skipped(dst, res)

    return await _deliver(transport, choose, key_of, payload_of, not_taken, timeout=timeout,
                          alive_of=alive_of, ends=ends, wait=wait, what=f"agent {agent.id}")


async def send_message(transport: Transport, key: str, payload: bytes, *, timeout: float,
                       what: str) -> HandOver:
    """Hand a message to the distributor, however long it is away (it restarts, never moves):
    an unknown outcome is retried as is, an absent distributor waited for; its refusal ends it."""
    sent = await _deliver(transport, only(key), lambda k: k, lambda _k: payload, lambda _k, _r: None,
                          timeout=timeout, ends=ANSWERED, wait=True, what=what)
    assert sent.result is not None  # with ``wait`` a send ends only with an answer
    return sent.result


async def _deliver(transport: Transport, choose: Callable[[AbstractSet[str]], str | None],
                   key_of: Callable[[str], str], payload_of: Callable[[str], bytes],
                   not_taken: Callable[[str, HandOver], None], *, timeout: float,
                   alive_of: Callable[[str], Callable[[], bool]] | None = None,
                   ends: AbstractSet[Delivery], wait: bool, what: str) -> Sent:
    """The one retry loop around :func:`hand_over` (see :func:`send_agent`)."""
    tried: set[str] = set()
    delay, warned = RETRY_S[0], False
    while True:
        dst = choose(tried)
        if dst is None:
            if not wait or not tried:
                return Sent(None)
            if not warned:
                log.warning("%s waits: %s is not reachable", what, ", ".join(sorted(tried)))
                warned = True
            await asyncio.sleep(delay)
            delay = min(RETRY_S[1], delay * 2)
            tried.clear()
            continue
        res = await hand_over(transport, key_of(dst), payload_of(dst), timeout=timeout,
                              alive=alive_of(dst) if alive_of is not None else None)
        if res.delivery in ends:
            return Sent(dst, res)
        tried.add(dst)
        not_taken(dst, res)


def only(dst: str) -> Callable[[AbstractSet[str]], str | None]:
    """The ``choose`` of a send to one receiver."""
    return lambda tried: None if dst in tried else dst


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


__all__ = ["ANSWERED", "FENCE_MEMORY", "TAKEN", "Delivery", "HandOver", "HopFilter", "Hopper", "Liveness", "Sent",
           "hand_over", "only", "send_agent", "send_message"]
