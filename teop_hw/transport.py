"""The network boundary: every host and the distributor talks through one :class:`Transport`.

A process opens one Zenoh session (:meth:`Transport.open`) and hands every host, the
distributor and the log their own :class:`Transport` on it (:meth:`Transport.share`): one
session per process, not per node (a router refuses sessions by the thousand, and every
session costs threads and memory). What the handles declare is multiplexed: one queryable
per served key, one subscriber per key expression however many local handlers want it,
dispatching on the loop. A query on a key served in this process is answered by the local
handler without leaving the process, through the same :meth:`Transport.ask` (so the same
hand-over code). Each handle undeclares only its own entities on :meth:`Transport.close`;
the session closes with the last one. All keys sit under the site prefix, so two sites on
one network never mix::

    <prefix>/node/<id>/inbox     queryable: agent hand-over to node <id>
    <prefix>/jdist/inbox         queryable: agents returning to the Job Distributor
    <prefix>/jdist/submit        queryable: job submission (``teop submit``)
    <prefix>/jdist/status        queryable: distributor status
    <prefix>/state/<robot>       beacon (put) and queryable: a robot's current state
    <prefix>/events/<source>     event log records
    <prefix>/control/...         shutdown, job cancellation
    <prefix>/alive/node/<id>     liveliness token of every running host

Every query ends in one typed :class:`Answer` (:meth:`Transport.ask`): ``ACKED`` (the
receiver replied), ``REFUSED`` (the receiver's handler said no, with a reason),
``NO_RECEIVER`` (no queryable matched: nobody took anything) or ``UNKNOWN`` (a timeout,
or the receiver vanished mid-query: it may or may not have acted). A refusal from a
handler is marked on the wire (``teop:`` prefix) so a Zenoh timeout, which also comes as
an error reply, is never read as one. What to do with an unknown outcome is
:mod:`teop_hw.migration`'s business.

Callbacks arrive on Zenoh's threads; they are handed to the asyncio loop and never block
(query callbacks are direct, ``indirect=False``: no Python thread per query). On a guarded
handle the guard opens a query or publication there, before the loop sees it: what it
refuses (a flood) costs the loop nothing, and leases are answered in time. Shared memory
is off unless asked for (each session maps a 16 MiB pool once it sends 3 KB payloads).
Zenoh errors are translated into :class:`TransportError` here.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import json
import logging
import time
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Mapping, Protocol, Sequence, TypeVar, cast

import zenoh

from .errors import AgentRejected, MessageRejected, MigrationError, NothingListens, TransportError

log = logging.getLogger(__name__)
_T = TypeVar("_T")

LEASE_MS = 3000  # a crashed host's liveliness token vanishes within ~3 s (default is 10 s)

ReplyHandler = Callable[[bytes, str], Awaitable[bytes]]

UNSIGNED_REPLIES_PER_S = 100.0  # refusals of unsigned input answered a second; the rest get none

REFUSAL = "teop:"  # marks an error reply written by a handler (a real refusal)
_REFUSAL_B = REFUSAL.encode()


class Guard(Protocol):
    """Seals what a transport sends and opens what it receives (see :mod:`teop_hw.security`).

    ``key`` is the key expression the message travels on (the query's key for a query and
    its replies, the sample's key for a publication), the same on both ends."""

    def seal(self, key: str, payload: bytes) -> bytes:
        """Outgoing query payloads, replies (refusals too) and publications."""

    def open(self, key: str, payload: bytes) -> bytes:
        """Incoming ones; raises :class:`MessageRejected` (with the reason) to drop it."""


RejectHandler = Callable[[str, str], None]
"""``on_reject(key, reason)``: a message the guard rejected was dropped."""


class Outcome(enum.Enum):
    """How one query ended, as far as the asker can know."""

    ACKED = "acked"
    """The receiver answered; ``Answer.payload`` is its reply."""
    REFUSED = "refused"
    """The receiver's handler refused; ``Answer.reason`` says why. It did not act."""
    NO_RECEIVER = "no receiver"
    """No queryable matched the key: nobody received the query."""
    UNKNOWN = "unknown"
    """No reply in time, or the receiver vanished mid-query: it may have acted."""


@dataclass(frozen=True)
class Answer:
    outcome: Outcome
    payload: bytes = b""
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.outcome is Outcome.ACKED


def zenoh_config(*, mode: str, connect: Sequence[str] = (), listen: Sequence[str] = (),
                 extra: Mapping[str, str] | None = None, shm: bool = False,
                 max_sessions: int | None = None) -> zenoh.Config:
    """Session config: loopback/explicit endpoints, no multicast scouting, short lease.

    Shared memory only when ``shm``; a router takes ``max_sessions`` client sessions (Zenoh's
    default is 1000). ``extra`` maps config paths to JSON5 values inserted last (TLS, access
    control, limits)."""
    cfg = zenoh.Config()
    try:
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("scouting/gossip/enabled", "false")
        cfg.insert_json5("transport/link/tx/lease", str(LEASE_MS))
        cfg.insert_json5("transport/link/tx/keep_alive", "4")
        cfg.insert_json5("adminspace/enabled", "false")
        cfg.insert_json5("transport/shared_memory/enabled", json.dumps(shm))
        if max_sessions is not None:
            cfg.insert_json5("transport/unicast/max_sessions", str(max(1, max_sessions)))
    except zenoh.ZError as exc:
        raise TransportError(f"bad Zenoh configuration: {exc}") from exc
    for path, value in (extra or {}).items():
        try:
            cfg.insert_json5(path, value)
        except zenoh.ZError as exc:
            reason = str(exc).split(" at /")[0].strip()
            raise TransportError(f"bad Zenoh configuration {path} = {value}: {reason}") from exc
    return cfg


def open_session(*, mode: str, connect: Sequence[str] = (), listen: Sequence[str] = (),
                 extra: Mapping[str, str] | None = None, shm: bool = False,
                 max_sessions: int | None = None) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(mode=mode, connect=connect, listen=listen, extra=extra,
                                       shm=shm, max_sessions=max_sessions))
    except zenoh.ZError as exc:
        where = ", ".join(list(listen) + list(connect)) or "no endpoint"
        reason = str(exc).split(" at /")[0].strip()  # drop Zenoh's Rust source location
        if reason.startswith("Unable to connect to any of"):  # Zenoh's words for "nobody listens"
            raise NothingListens(f"cannot open a Zenoh {mode} session on {where}: nothing listens there (is "
                                 "`teop jdist`, `teop router` or `teop run --port` running on that PC, and "
                                 "does the address reach it?)") from exc
        raise TransportError(f"cannot open a Zenoh {mode} session on {where}: {reason}") from exc


def sessions_for(nodes: int) -> int:
    """A router's client-session limit for a site of ``nodes`` nodes: a process per node at
    most (a lab may run one ``teop host`` per node), plus consoles and clients."""
    return max(1000, 2 * nodes + 64)


def _direct(fn: Callable[[Any], Any]) -> Any:
    """A Zenoh callback run on Zenoh's own thread (``indirect=False``, unstable in zenoh 1.x):
    it only posts to the loop, so no Python thread per queryable or subscriber."""
    return zenoh.handlers.Callback(fn, indirect=False)


# Every reply as it comes: Zenoh's default keeps one reply per key, so two hosts answering
# on one key (a node claimed twice) would look like one, and the first reply would wait.
_NO_CONSOLIDATION = zenoh.ConsolidationMode.NONE

Listener = Callable[[str, bytes], None]
TokenListener = Callable[[str, bool], None]


class _Watch:
    """One liveliness subscriber and the local listeners it feeds."""

    def __init__(self) -> None:
        self.entity: Any = None
        self.listeners: list[tuple["Transport", TokenListener]] = []
        self.present: set[str] = set()


class _Wire:
    """One Zenoh session and what the handles on it declared (touched on the loop only)."""

    live = 0  # sessions open in this process

    def __init__(self, session: zenoh.Session, loop: asyncio.AbstractEventLoop) -> None:
        self.session = session
        self.loop = loop
        self.handles = 0
        self.closed = False
        self.served: dict[str, tuple["Transport", ReplyHandler]] = {}
        self.queryables: dict[str, Any] = {}
        self.subs: dict[str, tuple[Any, list[tuple["Transport", Listener]]]] = {}
        self.watches: dict[str, _Watch] = {}
        self.publishers: dict[str, zenoh.Publisher] = {}
        self.local_asks = 0
        self.remote_asks = 0
        self.shared: dict[tuple[str, str], Any] = {}  # (prefix, name) -> one object per process and site
        self._unsigned = (UNSIGNED_REPLIES_PER_S, time.monotonic())  # tokens, when
        _Wire.live += 1

    def unsigned_reply(self) -> bool:
        """Whether an unsigned refusal may be answered now (a budget a second, any thread)."""
        tokens, at = self._unsigned
        now = time.monotonic()
        tokens = min(UNSIGNED_REPLIES_PER_S, tokens + (now - at) * UNSIGNED_REPLIES_PER_S)
        ok = tokens >= 1
        self._unsigned = (tokens - 1 if ok else tokens, now)
        return ok

    def post(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` on the loop thread (called from Zenoh's threads)."""
        if self.closed:
            return
        try:
            self.loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # loop closed while Zenoh was still delivering
            pass

    @staticmethod
    def opened(listeners: list[tuple["Transport", Listener]], key: str,
               raw: bytes) -> list[tuple["Transport", Listener, bytes]]:
        """Each listener's guard opens a publication on Zenoh's thread (a flood is refused
        there, off the loop); what it refuses is reported on the loop."""
        out = []
        for handle, callback in list(listeners):
            if handle._guard is None:
                out.append((handle, callback, raw))
                continue
            try:
                out.append((handle, callback, handle._guard.open(key, raw)))
            except MessageRejected as exc:
                handle._rejected_off_loop(key, exc.reason)
        return out

    def fan_out(self, key: str, opened: list[tuple["Transport", Listener, bytes]]) -> None:
        for handle, callback, payload in opened:
            if handle._closed:
                continue
            try:
                callback(key, payload)
            except Exception:  # one listener's bug must not starve the others
                log.exception("subscriber callback for %s failed", key)

    def on_token(self, watch: _Watch, key: str, alive: bool) -> None:
        (watch.present.add if alive else watch.present.discard)(key)
        for _handle, callback in list(watch.listeners):
            try:
                callback(key, alive)
            except Exception:
                log.exception("liveliness callback for %s failed", key)

    def close_sync(self) -> None:
        for entity in list(self.publishers.values()):
            with contextlib.suppress(Exception):
                entity.undeclare()
        self.publishers.clear()
        with contextlib.suppress(Exception):
            self.session.close()
        _Wire.live -= 1


class Transport:
    """A handle on the process's Zenoh session, bound to a site prefix and an asyncio loop.

    :meth:`open` opens a session; :meth:`share` gives another handle on it (one per host).
    ``guard`` seals what the handle sends and opens what it receives from the network; a
    message between two handles of one process never crosses the network and is not sealed."""

    def __init__(self, prefix: str, session: zenoh.Session, loop: asyncio.AbstractEventLoop, *,
                 guard: Guard | None = None, on_reject: RejectHandler | None = None) -> None:
        self._attach(prefix, _Wire(session, loop), guard, on_reject)

    def _attach(self, prefix: str, wire: _Wire, guard: Guard | None, on_reject: RejectHandler | None) -> None:
        self.prefix = prefix
        self._wire = wire
        self._session = wire.session
        self._loop = wire.loop
        self._guard = guard
        self._on_reject = on_reject
        self._served: list[str] = []
        self._subs: list[tuple[str, tuple["Transport", Listener]]] = []
        self._watches: list[tuple[str, tuple["Transport", TokenListener]]] = []
        self._tokens: dict[str, Any] = {}
        self._tasks: set[asyncio.Task] = set()
        self._closed = False
        wire.handles += 1

    @classmethod
    async def open(cls, prefix: str, *, mode: str = "client", connect: Sequence[str] = (),
                   listen: Sequence[str] = (), extra: Mapping[str, str] | None = None,
                   guard: Guard | None = None, on_reject: RejectHandler | None = None,
                   shm: bool = False, max_sessions: int | None = None) -> "Transport":
        loop = asyncio.get_running_loop()
        session = await asyncio.to_thread(open_session, mode=mode, connect=connect, listen=listen,
                                          extra=extra, shm=shm, max_sessions=max_sessions)
        return cls(prefix, session, loop, guard=guard, on_reject=on_reject)

    def share(self, *, guard: Guard | None = None, on_reject: RejectHandler | None = None,
              inherit: bool = True) -> "Transport":
        """Another handle on this handle's session (same prefix); it closes on its own.

        It keeps this handle's guard and reject callback unless given others (or ``inherit``
        is False)."""
        if self._wire.closed:
            raise TransportError("the Zenoh session is closed")
        t = Transport.__new__(Transport)
        t._attach(self.prefix, self._wire,
                  guard if guard is not None or not inherit else self._guard,
                  on_reject if on_reject is not None or not inherit else self._on_reject)
        return t

    def session_local(self, name: str, factory: Callable[[], _T]) -> _T:
        """The one object named ``name`` that every handle of this session and prefix shares
        (made by ``factory`` on first use): what a process needs once, not once per host."""
        key = (self.prefix, name)
        obj = self._wire.shared.get(key)
        if obj is None:
            obj = self._wire.shared[key] = factory()
        return cast(_T, obj)

    def drop_session_local(self, name: str, obj: Any) -> None:
        """Forget ``obj`` as the session's ``name`` (a newer one made since stays)."""
        if self._wire.shared.get((self.prefix, name)) is obj:
            del self._wire.shared[(self.prefix, name)]

    @staticmethod
    def sessions_open() -> int:
        """Zenoh sessions this process has open through transports."""
        return _Wire.live

    def stats(self) -> dict[str, int]:
        """Of this session: handles, queries answered in-process and queries sent out."""
        w = self._wire
        return {"handles": w.handles, "served": len(w.served), "subscribers": len(w.subs),
                "watches": len(w.watches), "local_asks": w.local_asks, "remote_asks": w.remote_asks}

    def local(self, key: str) -> bool:
        """Whether a handler of this process answers ``key`` (its replies carry no envelope)."""
        return key in self._wire.served

    @property
    def guard(self) -> Guard | None:
        """The guard that seals and opens this handle's messages (None on an open site)."""
        return self._guard

    @property
    def guarded(self) -> bool:
        """Whether a guard seals and checks this handle's messages (a secured site)."""
        return self._guard is not None

    def key(self, *parts: str) -> str:
        return "/".join((self.prefix, *parts))

    # -- plumbing ---------------------------------------------------------------------------
    def _post(self, fn: Callable[..., Any], *args: Any) -> None:
        if not self._closed:
            self._wire.post(fn, *args)

    def _spawn(self, coro: Awaitable[Any]) -> asyncio.Future:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def _seal(self, key: str, payload: bytes) -> bytes:
        return payload if self._guard is None else self._guard.seal(key, payload)

    def _open_in(self, key: str, payload: bytes) -> tuple[bytes | None, str]:
        """The guard's opening of an incoming payload, or (None, reason) once reported."""
        if self._guard is None:
            return payload, ""
        try:
            return self._guard.open(key, payload), ""
        except MessageRejected as exc:
            self._rejected(key, exc.reason)
            return None, exc.reason

    def _rejected_off_loop(self, key: str, reason: str) -> None:
        """A rejection on Zenoh's thread: the loop hears of it only if someone listens (a flood
        posts nothing; the guard's reporter logs at most a few a second)."""
        log.debug("rejected a message on %s: %s", key, reason)
        if self._on_reject is not None:
            self._post(self._rejected, key, reason)

    def _rejected(self, key: str, reason: str) -> None:
        log.debug("rejected a message on %s: %s", key, reason)
        if self._on_reject is not None:
            try:
                self._on_reject(key, reason)
            except Exception:  # a reporting bug must not break delivery
                log.exception("on_reject for %s failed", key)

    def _refuse_now(self, query: zenoh.Query, key: str, exc: MessageRejected) -> None:
        """A guard's refusal, answered from Zenoh's thread: signed only to a sender whose
        signature checked out (no signing work for garbage); unsigned ones beyond the
        session's allowance are dropped unanswered (the querier hears that no one answers)."""
        try:
            if exc.verified:
                self._refuse(query, key, "rejected: " + exc.reason)
            elif self._wire.unsigned_reply():
                query.reply_err(_REFUSAL_B + ("rejected: " + exc.reason).encode())
        except zenoh.ZError as err:
            log.debug("refusal on %s failed: %s", key, err)
        finally:
            with contextlib.suppress(Exception):
                query.drop()

    def _refuse(self, query: zenoh.Query, key: str, text: str) -> None:
        """An error reply marked as a handler's refusal (sealed after the mark when guarded)."""
        body = text.encode()
        query.reply_err(_REFUSAL_B + (body if self._guard is None else self._guard.seal(key, body)))

    @staticmethod
    async def _run(handler: ReplyHandler, key: str, payload: bytes, asked: str) -> tuple[bool, bytes]:
        """``handler``'s reply (True, bytes) or its refusal (False, reason)."""
        try:
            return True, await handler(payload, asked)
        except (AgentRejected, TransportError, ValueError) as exc:
            return False, str(exc).encode()
        except RecursionError:
            return False, b"message nested too deeply"
        except Exception as exc:  # a bug must not hang the querier
            log.exception("handler for %s failed", key)
            return False, f"internal error: {type(exc).__name__}".encode()

    # -- queries ------------------------------------------------------------------------------
    def serve(self, key: str, handler: ReplyHandler) -> None:
        """Answer queries on ``key`` with ``await handler(payload, key)``.

        AgentRejected / TransportError / ValueError raised by the handler become a refusal.
        One handle per process serves a key; queries on it from this process stay in it."""
        w = self._wire
        if key in w.served:
            raise TransportError(f"{key} is already served in this process")

        async def answer(query: zenoh.Query, asked: str, payload: bytes) -> None:
            try:
                ok, body = await self._run(handler, key, payload, asked)
                if ok:  # on the served key when it is exact: the router's ACL grants a PC its own keys only
                    query.reply(key if "*" not in key else asked, self._seal(asked, body))
                else:
                    self._refuse(query, asked, body.decode("utf-8", "replace"))
            except zenoh.ZError as exc:
                log.debug("reply on %s failed: %s", key, exc)
            finally:
                with contextlib.suppress(Exception):
                    query.drop()

        def on_query(query: zenoh.Query) -> None:
            # The guard checks on Zenoh's thread, not the loop's: what it refuses (a flood of
            # garbage or forgeries) never reaches the loop that answers leases.
            raw = query.payload.to_bytes() if query.payload is not None else b""
            asked = str(query.key_expr)
            if self._guard is None:
                payload = raw
            else:
                try:
                    payload = self._guard.open(asked, raw)
                except MessageRejected as exc:
                    self._rejected_off_loop(asked, exc.reason)
                    self._refuse_now(query, asked, exc)
                    return
            self._post(lambda: self._spawn(answer(query, asked, payload)))

        try:
            w.queryables[key] = w.session.declare_queryable(key, _direct(on_query))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot serve {key}: {exc}") from exc
        w.served[key] = (self, handler)
        self._served.append(key)

    async def ask(self, key: str, payload: bytes, *, timeout: float) -> Answer:
        """One query, first reply wins, its outcome typed (see :class:`Outcome`).

        A key served in this process is answered by its handler here, as a query would be."""
        if self._closed:
            return Answer(Outcome.UNKNOWN, reason="transport closed")
        local = self._wire.served.get(key)
        if local is not None:
            return await self._ask_local(local, key, payload, timeout)
        self._wire.remote_asks += 1
        fut: asyncio.Future = self._loop.create_future()

        def settle(value: Answer) -> None:
            if not fut.done():
                fut.set_result(value)

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                self._post(settle, self._acked(key, reply.ok.payload.to_bytes()))
                return
            raw = reply.err.payload.to_bytes() if reply.err is not None else b"error"
            self._post(settle, self._errored(key, raw))

        def on_done() -> None:
            # A reply (posted before this) settles first; else no queryable answered.
            self._post(settle, Answer(Outcome.NO_RECEIVER, reason="no one answers"))

        try:
            # indirect=False: the callbacks only post to the loop, no Python thread per query
            self._session.get(key, zenoh.handlers.Callback(on_reply, on_done, indirect=False),
                              payload=self._seal(key, payload), timeout=timeout,
                              target=zenoh.QueryTarget.BEST_MATCHING, consolidation=_NO_CONSOLIDATION)
        except zenoh.ZError as exc:
            return Answer(Outcome.UNKNOWN, reason=f"query failed: {str(exc).split(' at /')[0]}")
        try:
            return await asyncio.wait_for(fut, timeout + 1.0)
        except asyncio.TimeoutError:
            return Answer(Outcome.UNKNOWN, reason="no answer")

    async def _ask_local(self, local: tuple["Transport", ReplyHandler], key: str, payload: bytes,
                         timeout: float) -> Answer:
        """The receiver's handler, run as its own task as a received query would be."""
        self._wire.local_asks += 1
        return await self._run_local(local, key, payload, timeout)

    async def _run_local(self, local: tuple["Transport", ReplyHandler], key: str, payload: bytes,
                         timeout: float) -> Answer:
        """A query served in this process: the handler as its own task, its four outcomes."""
        server, handler = local
        task = server._spawn(self._run(handler, key, payload, key))
        try:
            ok, body = await asyncio.wait_for(asyncio.shield(task), timeout)
        except asyncio.TimeoutError:  # it may still act: as unknown as a remote timeout
            return Answer(Outcome.UNKNOWN, reason="Timeout")
        except asyncio.CancelledError:
            if task.cancelled():  # the receiver stopped mid-query
                return Answer(Outcome.UNKNOWN, reason="the receiver stopped")
            raise
        if ok:
            return Answer(Outcome.ACKED, body)
        return Answer(Outcome.REFUSED, reason=body.decode("utf-8", "replace"))

    def _acked(self, key: str, raw: bytes) -> Answer:
        payload, why = self._open_in(key, raw)
        if payload is None:  # an acknowledgement nobody can vouch for: the outcome is unknown
            return Answer(Outcome.UNKNOWN, reason=f"reply rejected: {why}")
        return Answer(Outcome.ACKED, payload)

    def _errored(self, key: str, raw: bytes) -> Answer:
        if not raw.startswith(_REFUSAL_B):  # Zenoh's own error reply, e.g. "Timeout": it may have acted
            text = raw.decode("utf-8", "replace")
            return Answer(Outcome.UNKNOWN, reason=text.split(" at /")[0] or "error")
        body, why = self._open_in(key, raw[len(_REFUSAL_B):])
        if body is None:
            return Answer(Outcome.UNKNOWN, reason=f"refusal rejected: {why}")
        return Answer(Outcome.REFUSED, reason=body.decode("utf-8", "replace"))

    async def request(self, key: str, payload: bytes, *, timeout: float) -> bytes:
        """One query; its reply, or MigrationError naming the outcome (refused, no answer)."""
        answer = await self.ask(key, payload, timeout=timeout)
        if answer.ok:
            return answer.payload
        if answer.outcome is Outcome.REFUSED:
            raise MigrationError(key, f"refused: {answer.reason}")
        if answer.outcome is Outcome.NO_RECEIVER:
            raise MigrationError(key, "no one answers")
        raise MigrationError(key, f"no answer ({answer.reason})")

    async def alive(self, key_expr: str, *, timeout: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens matching ``key_expr`` that exist right now."""
        fut: asyncio.Future = self._loop.create_future()
        keys: list[str] = []

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                self._post(keys.append, str(reply.ok.key_expr))

        def on_done() -> None:
            self._post(lambda: None if fut.done() else fut.set_result(None))

        try:
            self._session.liveliness().get(key_expr, zenoh.handlers.Callback(on_reply, on_done, indirect=False),
                                           timeout=timeout)
        except zenoh.ZError as exc:
            raise TransportError(f"liveliness query {key_expr} failed: {exc}") from exc
        try:
            await asyncio.wait_for(fut, timeout + 1.0)
        except asyncio.TimeoutError:
            pass
        await asyncio.sleep(0)
        return keys

    async def gather(self, key_expr: str, payload: bytes = b"", *, timeout: float = 2.0) -> list[tuple[str, bytes]]:
        """A query to every matching queryable (this process's too); all OK replies as (key, payload)."""
        fut: asyncio.Future = self._loop.create_future()
        replies: list[tuple[str, bytes]] = []

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                raw = reply.ok.payload.to_bytes()
                if self._guard is None:
                    self._post(replies.append, (str(reply.ok.key_expr), raw))
                else:  # replies to a query on key_expr are sealed under that key
                    self._post(self._gathered, replies, key_expr, str(reply.ok.key_expr), raw)

        def on_done() -> None:
            self._post(lambda: None if fut.done() else fut.set_result(None))

        try:
            self._session.get(key_expr, zenoh.handlers.Callback(on_reply, on_done, indirect=False),
                              payload=self._seal(key_expr, payload), timeout=timeout,
                              target=zenoh.QueryTarget.ALL, consolidation=_NO_CONSOLIDATION)
        except zenoh.ZError as exc:
            raise TransportError(f"query {key_expr} failed: {exc}") from exc
        try:
            await asyncio.wait_for(fut, timeout + 1.0)
        except asyncio.TimeoutError:
            pass
        await asyncio.sleep(0)  # let replies posted just before 'done' land
        return replies

    def _gathered(self, replies: list[tuple[str, bytes]], asked: str, key: str, raw: bytes) -> None:
        payload, _ = self._open_in(asked, raw)
        if payload is not None:
            replies.append((key, payload))

    # -- pub/sub --------------------------------------------------------------------------------
    def publish(self, key: str, payload: bytes) -> None:
        w = self._wire
        pub = w.publishers.get(key)
        try:
            if pub is None:
                pub = w.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                w.publishers[key] = pub
            pub.put(self._seal(key, payload))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot publish on {key}: {exc}") from exc

    def subscribe(self, key_expr: str, callback: Listener) -> None:
        """``callback(key, payload)`` runs on the loop thread for every sample (one Zenoh
        subscriber per key expression in the process, whatever the number of callbacks)."""
        w = self._wire
        entry = w.subs.get(key_expr)
        if entry is None:
            listeners: list[tuple[Transport, Listener]] = []

            def on_sample(sample: zenoh.Sample) -> None:
                key = str(sample.key_expr)
                opened = w.opened(listeners, key, sample.payload.to_bytes())
                if opened:
                    w.post(w.fan_out, key, opened)

            try:
                entry = w.subs[key_expr] = (w.session.declare_subscriber(key_expr, _direct(on_sample)), listeners)
            except zenoh.ZError as exc:
                raise TransportError(f"cannot subscribe to {key_expr}: {exc}") from exc
        item = (self, callback)
        entry[1].append(item)
        self._subs.append((key_expr, item))

    # -- liveliness -------------------------------------------------------------------------------
    def declare_token(self, key: str) -> None:
        try:
            token = self._session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot declare liveliness {key}: {exc}") from exc
        old = self._tokens.pop(key, None)
        if old is not None:
            with contextlib.suppress(zenoh.ZError):
                old.undeclare()
        self._tokens[key] = token

    def undeclare_token(self, key: str) -> None:
        token = self._tokens.pop(key, None)
        if token is not None:
            with contextlib.suppress(zenoh.ZError):
                token.undeclare()

    def watch_tokens(self, key_expr: str, callback: TokenListener) -> None:
        """``callback(key, alive)`` for every token appearing or vanishing (and those present)."""
        w = self._wire
        watch = w.watches.get(key_expr)
        if watch is None:
            watch = _Watch()
            new = watch

            def on_sample(sample: zenoh.Sample) -> None:
                w.post(w.on_token, new, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

            try:
                watch.entity = w.session.liveliness().declare_subscriber(key_expr, _direct(on_sample), history=True)
            except zenoh.ZError as exc:
                raise TransportError(f"cannot watch liveliness {key_expr}: {exc}") from exc
            w.watches[key_expr] = watch
        else:  # the tokens already known, as a new subscriber's history would bring them
            for key in sorted(watch.present):
                self._loop.call_soon(self._replay, callback, key)
        item = (self, callback)
        watch.listeners.append(item)
        self._watches.append((key_expr, item))

    def _replay(self, callback: TokenListener, key: str) -> None:
        if not self._closed:
            callback(key, True)

    # -- shutdown ------------------------------------------------------------------------------------
    async def close(self) -> None:
        """Undeclare what this handle declared; the session closes with its last handle
        (idempotent; never raises)."""
        if self._closed:
            return
        self._closed = True
        for task in list(self._tasks):
            task.cancel()
        w = self._wire
        doomed: list[Any] = list(self._tokens.values())
        self._tokens.clear()
        for key in self._served:
            if w.served.get(key, (None,))[0] is self:
                del w.served[key]
                doomed.append(w.queryables.pop(key))
        for key_expr, item in self._subs:
            sub = w.subs.get(key_expr)
            if sub is not None and item in sub[1]:
                sub[1].remove(item)
                if not sub[1]:
                    doomed.append(w.subs.pop(key_expr)[0])
        for key_expr, titem in self._watches:
            watch = w.watches.get(key_expr)
            if watch is not None and titem in watch.listeners:
                watch.listeners.remove(titem)
                if not watch.listeners:
                    doomed.append(w.watches.pop(key_expr).entity)
        w.handles -= 1
        last = w.handles <= 0
        if last:
            w.closed = True
        await asyncio.to_thread(self._close_sync, doomed, last)

    def _close_sync(self, doomed: list[Any], last: bool) -> None:
        for entity in reversed(doomed):
            with contextlib.suppress(Exception):
                entity.undeclare()
        if last:
            self._wire.close_sync()
