"""The network boundary: every host and the distributor talks through one :class:`Transport`.

A transport is one Zenoh session. All keys sit under the site prefix, so two sites on one
network never mix::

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

Callbacks arrive on Zenoh's threads; they are handed to the asyncio loop and never block.
Zenoh errors are translated into :class:`TransportError` here.
"""

from __future__ import annotations

import asyncio
import enum
import json
import logging
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Mapping, Protocol, Sequence

import zenoh

from .errors import AgentRejected, MessageRejected, MigrationError, TransportError

log = logging.getLogger(__name__)

LEASE_MS = 3000  # a crashed host's liveliness token vanishes within ~3 s (default is 10 s)

ReplyHandler = Callable[[bytes, str], Awaitable[bytes]]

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
                 extra: Mapping[str, str] | None = None) -> zenoh.Config:
    """Session config: loopback/explicit endpoints, no multicast scouting, short lease.

    ``extra`` maps config paths to JSON5 values inserted last (TLS, access control, limits)."""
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
                 extra: Mapping[str, str] | None = None) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(mode=mode, connect=connect, listen=listen, extra=extra))
    except zenoh.ZError as exc:
        where = ", ".join(list(listen) + list(connect)) or "no endpoint"
        reason = str(exc).split(" at /")[0].strip()  # drop Zenoh's Rust source location
        raise TransportError(f"cannot open a Zenoh {mode} session on {where}: {reason}") from exc


class Transport:
    """One Zenoh session bound to a site prefix and an asyncio loop."""

    def __init__(self, prefix: str, session: zenoh.Session, loop: asyncio.AbstractEventLoop, *,
                 guard: Guard | None = None, on_reject: RejectHandler | None = None) -> None:
        self.prefix = prefix
        self._session = session
        self._loop = loop
        self._guard = guard
        self._on_reject = on_reject
        self._entities: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._tokens: dict[str, Any] = {}
        self._tasks: set[asyncio.Task] = set()
        self._closed = False

    @classmethod
    async def open(cls, prefix: str, *, mode: str = "client", connect: Sequence[str] = (),
                   listen: Sequence[str] = (), extra: Mapping[str, str] | None = None,
                   guard: Guard | None = None, on_reject: RejectHandler | None = None) -> "Transport":
        loop = asyncio.get_running_loop()
        session = await asyncio.to_thread(open_session, mode=mode, connect=connect, listen=listen,
                                          extra=extra)
        return cls(prefix, session, loop, guard=guard, on_reject=on_reject)

    def key(self, *parts: str) -> str:
        return "/".join((self.prefix, *parts))

    # -- plumbing ---------------------------------------------------------------------------
    def _post(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` on the loop thread (called from Zenoh's threads)."""
        if self._closed:
            return
        try:
            self._loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # loop closed while Zenoh was still delivering
            pass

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

    def _rejected(self, key: str, reason: str) -> None:
        log.debug("rejected a message on %s: %s", key, reason)
        if self._on_reject is not None:
            try:
                self._on_reject(key, reason)
            except Exception:  # a reporting bug must not break delivery
                log.exception("on_reject for %s failed", key)

    def _refuse(self, query: zenoh.Query, key: str, text: str) -> None:
        """An error reply marked as a handler's refusal (sealed after the mark when guarded)."""
        body = text.encode()
        query.reply_err(_REFUSAL_B + (body if self._guard is None else self._guard.seal(key, body)))

    def _spawn(self, coro: Awaitable[Any]) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # -- queries ------------------------------------------------------------------------------
    def serve(self, key: str, handler: ReplyHandler) -> None:
        """Answer queries on ``key`` with ``await handler(payload, key)``.

        AgentRejected / TransportError raised by the handler become an error reply.
        """

        async def answer(query: zenoh.Query) -> None:
            try:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                asked = str(query.key_expr)
                payload, why = self._open_in(asked, raw)
                if payload is None:
                    self._refuse(query, asked, "rejected: " + why)
                    return
                try:
                    reply = await handler(payload, asked)
                    query.reply(asked, self._seal(asked, reply))
                except (AgentRejected, TransportError, ValueError) as exc:
                    self._refuse(query, asked, str(exc))
                except RecursionError:
                    self._refuse(query, asked, "message nested too deeply")
                except Exception as exc:  # a bug must not hang the querier
                    log.exception("handler for %s failed", key)
                    self._refuse(query, asked, f"internal error: {type(exc).__name__}")
            except zenoh.ZError as exc:
                log.debug("reply on %s failed: %s", key, exc)
            finally:
                try:
                    query.drop()
                except Exception:
                    pass

        def on_query(query: zenoh.Query) -> None:
            self._post(lambda: self._spawn(answer(query)))

        try:
            self._entities.append(self._session.declare_queryable(key, on_query))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot serve {key}: {exc}") from exc

    async def ask(self, key: str, payload: bytes, *, timeout: float) -> Answer:
        """One query, first reply wins, its outcome typed (see :class:`Outcome`)."""
        if self._closed:
            return Answer(Outcome.UNKNOWN, reason="transport closed")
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
                              target=zenoh.QueryTarget.BEST_MATCHING)
        except zenoh.ZError as exc:
            return Answer(Outcome.UNKNOWN, reason=f"query failed: {str(exc).split(' at /')[0]}")
        try:
            return await asyncio.wait_for(fut, timeout + 1.0)
        except asyncio.TimeoutError:
            return Answer(Outcome.UNKNOWN, reason="no answer")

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
            self._session.liveliness().get(key_expr, zenoh.handlers.Callback(on_reply, on_done),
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
        """A query to every matching queryable; all OK replies as (key, payload)."""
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
            self._session.get(key_expr, zenoh.handlers.Callback(on_reply, on_done),
                              payload=self._seal(key_expr, payload), timeout=timeout,
                              target=zenoh.QueryTarget.ALL)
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
        pub = self._publishers.get(key)
        try:
            if pub is None:
                pub = self._session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK)
                self._publishers[key] = pub
            pub.put(self._seal(key, payload))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot publish on {key}: {exc}") from exc

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> None:
        """``callback(key, payload)`` runs on the loop thread for every sample."""

        def on_sample(sample: zenoh.Sample) -> None:
            self._post(callback, str(sample.key_expr), sample.payload.to_bytes())

        def on_guarded(key: str, raw: bytes) -> None:
            payload, _ = self._open_in(key, raw)
            if payload is not None:
                callback(key, payload)

        def on_sealed(sample: zenoh.Sample) -> None:
            self._post(on_guarded, str(sample.key_expr), sample.payload.to_bytes())

        try:
            self._entities.append(self._session.declare_subscriber(
                key_expr, on_sample if self._guard is None else on_sealed))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot subscribe to {key_expr}: {exc}") from exc

    # -- liveliness -------------------------------------------------------------------------------
    def declare_token(self, key: str) -> None:
        try:
            token = self._session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot declare liveliness {key}: {exc}") from exc
        self._entities.append(token)
        self._tokens[key] = token

    def undeclare_token(self, key: str) -> None:
        token = self._tokens.pop(key, None)
        if token is not None:
            try:
                token.undeclare()
            except zenoh.ZError:
                pass
            self._entities.remove(token)

    def watch_tokens(self, key_expr: str, callback: Callable[[str, bool], None]) -> None:
        """``callback(key, alive)`` for every token appearing or vanishing (and those present)."""

        def on_sample(sample: zenoh.Sample) -> None:
            self._post(callback, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        try:
            self._entities.append(
                self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot watch liveliness {key_expr}: {exc}") from exc

    # -- shutdown ------------------------------------------------------------------------------------
    async def close(self) -> None:
        """Undeclare everything and close the session (idempotent; never raises)."""
        if self._closed:
            return
        self._closed = True
        for task in list(self._tasks):
            task.cancel()
        await asyncio.to_thread(self._close_sync)

    def _close_sync(self) -> None:
        for entity in reversed(self._entities + list(self._publishers.values())):
            try:
                entity.undeclare()
            except Exception:
                pass
        try:
            self._session.close()
        except Exception:
            pass
