"""The event log: JSON Lines, one object a line, every line with ``ts`` and ``kind``.

Components emit through an :class:`EventSink` (a Zenoh publisher on
``<prefix>/events/<source>``); one :class:`EventLog` per run subscribes and writes the file.
Kinds and their fields (README "Event log" has the full table)::

    job_submitted   job, tasks, sequences
    agent_released  agent, job, tasks, resources, serves, sets, epoch
    agent_hop       agent, src, dst
    task_start      robot, job, task, agent, resources, seq
    task_end        robot, job, task, agent, resources, seq, ok
    agent_returned  agent, job, resources, ok
    job_done        job
    job_failed      job, reason
    robot_joined / robot_left   robot, reason
    sequence_updated            robot, version
    agent_rejected  node, reason
"""

from __future__ import annotations

import asyncio
import json
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable, TextIO

from .transport import Transport



class EventSink:
    """Emits events of one source (a host or the distributor) onto the site's event bus."""

    def __init__(self, transport: Transport, source: str) -> None:
        self._transport = transport
        self._key = transport.key("events", source)

    def emit(self, kind: str, **fields: Any) -> dict[str, Any]:
        record = {"ts": time.time(), "kind": kind, **fields}
        self._transport.publish(self._key, json.dumps(record, separators=(",", ":")).encode())
        return record


class EventLog:
    """Subscribes to a site's events and writes them to a JSON Lines file (or nowhere)."""

    def __init__(self, transport: Transport, path: str | Path | None) -> None:
        self.path = Path(path) if path else None
        self._file: TextIO | None = None
        self._transport = transport
        self.counts: Counter[str] = Counter()
        self.finished: dict[str, dict[str, Any]] = {}
        self.records: list[dict[str, Any]] = []
        self._listeners: list[Callable[[dict[str, Any]], None]] = []
        self._changed = asyncio.Event()
        self.last_ts = 0.0

    def start(self) -> None:
        if self.path:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("w", encoding="utf-8")
        self._transport.subscribe(self._transport.key("events", "**"), self._on_event)

    def note(self, kind: str, **fields: Any) -> None:
        """A record from the run itself (e.g. a script step that could not apply)."""
        self._on_event("", json.dumps({"ts": time.time(), "kind": kind, **fields}).encode())

    def on_event(self, listener: Callable[[dict[str, Any]], None]) -> None:
        self._listeners.append(listener)

    def _on_event(self, _key: str, payload: bytes) -> None:
        try:
            record = json.loads(payload)
        except ValueError:
            return
        if self._file:
            self._file.write(json.dumps(record, separators=(",", ":")) + "\n")
        self.records.append(record)
        kind = record.get("kind", "")
        self.counts[kind] += 1
        self.last_ts = time.monotonic()
        if kind in ("job_done", "job_failed"):
            self.finished[record["job"]] = record
        for listener in self._listeners:
            listener(record)
        self._changed.set()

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

    def close(self) -> None:
        if self._file:
            self._file.flush()
            self._file.close()
            self._file = None


def read_log(path: str | Path) -> tuple[list[dict[str, Any]], list[str]]:
    """Read a log file; returns (records, problems) where problems name bad lines."""
    records, problems = [], []
    with Path(path).open(encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except ValueError as exc:
                problems.append(f"line {n}: not JSON ({exc.msg})")
                continue
            if not isinstance(rec, dict) or not isinstance(rec.get("ts"), (int, float)) \
                    or not isinstance(rec.get("kind"), str):
                problems.append(f"line {n}: a record needs a numeric 'ts' and a string 'kind'")
                continue
            rec["_line"] = n
            records.append(rec)
    return records, problems
