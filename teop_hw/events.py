"""The event log: JSON Lines, one object a line, every line with ``ts``, ``kind`` and ``id``.

Every record reaches the log exactly once, also across reconnects::

    EventSink (each host, the distributor)          EventLog (one per site)
      emit() -> bounded buffer --batch by query-->  <prefix>/events/inbox (queryable)
             <-- ack (after the batch is written)   dedupe by id, append + flush, ack
                                                    re-publish on <prefix>/log/<source>

A record's ``id`` is ``<source>/<boot>/<seq>``: ``boot`` names one sink instance of one
process, ``seq`` counts its records from 1. The sink keeps a record until a batch holding
it is acknowledged and retries unacknowledged batches with back-off (a site may run
without an EventLog for a while); the log drops any id it has already written, so a retry
after a lost acknowledgement is harmless. Followers (``EventLog(..., follow=True)``, the
operator console) subscribe to ``<prefix>/log/**``: the records of one accepted batch a
message, one JSON object a line (:func:`records_of`), deduped by id.

The file is opened for appending (an existing log is never truncated; the ids already in
it are not written again), begins with a ``log_started`` record, is flushed before every
acknowledgement (``kill -9`` loses nothing already received) and ends with ``log_closed``.

Kinds and their fields (the full table, with who writes each: ``teop_hw.event_catalogue.CATALOGUE``)::

    job_submitted   job, tasks, sequences
    agent_released  agent, job, tasks, resources, serves, sets, epoch
    agent_hop       agent, src, dst
    task_start      robot, job, task, agent, resources, seq
    task_end        robot, job, task, agent, resources, seq, ok
    agent_returned  agent, job, resources, ok
    agent_fenced    agent, job, epoch, resources, reason
    resources_held  robot, job, agent, resources, reason (a failed task's zone kept)
    resources_cleared robot, resources, by (an operator's teop fleet clear)
    job_done        job
    job_failed      job, reason
    robot_joined / robot_left / robot_lost      robot, reason
    sequence_updated            robot, version
    agent_rejected  node, reason
    message_rejected node, key, reason, signer, suppressed (teop_hw.security refused a message)
    message_refused signer, key, reason, suppressed (the log refused a batch: too many streams ...)
    records_dropped source, count (a sink's buffer overflowed; the oldest records went)
    log_started     site, version, pid        log_closed   records
    log_repaired    path, cut_bytes, text (a line torn by a crash was cut off at start-up)
    disk_full / disk_ok   disk, path, what, reason, at / after_s (a file the site keeps could not / can again be written)

A disk that fills up loses nothing: a batch is written whole or not at all (a partial write
is cut back), and is acknowledged only once written, so the sinks keep their records and
send them again once there is room.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import itertools
import json
import logging
import math
import os
import random
import time
from collections import Counter, OrderedDict, deque
from pathlib import Path
from typing import Any, Callable

import msgspec

from . import __version__
from . import protocol as wire
from .errors import AgentRejected, ConfigError, StorageError, TransportError
from .event_catalogue import CATALOGUE as CATALOGUE  # the record kinds, re-exported where readers look
from .event_catalogue import (
    DISK_FULL,
    DISK_OK,
    LIVE,
    LOG_CLOSED,
    LOG_REPAIRED,
    LOG_STARTED,
    MESSAGE_REFUSED,
    RECORDS_DROPPED,
)
from .event_catalogue import WRITERS as WRITERS
from .event_catalogue import writer_of as writer_of
from .transport import Transport

log = logging.getLogger(__name__)

BOOT = os.urandom(4).hex()  # this process; with a per-sink counter it makes ids unique
_sinks = itertools.count()

CAPACITY = 100_000  # records a sink keeps while no log acknowledges
BATCH_MAX = 500  # records per hand-over query
FLUSH_DELAY_S = 0.02  # gathers a host's records into one batch: a query per host per 20 ms at most
ACK_TIMEOUT_S = 2.0
BACKOFF_S = (0.05, 1.0)  # first and longest pause between retries while no log answers
STREAMS_MAX = 8192
"""Streams a log remembers at once (a sink's stream is ``<source>/<boot>.<n>``: one per sink per
process start), so a stolen key that opens a stream a batch cannot grow the log's memory."""
STREAMS_PER_SOURCE = 256  # of those, one source's (one key cannot crowd out the others)
STREAM_IDLE_S = 300.0
"""A stream silent this long may be forgotten to make room: its sink long since had every record
acknowledged (a sink retries within ``BACKOFF_S[1]``). With none idle a new stream is refused
(its sink keeps its records and retries)."""
SEEN_ABOVE_MAX = 10_000  # ids a stream may leave unwritten below its highest (a sink leaves none)
STREAM_NAME_MAX = 200
REFUSALS_PER_S = 1.0  # message_refused records the log writes a second at most (the rest counted)


_ENCODER = msgspec.json.Encoder(enc_hook=str)  # what JSON cannot say is written as its str()
_DECODER = msgspec.json.Decoder()


def _encode(record: dict[str, Any]) -> str:
    return _ENCODER.encode(record).decode()


def disk_of(path: str | Path) -> str:
    """The mount point of the file system ``path`` is on (the disk a user knows it by)."""
    p = os.path.abspath(path)
    while not os.path.ismount(p):
        parent = os.path.dirname(p)
        if parent == p:
            break
        p = parent
    return p


def storage_error(path: str | Path, exc: BaseException) -> StorageError:
    """A failed write of ``path`` (an OSError, or SQLite's "database or disk is full") as
    one StorageError naming the disk, the file and the reason."""
    code = getattr(exc, "errno", None)
    if code in (errno.ENOSPC, errno.EDQUOT) or getattr(exc, "sqlite_errorcode", None) == 13 \
            or "disk is full" in str(exc):  # 13: SQLITE_FULL
        reason = "no space left"
    elif code == errno.EROFS or getattr(exc, "sqlite_errorcode", None) == 8:  # 8: SQLITE_READONLY
        reason = "read-only file system"
    else:
        reason = f"cannot write ({getattr(exc, 'strerror', None) or exc})"
    return StorageError(str(path), disk_of(path), reason)


class DiskAlarm:
    """Says once that a disk cannot take a file's writes and once that it has room again: a
    console line (``say``) and a ``disk_full`` / ``disk_ok`` record (``emit``, which reaches
    the log when the log can write). One alarm per disk, however many files fail on it."""

    def __init__(self, say: Callable[[str], None] | None = None,
                 emit: Callable[..., Any] | None = None) -> None:
        self.say = say or log.warning
        self.emit = emit
        self.failing: dict[str, tuple[StorageError, float]] = {}  # what -> error, since (monotonic)
        self._hit: dict[str, dict[str, str]] = {}  # disk -> {what: path} that failed since it was told
        self._since: dict[str, float] = {}  # disk -> when it was told full
        self.alarms = 0

    def failed(self, what: str, exc: StorageError, meanwhile: str) -> None:
        if what in self.failing:
            return
        told = any(e.disk == exc.disk for e, _ in self.failing.values())
        self.failing[what] = (exc, time.monotonic())
        self._hit.setdefault(exc.disk, {})[what] = exc.path
        self._since.setdefault(exc.disk, time.monotonic())
        if told:
            return
        self.alarms += 1
        self.say(f"{exc}: {meanwhile}")
        if self.emit is not None:
            self.emit(DISK_FULL, disk=exc.disk, path=exc.path, what=what, reason=exc.reason,
                      at=time.time())

    def cleared(self, what: str) -> None:
        entry = self.failing.pop(what, None)
        if entry is None:
            return
        exc, _ = entry
        if any(e.disk == exc.disk for e, _ in self.failing.values()):
            return
        took = time.monotonic() - self._since.pop(exc.disk, time.monotonic())
        paths = sorted(self._hit.pop(exc.disk, {what: exc.path}).values())
        self.say(f"{exc.disk} takes writes again after {took:.1f} s: {' and '.join(paths)} "
                 f"{'are' if len(paths) > 1 else 'is'} up to date")
        if self.emit is not None:
            self.emit(DISK_OK, disk=exc.disk, path=exc.path, what=what, after_s=round(took, 3))


# -- who writes which record: the catalogue (teop_hw.event_catalogue) ------------------------
REFUSED = MESSAGE_REFUSED
"""The kind of a refusal logged by whoever refused (fields ``signer``, ``key``, ``reason``)."""


def records_of(payload: bytes) -> list[dict[str, Any]]:
    """The records of one ``log/**`` message (one JSON object a line); lines that are not
    records are skipped."""
    out = []
    for line in payload.split(b"\n"):
        if not line.strip():
            continue
        try:
            rec = _DECODER.decode(line)
        except (ValueError, RecursionError):
            continue
        if isinstance(rec, dict):
            out.append(rec)
    return out


def parse_id(rid: Any) -> tuple[str, int] | None:
    """``"R1/ab12cd34.0/17"`` -> (stream ``"R1/ab12cd34.0"``, 17); None if not an id."""
    if not isinstance(rid, str):
        return None
    stream, _, seq = rid.rpartition("/")
    if not stream or not (seq.isascii() and seq.isdigit()) or len(seq) > 18:  # no sink counts to 10^18
        return None
    return stream, int(seq)


class _Seen:
    """The sequence numbers of one stream already written: a floor plus those above it."""

    __slots__ = ("floor", "above")

    def __init__(self) -> None:
        self.floor = 0
        self.above: set[int] = set()

    def __contains__(self, seq: int) -> bool:
        return seq <= self.floor or seq in self.above

    def add(self, seq: int) -> None:
        if seq > self.floor:
            self.above.add(seq)
            self._compact()

    def raise_floor(self, low: int) -> None:
        """Everything below ``low`` was delivered or dropped by the sink: no need to remember it."""
        if low - 1 > self.floor:
            self.floor = low - 1
            self.above = {s for s in self.above if s > self.floor}
        self._compact()

    def left_above(self, seqs: set[int], low: int) -> int:
        """How many ids above the floor it would keep once ``seqs`` are added and ``low`` raises it."""
        floor = max(self.floor, low - 1)
        above = {s for s in self.above if s > floor} | {s for s in seqs if s > floor}
        while floor + 1 in above:
            floor += 1
            above.discard(floor)
        return len(above)

    def _compact(self) -> None:
        while self.floor + 1 in self.above:
            self.floor += 1
            self.above.discard(self.floor)


class _Streams:
    """The streams a log has written, each with its :class:`_Seen` (bounded, see
    :data:`STREAMS_MAX`): least recently used first, per source."""

    def __init__(self, total: int = STREAMS_MAX, per_source: int = STREAMS_PER_SOURCE,
                 idle_s: float = STREAM_IDLE_S, clock: Callable[[], float] = time.monotonic) -> None:
        self.total, self.per_source, self.idle_s, self._clock = total, per_source, idle_s, clock
        self._by_source: dict[str, OrderedDict[str, tuple[_Seen, float]]] = {}
        self.count = 0
        self.evicted = 0

    def __len__(self) -> int:
        return self.count

    def get(self, stream: str) -> _Seen | None:
        streams = self._by_source.get(stream.split("/", 1)[0])
        hit = streams.get(stream) if streams is not None else None
        if hit is None:
            return None
        assert streams is not None
        streams[stream] = (hit[0], self._clock())
        streams.move_to_end(stream)
        return hit[0]

    def admit(self, stream: str, *, force: bool = False) -> _Seen | str:
        """The stream's record of ids, made room for if new; or why it cannot be (``force``:
        the least recently used goes even if not idle, for a follower or a log read at start)."""
        seen = self.get(stream)
        if seen is not None:
            return seen
        if len(stream) > STREAM_NAME_MAX:
            return f"a stream name of {len(stream)} characters (at most {STREAM_NAME_MAX})"
        source = stream.split("/", 1)[0]
        mine = self._by_source.get(source)
        if mine is not None and len(mine) >= self.per_source and not self._evict(source, force):
            return (f"{source[:40]!r} writes {len(mine)} streams, none silent for {self.idle_s:g} s "
                    f"(at most {self.per_source} a source)")
        if self.count >= self.total and not self._evict(None, force):
            return f"the log remembers {self.count} streams, none silent for {self.idle_s:g} s"
        seen = _Seen()
        self._by_source.setdefault(source, OrderedDict())[stream] = (seen, self._clock())
        self.count += 1
        return seen

    def _evict(self, source: str | None, force: bool) -> bool:
        """Forget the least recently used stream (of ``source``, or of all) if idle enough."""
        pools = [source] if source is not None else list(self._by_source)
        oldest: tuple[float, str, str] | None = None
        for src in pools:
            streams = self._by_source.get(src)
            if streams:
                name, (_, used) = next(iter(streams.items()))
                if oldest is None or used < oldest[0]:
                    oldest = (used, src, name)
        if oldest is None or (not force and self._clock() - oldest[0] < self.idle_s):
            return False
        streams = self._by_source[oldest[1]]
        del streams[oldest[2]]
        if not streams:
            del self._by_source[oldest[1]]
        self.count -= 1
        self.evicted += 1
        return True


class EventSink:
    """Emits events of one source (a host or the distributor) towards the site's event log.

    ``emit`` is synchronous and cheap: it stamps the record, buffers it and schedules a
    hand-over ``flush_delay_s`` later (at once when ``batch_max`` records are waiting; 0
    means the next loop iteration). One batch is in flight at a time; a batch that is not
    acknowledged goes again after a back-off. Call ``await flush(timeout)`` before
    the process or the transport goes away, then ``close()``.
    """

    def __init__(self, transport: Transport, source: str, *, capacity: int = CAPACITY,
                 batch_max: int = BATCH_MAX, ack_timeout_s: float = ACK_TIMEOUT_S,
                 flush_delay_s: float = FLUSH_DELAY_S) -> None:
        self._transport = transport
        self.source = source
        self.stream = f"{source}/{BOOT}.{next(_sinks)}"
        self._key = transport.key(wire.EVENTS_INBOX)
        self.capacity = max(1, capacity)
        self.batch_max = max(1, batch_max)
        self.ack_timeout_s = ack_timeout_s
        self.flush_delay_s = flush_delay_s
        self._timer: asyncio.TimerHandle | None = None
        self._seq = 0
        self._buf: deque[dict[str, Any]] = deque()
        self._inflight: list[dict[str, Any]] = []
        self._dropped = 0  # not yet reported in a records_dropped record
        self.dropped_total = 0
        self.delivered = 0
        self.attempts = 0  # hand-over queries sent, acknowledged or not
        self._pump: asyncio.Task | None = None
        self._hurry = asyncio.Event()  # cuts a back-off short (flush)
        self._closed = False
        self._held: list[dict[str, Any]] | None = None  # hold(): records of a decision not yet saved
        self._on_held: Callable[[], None] | None = None

    @property
    def pending(self) -> int:
        """Records not yet acknowledged by a log (held ones too)."""
        return len(self._buf) + len(self._inflight) + len(self._held or ())

    # -- holding: records of a decision go out only once it is saved --------------------------
    def hold(self, on_held: Callable[[], None] | None = None) -> None:
        """From now on records wait (without an id) until :meth:`release` stamps and sends them
        or :meth:`discard_held` drops them (a decision taken back). ``on_held`` is called
        when a record starts waiting, so the owner saves soon."""
        if self._held is None:
            self._held = []
        self._on_held = on_held

    @property
    def held(self) -> int:
        return len(self._held or ())

    def release(self) -> None:
        """The held records get their ids, in order, and go (the sink keeps holding)."""
        if not self._held:
            return
        held, self._held = self._held, []
        now = time.time()
        for record in held:
            self._seq += 1
            record["ts"] = now  # the decision took effect now, once saved
            record["id"] = f"{self.stream}/{self._seq}"
            self._buf.append(record)
        if len(self._buf) + len(self._inflight) > self.capacity:
            self._trim()
        self._wake(now=len(self._buf) >= self.batch_max)

    def stop_holding(self) -> None:
        """Records go at once again (the held ones first)."""
        self.release()
        self._held = None
        self._on_held = None

    def discard_held(self, start: int = 0, end: int | None = None) -> int:
        """Drop the held records ``[start:end]`` (their decision did not happen); how many."""
        if not self._held:
            return 0
        gone = len(self._held[start:end])
        del self._held[start:end]
        return gone

    def emit(self, kind: str, **fields: Any) -> dict[str, Any]:
        """Record an event now; returns the record. Call it on the event loop's thread."""
        if self._held is not None:
            record = {"ts": time.time(), "kind": kind, **fields}
            self._held.append(record)
            if len(self._held) == 1 and self._on_held is not None:
                self._on_held()
            return record
        self._seq += 1
        record = {"ts": time.time(), "kind": kind, **fields, "id": f"{self.stream}/{self._seq}"}
        self._buf.append(record)
        if len(self._buf) + len(self._inflight) > self.capacity:
            self._trim()
        self._wake(now=len(self._buf) >= self.batch_max)
        return record

    def _trim(self) -> None:
        """Drop the oldest buffered records beyond capacity (they are counted and reported)."""
        while self._buf and len(self._buf) + len(self._inflight) > self.capacity:
            old = self._buf.popleft()
            # A lost records_dropped report carries its count over to the next one.
            self._dropped += int(old.get("count", 0)) if old["kind"] == RECORDS_DROPPED else 1
            if old["kind"] != RECORDS_DROPPED:
                self.dropped_total += 1

    def _wake(self, now: bool = False) -> None:
        if self._closed or (self._pump is not None and not self._pump.done()):
            return
        if self._timer is not None and not now:
            return  # a hand-over is already due
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return  # no loop here: the records wait for the next emit or flush on the loop
        if now or self.flush_delay_s <= 0:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
            self._pump = loop.create_task(self._run())  # starts on the next loop iteration
        else:
            self._timer = loop.call_later(self.flush_delay_s, self._due)

    def _due(self) -> None:
        self._timer = None
        self._wake(now=True)

    def _next_batch(self) -> list[dict[str, Any]]:
        batch: list[dict[str, Any]] = []
        if self._dropped:
            self._seq += 1
            batch.append({"ts": time.time(), "kind": RECORDS_DROPPED, "source": self.source,
                          "count": self._dropped, "id": f"{self.stream}/{self._seq}"})
            log.warning("event sink %s: buffer full, %d oldest records dropped", self.source,
                        self._dropped)
            self._dropped = 0
        while self._buf and len(batch) < self.batch_max:
            batch.append(self._buf.popleft())
        return batch

    async def _run(self) -> None:
        delay = BACKOFF_S[0]
        while self._buf or self._dropped:
            self._inflight = self._next_batch()
            ok = await self._send(self._inflight)
            if ok:
                self.delivered += len(self._inflight)
                self._inflight = []
                delay = BACKOFF_S[0]
                continue
            # Not acknowledged: the batch goes back to the front, oldest first, and waits.
            self._buf.extendleft(reversed(self._inflight))
            self._inflight = []
            self._trim()
            self._hurry.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._hurry.wait(), delay * random.uniform(0.5, 1.0))
            delay = min(BACKOFF_S[1], delay * 2)

    def _low(self, batch: list[dict[str, Any]]) -> int:
        """The lowest seq not yet acknowledged: everything below it was delivered or dropped."""
        head: list[dict[str, Any]] = []
        for rec in self._buf:  # in seq order but for records_dropped reports in front
            head.append(rec)
            if rec["kind"] != RECORDS_DROPPED:
                break
        return min((int(r["id"].rpartition("/")[2]) for r in itertools.chain(batch, head)),
                   default=self._seq + 1)

    async def _send(self, batch: list[dict[str, Any]]) -> bool:
        self.attempts += 1
        try:
            payload = _ENCODER.encode(wire.EventBatch(stream=self.stream, source=self.source, low=self._low(batch),
                                                      records=batch))
            await self._transport.request(self._key, payload, timeout=self.ack_timeout_s)
        except TransportError as exc:  # refused, no log yet, no answer: keep and retry
            log.debug("event sink %s: %d records not acknowledged: %s", self.source, len(batch), exc)
            return False
        except Exception:  # a bug must not cost the buffer: keep the batch, retry later
            log.exception("event sink %s: hand-over failed", self.source)
            return False
        return True

    async def flush(self, timeout: float) -> bool:
        """Hand every buffered record over; True once all are acknowledged within ``timeout``
        (records held for a save that has not happened stay held)."""
        end = time.monotonic() + timeout
        while self._buf or self._inflight or self._dropped:  # held records wait for their save
            if self._closed:
                return False
            self._wake(now=True)
            self._hurry.set()
            left = end - time.monotonic()
            if left <= 0 or self._pump is None:
                return False
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(asyncio.shield(self._pump), min(left, 0.05))
        return True

    def close(self) -> None:
        """Stop handing over; records still pending are given up (``pending`` says how many)."""
        self._closed = True
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._pump is not None:
            self._pump.cancel()


class EventLog:
    """Serves a site's event inbox and writes the records to a JSON Lines file (or nowhere).

    With ``follow=True`` it serves nothing and only watches the records another log
    accepted (``<prefix>/log/**``): ``teop submit --wait`` and the console use that.
    With ``keep=False`` (a J_Dist that runs for months) ``records`` and ``finished`` stay
    empty: the file (and the followers) have the records, only ``counts`` is kept.
    """

    def __init__(self, transport: Transport, path: str | Path | None, *, follow: bool = False,
                 site: str | None = None, alarm: DiskAlarm | None = None, keep: bool = True) -> None:
        self.keep = keep
        self.path = Path(path) if path else None
        self.follow = follow
        self.site = site or transport.prefix
        self._fd: int | None = None
        self.alarm = alarm or DiskAlarm()
        self._backlog: list[dict[str, Any]] = []  # the log's own records a full disk refused
        self._repaired: dict[str, Any] | None = None
        self.refused = 0  # batches refused because the file could not take them
        self.refusals = 0  # batches (or records) the log would not write: its bounds, a console's kinds
        self._transport = transport
        self.counts: Counter[str] = Counter()
        self.finished: dict[str, dict[str, Any]] = {}
        self.records: list[dict[str, Any]] = []
        self._listeners: list[Callable[[dict[str, Any]], None]] = []
        self._changed = asyncio.Event()
        self._seen = _Streams(STREAMS_MAX, STREAMS_PER_SOURCE, STREAM_IDLE_S)
        self._refusals = (REFUSALS_PER_S, time.monotonic(), 0)  # tokens, at, suppressed
        self.duplicates = 0
        self.last_ts = 0.0
        self.stream = f"log/{BOOT}.{next(_sinks)}"
        self._seq = 0
        self._started = False
        self._closed = False

    @property
    def streams(self) -> int:
        """Streams whose written ids the log remembers now (at most :data:`STREAMS_MAX`)."""
        return len(self._seen)

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the file for appending, write the header and start serving (or following).

        Raises ConfigError naming the path when it cannot be written.
        """
        if self._started:
            return
        if self.path:
            self._open_file(self.path)
        try:
            if self.follow:
                self._transport.subscribe(self._transport.key(wire.LOG_ALL), self._on_follow)
            else:
                self._transport.serve(self._transport.key(wire.EVENTS_INBOX), self._inbox)
        except TransportError:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None
            raise
        self._started = True
        if self.path:
            self.note(LOG_STARTED, site=self.site, version=__version__, pid=os.getpid(),
                      path=str(self.path))
            if self._repaired:
                self.note(LOG_REPAIRED, path=str(self.path), **self._repaired)

    def _open_file(self, path: Path) -> None:
        where = str(path)
        if path.is_dir():
            raise ConfigError(where, "--events", "is a directory, not an event log file")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            if path.is_file() and path.stat().st_size:
                self._cut_torn_tail(path)
                self._seed(path)
            # O_APPEND and one os.write a batch: a batch lands whole at the end, or is cut back
            self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except OSError as exc:
            raise ConfigError(where, "--events", f"cannot write the event log: "
                                                 f"{exc.strerror or exc}") from exc

    def _cut_torn_tail(self, path: Path) -> None:
        """A last line without its newline was torn by a crash of the writer (its batch was
        never acknowledged, so its sink sends it again): cut it off, and say so in the log."""
        size = path.stat().st_size
        with path.open("r+b") as fh:
            fh.seek(max(0, size - 1))
            if fh.read(1) == b"\n":
                return
            keep, chunk = 0, 65536
            end = size
            while end > 0:  # the last newline, read backwards a chunk at a time
                start = max(0, end - chunk)
                fh.seek(start)
                at = fh.read(end - start).rfind(b"\n")
                if at >= 0:
                    keep = start + at + 1
                    break
                end = start
            fh.seek(keep)
            torn = fh.read(200)
            fh.truncate(keep)
        self._repaired = {"cut_bytes": size - keep, "text": torn.decode("utf-8", "replace")}
        log.warning("event log %s: cut off a torn last line (%d bytes) left by a crash", path, size - keep)

    def _write(self, records: list[dict[str, Any]]) -> list[str]:
        """Append ``records`` whole or not at all; the lines written. Raises StorageError
        (the file is cut back to where it was) when the disk cannot take them."""
        lines = [_encode(rec) for rec in records]
        if self._fd is None or not lines:
            return lines
        data = ("\n".join(lines) + "\n").encode()
        start = os.lseek(self._fd, 0, os.SEEK_END)
        try:
            view = memoryview(data)
            while view:  # a short write (the disk filling up) goes on until done or refused
                view = view[_write_fd(self._fd, view):]
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, start)  # never a torn line: what went in comes out
            assert self.path is not None
            raise storage_error(self.path, exc) from None
        return lines

    def _seed(self, path: Path) -> None:
        """Ids already in an existing log are never written again (a restart after a crash)."""
        with path.open("rb") as fh:
            for line in fh:
                at = line.rfind(b'"id":"')  # the record's own id is its last key
                if at < 0:
                    continue
                end = line.find(b'"', at + 6)
                parsed = parse_id(line[at + 6:end].decode("utf-8", "replace"))
                if parsed:
                    seen = self._seen.admit(parsed[0], force=True)
                    if isinstance(seen, _Seen):
                        seen.add(parsed[1])

    def close(self) -> None:
        """Write ``log_closed`` and close the file; later batches are refused (sinks keep them)."""
        if self._closed:
            return
        if self._fd is not None and self._started:
            self.note(LOG_CLOSED, records=len(self.records), duplicates=self.duplicates)
        self._closed = True
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None

    # -- records ---------------------------------------------------------------------------------
    def note(self, kind: str, **fields: Any) -> None:
        """A record from the run itself (e.g. a script step that could not apply)."""
        if self._closed:
            return
        self._seq += 1
        record = {"ts": time.time(), "kind": kind, **fields, "id": f"{self.stream}/{self._seq}"}
        try:
            self._accept([record], "log")
        except StorageError:
            self._backlog.append(record)  # written before the next batch that fits

    def on_event(self, listener: Callable[[dict[str, Any]], None]) -> None:
        self._listeners.append(listener)

    async def _inbox(self, payload: bytes, _key: str) -> bytes:
        if self._closed:
            raise TransportError("the event log is closed")
        try:
            msg = wire.decode(payload, wire.EventBatch, what="event batch", limit=wire.EVENT_BATCH_LIMIT)
        except AgentRejected as exc:
            raise ValueError(str(exc)) from None
        stream, source, batch, low = msg.stream, msg.source, msg.records, msg.low
        seen = self._seen.admit(stream)
        if isinstance(seen, str):
            raise self._refuse(source or stream.split("/", 1)[0], _key, f"new stream {stream[:60]!r} refused: {seen}")
        fresh: list[dict[str, Any]] = []
        seqs: set[int] = set()
        live = 0
        for rec in batch:
            parsed = parse_id(rec.get("id")) if isinstance(rec, dict) else None
            if parsed is None or parsed[0] != stream or not _is_event(rec):
                continue  # not a record of this stream: never written
            if rec["kind"].startswith(LIVE):
                live += 1  # a console's own kind: never written, and acknowledged (no sink retries it forever)
                continue
            if parsed[1] in seen or parsed[1] in seqs:
                self.duplicates += 1
                continue
            seqs.add(parsed[1])
            fresh.append(rec)
        if len(seen.above) + len(seqs) > SEEN_ABOVE_MAX and seen.left_above(seqs, low) > SEEN_ABOVE_MAX:
            raise self._refuse(source or stream.split("/", 1)[0], _key,
                               f"stream {stream[:60]!r} leaves over {SEEN_ABOVE_MAX} ids unwritten below its highest")
        try:
            self._accept(fresh, source or stream.split("/", 1)[0])
        except StorageError as exc:  # not acknowledged: the sink keeps the batch and retries
            self.refused += 1
            raise TransportError(f"event log: {exc}") from None
        for n in seqs:  # only what is in the file counts as seen
            seen.add(n)
        seen.raise_floor(low)
        if live:
            self._refuse(source or stream.split("/", 1)[0], _key,
                         f"{live} record(s) of stream {stream[:60]!r} with a console's own kind ({LIVE}*): not written")
        return _ENCODER.encode(wire.EventAck(len(batch), len(fresh)))

    def _refuse(self, source: str, key: str, reason: str) -> TransportError:
        """A batch refused: logged as ``message_refused`` (``signer`` is the batch's source, which
        the guard has checked on a signed site), at most :data:`REFUSALS_PER_S` a second."""
        tokens, at, suppressed = self._refusals
        now = time.monotonic()
        tokens = min(REFUSALS_PER_S, tokens + (now - at) * REFUSALS_PER_S)
        if tokens >= 1:
            self.note(REFUSED, signer=source[:64], key=key[-120:], reason=reason[:300], suppressed=suppressed)
            tokens, suppressed = tokens - 1, 0
        else:
            suppressed += 1
        self._refusals = (tokens, now, suppressed)
        self.refusals += 1
        return TransportError(f"event log: {reason}")

    def _on_follow(self, _key: str, payload: bytes) -> None:
        fresh = []
        for rec in records_of(payload):
            parsed = parse_id(rec.get("id"))
            if parsed is None or not _is_event(rec):
                continue
            seen = self._seen.admit(parsed[0], force=True)  # a follower's dedupe: the oldest goes
            if isinstance(seen, str):
                continue  # no stream of the log's has such a name
            if parsed[1] in seen:
                self.duplicates += 1
                continue
            seen.add(parsed[1])
            fresh.append(rec)
        try:
            self._accept(fresh, None)
        except StorageError as exc:  # a follower's copy: the site's own log has these records
            log.debug("event log (following): %s", exc)

    def _accept(self, fresh: list[dict[str, Any]], source: str | None) -> None:
        """Write, count, tell listeners and (serving) re-publish records seen for the first
        time. Raises StorageError, with nothing written, when the file cannot take them."""
        if not fresh:
            return
        backlog = self._backlog  # the log's own records a full disk refused go first
        try:
            lines = self._write(backlog + fresh)  # one write, in the file before the ack
        except StorageError as exc:
            self.alarm.failed("events", exc, "the hosts keep their records until the event log "
                                             "can take them")
            raise
        self.alarm.cleared("events")
        if backlog:
            self._backlog = []
            self._told(backlog, lines[:len(backlog)], "log")
        self._told(fresh, lines[len(backlog):], source)

    def _told(self, fresh: list[dict[str, Any]], lines: list[str], source: str | None) -> None:
        """Records written: re-publish them, count them and tell the listeners."""
        if source is not None and not self.follow and self._started:
            key = self._transport.key(wire.log(source))
            try:  # the batch as one message: a put per batch, not per record
                self._transport.publish(key, "\n".join(lines).encode())
            except TransportError as exc:  # followers miss it; the file has it
                log.debug("event log: cannot re-publish: %s", exc)
        keep = self.keep
        for rec in fresh:
            if keep:
                self.records.append(rec)
            kind = rec["kind"]
            self.counts[kind] += 1
            if keep and kind in ("job_done", "job_failed") and "job" in rec:
                self.finished[str(rec["job"])] = rec
            for listener in self._listeners:
                try:
                    listener(rec)
                except Exception:  # a listener's bug must not cost the log a record
                    log.exception("event listener failed on %s", kind)
        self.last_ts = time.monotonic()
        self._changed.set()

    # -- waiting ---------------------------------------------------------------------------------
    async def wait_finished(self, jobs: set[str], timeout: float | None = None) -> bool:
        """Wait until every job in ``jobs`` has a job_done or job_failed record."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not jobs <= self.finished.keys():
            self._changed.clear()
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return False
            try:
                await asyncio.wait_for(self._changed.wait(), left)
            except asyncio.TimeoutError:
                return False
        return True

    async def settle(self, quiet_s: float = 0.2, max_s: float = 2.0) -> None:
        """Wait until no event has arrived for ``quiet_s`` (late records still in flight)."""
        end = time.monotonic() + max_s
        while time.monotonic() < end and time.monotonic() - self.last_ts < quiet_s:
            await asyncio.sleep(quiet_s / 4)


def _write_fd(fd: int, data: memoryview) -> int:
    """The one place the log's bytes reach the file (a short count when the disk fills up)."""
    return os.write(fd, data)


def _is_event(rec: dict[str, Any]) -> bool:
    ts = rec.get("ts")
    return (isinstance(ts, (int, float)) and not isinstance(ts, bool) and math.isfinite(ts)
            and isinstance(rec.get("kind"), str))


def read_log(path: str | Path) -> tuple[list[dict[str, Any]], list[str]]:
    """Read a log file; returns (records, problems) where problems name bad lines.

    Raises ConfigError for what is no event log at all (see :func:`read_log_lines`).
    """
    records, problems = read_log_lines(path)
    return records, [f"line {n}: {text}" for n, text in problems]


def read_log_lines(path: str | Path) -> tuple[list[dict[str, Any]], list[tuple[int, str]]]:
    """Read a log file; returns (records, [(line number, problem)]).

    Every record gets its line number as ``_line``. Raises ConfigError for what is no event
    log at all: a missing, unreadable or non-regular file, binary data, or a last line cut
    off mid-record (a truncated log).
    """
    p = Path(path)
    where = str(p)
    if p.is_dir():
        raise ConfigError(where, "", "is a directory, not an event log")
    if not p.exists():
        raise ConfigError(where, "", "no such file")
    if not p.is_file():
        raise ConfigError(where, "", "not a regular file")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(where, "", f"cannot read: {exc.strerror or exc}") from exc
    if b"\x00" in data:
        raise ConfigError(where, "", "binary data, not a JSON Lines event log")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(where, "", f"not UTF-8 text (byte {exc.start}): not an event log") from None
    records: list[dict[str, Any]] = []
    problems: list[tuple[int, str]] = []
    lines = text.split("\n")
    if lines and not lines[-1].strip():
        lines.pop()  # the text after the last newline
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except RecursionError:
            problems.append((n, "nested too deeply"))
            continue
        except ValueError as exc:
            if n == len(lines) and not text.endswith("\n"):
                raise ConfigError(where, f"line {n}", "truncated: the last record is cut off "
                                                      "(is the log still being written?)") from None
            problems.append((n, f"not JSON ({getattr(exc, 'msg', exc)})"))
            continue
        if not isinstance(rec, dict) or not _is_event(rec):
            problems.append((n, "not an event record (a record needs a finite numeric 'ts' and "
                                "a string 'kind')"))
            continue
        rec["_line"] = n
        records.append(rec)
    return records, problems
