"""An in-memory network for tests: the :class:`~teop_hw.transport.Transport` interface and its
four outcomes without a Zenoh router, with seeded, deterministic delays and losses.

A :class:`MemoryNetwork` stands for the router and the wire; :meth:`MemoryNetwork.open` gives
a handle on a new "process" (what :meth:`Transport.open` does with a Zenoh session), and
:meth:`MemoryTransport.share` gives more handles on that process. The rules are the Zenoh
transport's, so code under test cannot tell them apart:

- a query on a key served in the asker's own process runs the handler in process, unsealed;
- a query elsewhere goes to the first process that serves a matching key (``BEST_MATCHING``),
  sealed by the asker's guard and opened by the receiver's, and ends ``ACKED``, ``REFUSED``
  (marked as a handler's refusal), ``NO_RECEIVER`` (nothing serves it, or the receiver's guard
  dropped it unanswered) or ``UNKNOWN`` (lost, late, the receiver stopped mid-query, or a reply
  the asker's guard cannot vouch for);
- publications reach every matching subscriber, the publisher's process too, opened by each
  listener's guard; liveliness tokens are seen by every watch, a later watch gets the present
  ones first.

Faults are drawn from one ``random.Random(seed)`` in the order queries and publications are
made, so a test that makes them in the same order sees the same losses every run. A delay is
the time a message spends on the wire in each direction; a query whose round trip outlasts the
asker's timeout is ``UNKNOWN`` while the receiver still acts on it (as a late Zenoh reply).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Awaitable, Callable, TypeVar, cast

from .errors import MessageRejected, TransportError
from .transport import (
    REFUSAL,
    UNSIGNED_REPLIES_PER_S,
    Answer,
    Guard,
    Listener,
    Outcome,
    RejectHandler,
    ReplyHandler,
    TokenListener,
    Transport,
)

log = logging.getLogger(__name__)
_T = TypeVar("_T")
_REFUSAL_B = REFUSAL.encode()


@lru_cache(maxsize=4096)
def _meet(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    """Whether two Zenoh key expressions (as chunks) share a key: ``*`` is one chunk, ``**`` any."""
    if not a or not b:
        return all(c == "**" for c in a + b)
    if a[0] == "**":
        return _meet(a[1:], b) or _meet(a, b[1:])
    if b[0] == "**":
        return _meet(a, b[1:]) or _meet(a[1:], b)
    if a[0] == b[0] or "*" in (a[0], b[0]):
        return _meet(a[1:], b[1:])
    return False


def intersects(a: str, b: str) -> bool:
    """Whether key expressions ``a`` and ``b`` match a common key (Zenoh's ``intersects``)."""
    return _meet(tuple(a.split("/")), tuple(b.split("/")))


@dataclass(frozen=True)
class Fault:
    """What the wire does to messages on keys matching ``key_expr``: each direction waits
    ``delay_s`` plus up to ``jitter_s``; a query is lost with probability ``lose_queries``
    (the receiver never sees it), its reply with ``lose_replies`` (the receiver acted), a
    publication with ``lose_samples``."""

    key_expr: str = "**"
    delay_s: float = 0.0
    jitter_s: float = 0.0
    lose_queries: float = 0.0
    lose_replies: float = 0.0
    lose_samples: float = 0.0


@dataclass(frozen=True)
class _Fate:
    there_s: float = 0.0
    back_s: float = 0.0
    query_lost: bool = False
    reply_lost: bool = False


class MemoryNetwork:
    """The router and the wire of an in-memory site: what every process declared, and the
    faults injected on the way (:meth:`fault`), drawn from ``random.Random(seed)``."""

    def __init__(self, *, seed: int = 0) -> None:
        self._random = random.Random(seed)
        self._faults: list[Fault] = []
        self._processes: list[_Process] = []  # in the order they opened: the first server wins
        self._tokens: dict[str, int] = {}  # key -> handles declaring it
        self.delivered = 0  # queries that reached a handler in another process
        self.lost = 0  # messages the injected faults dropped

    def fault(self, key_expr: str = "**", *, delay_s: float = 0.0, jitter_s: float = 0.0,
              lose_queries: float = 0.0, lose_replies: float = 0.0, lose_samples: float = 0.0) -> Fault:
        """Add a fault on keys matching ``key_expr`` (faults on one key add up); returns it for :meth:`heal`."""
        for p in (lose_queries, lose_replies, lose_samples):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"a loss is a probability in [0, 1], not {p}")
        if delay_s < 0 or jitter_s < 0:
            raise ValueError("a delay is not negative")
        rule = Fault(key_expr, delay_s, jitter_s, lose_queries, lose_replies, lose_samples)
        self._faults.append(rule)
        return rule

    def heal(self, rule: Fault | None = None) -> None:
        """Remove one fault, or all of them."""
        if rule is None:
            self._faults.clear()
        else:
            self._faults.remove(rule)

    async def open(self, prefix: str, *, guard: Guard | None = None,
                   on_reject: RejectHandler | None = None) -> "MemoryTransport":
        """A handle on a new process of this network (a new Zenoh session, as it were)."""
        return MemoryTransport(prefix, self, asyncio.get_running_loop(), guard=guard, on_reject=on_reject)

    @property
    def processes(self) -> int:
        return len(self._processes)

    # -- the wire (used by the handles) ---------------------------------------------------------
    def _draw(self, p: float) -> bool:
        return p > 0.0 and self._random.random() < p

    def _delay(self, rules: list[Fault]) -> float:
        return sum(r.delay_s + (self._random.uniform(0.0, r.jitter_s) if r.jitter_s else 0.0) for r in rules)

    def _rules(self, key: str) -> list[Fault]:
        return [r for r in self._faults if intersects(r.key_expr, key)]

    def query_fate(self, key: str) -> _Fate:
        rules = self._rules(key)
        if not rules:
            return _Fate()
        return _Fate(self._delay(rules), self._delay(rules),
                     any(self._draw(r.lose_queries) for r in rules),
                     any(self._draw(r.lose_replies) for r in rules))

    def sample_fate(self, key: str) -> tuple[float, bool]:
        rules = self._rules(key)
        if not rules:
            return 0.0, False
        return self._delay(rules), any(self._draw(r.lose_samples) for r in rules)

    def server(self, key: str, asker: "_Process | None") -> "tuple[_Process, str] | None":
        """The first other process serving a key expression that matches ``key``."""
        for proc in self._processes:
            if proc is asker:
                continue
            for served in proc.served:
                if intersects(served, key):
                    return proc, served
        return None

    def servers(self, key_expr: str) -> "list[tuple[_Process, str]]":
        return [(proc, served) for proc in self._processes for served in proc.served
                if intersects(served, key_expr)]

    def publish(self, key: str, payload: bytes) -> None:
        delay, lost = self.sample_fate(key)
        if lost:
            self.lost += 1
            return
        for proc in list(self._processes):
            for key_expr, listeners in list(proc.subs.items()):
                if intersects(key_expr, key):
                    proc.deliver(listeners, key, payload, delay)

    def token(self, key: str, alive: bool) -> None:
        count = self._tokens.get(key, 0) + (1 if alive else -1)
        if count > 0:
            self._tokens[key] = count
        else:
            self._tokens.pop(key, None)
        if (count == 1 and alive) or (count <= 0 and not alive):  # only the edges are news
            for proc in list(self._processes):
                proc.token_changed(key, alive)

    def tokens(self, key_expr: str) -> list[str]:
        return sorted(k for k in self._tokens if intersects(key_expr, k))


class _Process:
    """One process on the network (a Zenoh session): what its handles declared."""

    def __init__(self, network: MemoryNetwork, loop: asyncio.AbstractEventLoop) -> None:
        self.network = network
        self.loop = loop
        self.handles = 0
        self.closed = False
        self.served: dict[str, tuple["MemoryTransport", ReplyHandler]] = {}
        self.subs: dict[str, list[tuple["MemoryTransport", Listener]]] = {}
        self.watches: dict[str, list[tuple["MemoryTransport", TokenListener]]] = {}
        self.shared: dict[tuple[str, str], Any] = {}
        self.local_asks = 0
        self.remote_asks = 0
        self._unsigned = (UNSIGNED_REPLIES_PER_S, time.monotonic())
        network._processes.append(self)

    def unsigned_reply(self) -> bool:
        """The Zenoh transport's budget of unsigned refusals a second (transport._Wire.unsigned_reply)."""
        tokens, at = self._unsigned
        now = time.monotonic()
        tokens = min(UNSIGNED_REPLIES_PER_S, tokens + (now - at) * UNSIGNED_REPLIES_PER_S)
        ok = tokens >= 1
        self._unsigned = (tokens - 1 if ok else tokens, now)
        return ok

    def deliver(self, listeners: list[tuple["MemoryTransport", Listener]], key: str, raw: bytes,
                delay: float) -> None:
        opened = []
        for handle, callback in list(listeners):
            if handle._guard is None:
                opened.append((handle, callback, raw))
                continue
            try:
                opened.append((handle, callback, handle._guard.open(key, raw)))
            except MessageRejected as exc:
                handle._rejected_off_loop(key, exc.reason)
        if opened:
            if delay > 0:
                self.loop.call_later(delay, self.fan_out, key, opened)
            else:
                self.loop.call_soon(self.fan_out, key, opened)

    def fan_out(self, key: str, opened: list[tuple["MemoryTransport", Listener, bytes]]) -> None:
        for handle, callback, payload in opened:
            if handle._closed:
                continue
            try:
                callback(key, payload)
            except Exception:  # one listener's bug must not starve the others
                log.exception("subscriber callback for %s failed", key)

    def token_changed(self, key: str, alive: bool) -> None:
        for key_expr, listeners in list(self.watches.items()):
            if intersects(key_expr, key):
                for handle, callback in list(listeners):
                    self.loop.call_soon(handle._token, callback, key, alive)


class MemoryTransport(Transport):
    """A :class:`Transport` whose wire is a :class:`MemoryNetwork`: everything typed as a
    Transport takes it. The outcome rules (``_run``, ``_acked``, ``_errored``, ``request``)
    are the Zenoh transport's own, inherited."""

    def __init__(self, prefix: str, network: MemoryNetwork, loop: asyncio.AbstractEventLoop, *,
                 guard: Guard | None = None, on_reject: RejectHandler | None = None,
                 process: _Process | None = None) -> None:
        # No Zenoh session: the base's __init__ is not called, every method touching it is overridden.
        self.prefix = prefix
        self.network = network
        self._proc = process if process is not None else _Process(network, loop)
        self._loop = loop
        self._guard = guard
        self._on_reject = on_reject
        self._served: list[str] = []
        self._msubs: list[tuple[str, tuple[MemoryTransport, Listener]]] = []
        self._mwatches: list[tuple[str, tuple[MemoryTransport, TokenListener]]] = []
        self._mtokens: set[str] = set()
        self._tasks: set[asyncio.Task] = set()
        self._closed = False
        self._proc.handles += 1

    @classmethod
    async def open(cls, prefix: str, *, network: MemoryNetwork | None = None,  # type: ignore[override]
                   guard: Guard | None = None, on_reject: RejectHandler | None = None,
                   **_zenoh: Any) -> "MemoryTransport":
        """A handle on a new process of ``network`` (a fresh network when None); Zenoh's
        session options (``connect``, ``mode``...) are accepted and mean nothing here."""
        return await (network or MemoryNetwork()).open(prefix, guard=guard, on_reject=on_reject)

    def share(self, *, guard: Guard | None = None, on_reject: RejectHandler | None = None,
              inherit: bool = True) -> "MemoryTransport":
        if self._proc.closed:
            raise TransportError("the in-memory session is closed")
        return MemoryTransport(self.prefix, self.network, self._loop,
                               guard=guard if guard is not None or not inherit else self._guard,
                               on_reject=on_reject if on_reject is not None or not inherit else self._on_reject,
                               process=self._proc)

    def session_local(self, name: str, factory: Callable[[], _T]) -> _T:
        key = (self.prefix, name)
        obj = self._proc.shared.get(key)
        if obj is None:
            obj = self._proc.shared[key] = factory()
        return cast(_T, obj)

    def drop_session_local(self, name: str, obj: Any) -> None:
        if self._proc.shared.get((self.prefix, name)) is obj:
            del self._proc.shared[(self.prefix, name)]

    @staticmethod
    def sessions_open() -> int:
        """Zenoh sessions open in this process: an in-memory handle opens none."""
        return Transport.sessions_open()

    def stats(self) -> dict[str, int]:
        p = self._proc
        return {"handles": p.handles, "served": len(p.served), "subscribers": len(p.subs),
                "watches": len(p.watches), "local_asks": p.local_asks, "remote_asks": p.remote_asks}

    def local(self, key: str) -> bool:
        return key in self._proc.served

    # -- queries -------------------------------------------------------------------------------
    def serve(self, key: str, handler: ReplyHandler) -> None:
        if self._closed:
            raise TransportError(f"cannot serve {key}: the transport is closed")
        if key in self._proc.served:
            raise TransportError(f"{key} is already served in this process")
        self._proc.served[key] = (self, handler)
        self._served.append(key)

    async def ask(self, key: str, payload: bytes, *, timeout: float) -> Answer:
        if self._closed:
            return Answer(Outcome.UNKNOWN, reason="transport closed")
        local = self._proc.served.get(key)
        if local is not None:
            self._proc.local_asks += 1
            return await self._run_local(local, key, payload, timeout)
        self._proc.remote_asks += 1
        found = self.network.server(key, self._proc)
        if found is None:
            return Answer(Outcome.NO_RECEIVER, reason="no one answers")
        fate = self.network.query_fate(key)
        fut: asyncio.Future[Answer] = self._loop.create_future()
        # The wire's task, not the asker's: a receiver acts on a query its asker gave up on.
        wire = asyncio.ensure_future(self._carry(found, key, self._seal(key, payload), fate, fut))
        try:
            return await asyncio.wait_for(asyncio.shield(fut), timeout)
        except asyncio.TimeoutError:
            return Answer(Outcome.UNKNOWN, reason="Timeout")
        finally:
            if wire.done() and not wire.cancelled() and wire.exception() is not None:
                log.error("in-memory query on %s failed: %r", key, wire.exception())

    async def _carry(self, found: tuple[_Process, str], key: str, sealed: bytes, fate: _Fate,
                     fut: asyncio.Future[Answer]) -> None:
        """One query across the wire and its reply back, with the injected fate."""

        def settle(answer: Answer) -> None:
            if not fut.done():
                fut.set_result(answer)

        if fate.there_s:
            await asyncio.sleep(fate.there_s)
        if fate.query_lost:
            self.network.lost += 1
            return
        proc, served = found
        entry = proc.served.get(served)
        if entry is None:  # undeclared while the query travelled: nobody took it
            settle(Answer(Outcome.NO_RECEIVER, reason="no one answers"))
            return
        server, handler = entry
        self.network.delivered += 1
        task = server._spawn(server._answer(handler, served, key, sealed))
        try:
            reply = await asyncio.shield(task)
        except asyncio.CancelledError:
            if task.cancelled():  # the receiver stopped mid-query: it may have acted
                settle(Answer(Outcome.UNKNOWN, reason="the receiver stopped"))
                return
            raise
        if fate.back_s:
            await asyncio.sleep(fate.back_s)
        if fate.reply_lost:
            self.network.lost += 1
            return
        if reply is None:  # dropped unanswered (an unsigned refusal over budget)
            settle(Answer(Outcome.NO_RECEIVER, reason="no one answers"))
        elif reply[0]:
            settle(self._acked(key, reply[1]))
        else:
            settle(self._errored(key, _REFUSAL_B + reply[1]))

    async def _answer(self, handler: ReplyHandler, served: str, asked: str,
                      raw: bytes) -> tuple[bool, bytes] | None:
        """The receiver's side, as transport.Transport.serve's ``on_query``/``answer``: open
        with the guard, run the handler, seal the reply; None when it goes unanswered."""
        if self._guard is None:
            payload = raw
        else:
            try:
                payload = self._guard.open(asked, raw)
            except MessageRejected as exc:
                self._rejected_off_loop(asked, exc.reason)
                body = ("rejected: " + exc.reason).encode()
                if exc.verified:
                    return False, self._guard.seal(asked, body)
                return (False, body) if self._proc.unsigned_reply() else None
        ok, body = await self._run(handler, served, payload, asked)
        return ok, self._seal(asked, body)

    async def alive(self, key_expr: str, *, timeout: float = 1.0) -> list[str]:
        await asyncio.sleep(0)  # an answer comes later than the call, as over a wire
        return self.network.tokens(key_expr)

    async def gather(self, key_expr: str, payload: bytes = b"", *,
                     timeout: float = 2.0) -> list[tuple[str, bytes]]:
        if self._closed:
            return []
        sealed = self._seal(key_expr, payload)
        calls: list[Awaitable[tuple[bool, bytes] | None]] = []
        keys: list[str] = []
        for proc, served in self.network.servers(key_expr):
            server, handler = proc.served[served]
            keys.append(served if "*" not in served else key_expr)
            calls.append(server._spawn(server._answer(handler, served, key_expr, sealed)))
        if not calls:
            return []
        done, _late = await asyncio.wait([asyncio.ensure_future(c) for c in calls], timeout=timeout)
        replies: list[tuple[str, bytes]] = []
        for key, call in zip(keys, calls):
            fut = cast(asyncio.Future, call)
            if fut not in done or fut.cancelled() or fut.exception() is not None:
                continue
            reply = fut.result()
            if reply is not None and reply[0]:
                opened, _ = self._open_in(key_expr, reply[1])
                if opened is not None:
                    replies.append((key, opened))
        return replies

    # -- pub/sub -------------------------------------------------------------------------------
    def publish(self, key: str, payload: bytes) -> None:
        if self._proc.closed:
            raise TransportError(f"cannot publish on {key}: the session is closed")
        self.network.publish(key, self._seal(key, payload))

    def subscribe(self, key_expr: str, callback: Listener) -> None:
        item = (self, callback)
        self._proc.subs.setdefault(key_expr, []).append(item)
        self._msubs.append((key_expr, item))

    # -- liveliness ----------------------------------------------------------------------------
    def declare_token(self, key: str) -> None:
        if key in self._mtokens:
            return  # re-declared: the token stands on, as Transport's new-then-old swap
        self._mtokens.add(key)
        self.network.token(key, True)

    def undeclare_token(self, key: str) -> None:
        if key in self._mtokens:
            self._mtokens.discard(key)
            self.network.token(key, False)

    def watch_tokens(self, key_expr: str, callback: TokenListener) -> None:
        item = (self, callback)
        self._proc.watches.setdefault(key_expr, []).append(item)
        self._mwatches.append((key_expr, item))
        for key in self.network.tokens(key_expr):  # history: the tokens present now
            self._loop.call_soon(self._token, callback, key, True)

    def _token(self, callback: TokenListener, key: str, alive: bool) -> None:
        if self._closed:
            return
        try:
            callback(key, alive)
        except Exception:
            log.exception("liveliness callback for %s failed", key)

    # -- shutdown ------------------------------------------------------------------------------
    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for task in list(self._tasks):
            task.cancel()
        p = self._proc
        for key in sorted(self._mtokens):
            self.network.token(key, False)
        self._mtokens.clear()
        for key in self._served:
            if p.served.get(key, (None,))[0] is self:
                del p.served[key]
        for key_expr, item in self._msubs:
            listeners = p.subs.get(key_expr)
            if listeners is not None and item in listeners:
                listeners.remove(item)
                if not listeners:
                    del p.subs[key_expr]
        for key_expr, titem in self._mwatches:
            watchers = p.watches.get(key_expr)
            if watchers is not None and titem in watchers:
                watchers.remove(titem)
                if not watchers:
                    del p.watches[key_expr]
        p.handles -= 1
        if p.handles <= 0 and not p.closed:
            p.closed = True
            with contextlib.suppress(ValueError):
                self.network._processes.remove(p)
        await asyncio.sleep(0)

    # -- plumbing ------------------------------------------------------------------------------
    def _post(self, fn: Callable[..., Any], *args: Any) -> None:
        if not self._closed:
            self._loop.call_soon(fn, *args)

