"""The event path over real Zenoh sessions on loopback: every record reaches the log once.

Each test opens its own router on a free 127.0.0.1 port and client sessions through the
public Transport, like a site's hosts and `teop jdist` do.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any, AsyncIterator

import pytest

from teop_hw.errors import ConfigError, MigrationError
from teop_hw.events import EventLog, EventSink, read_log, records_of
from teop_hw.transport import Transport, open_session

from .conftest import ROOT
from .waits import routed as waits_routed
from .waits import until

PREFIX = "teop/ev-test"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Site:
    """A router and the sessions opened on it; everything is closed at the end."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.router: Any = None
        self.transports: list[Transport] = []

    async def start_router(self) -> None:
        self.router = await asyncio.to_thread(open_session, mode="router", listen=[self.endpoint])

    async def stop_router(self) -> None:
        router, self.router = self.router, None
        if router is not None:
            await asyncio.to_thread(router.close)

    async def session(self) -> Transport:
        t = await Transport.open(PREFIX, connect=[self.endpoint])
        self.transports.append(t)
        return t

    async def close(self) -> None:
        await asyncio.gather(*(t.close() for t in self.transports), return_exceptions=True)
        await self.stop_router()


@pytest.fixture
async def site() -> AsyncIterator[Site]:
    s = Site()
    await s.start_router()
    try:
        yield s
    finally:
        await s.close()


async def _ask(t: Transport, key: str, payload: bytes) -> bytes:
    """A query, retried while the queryable's declaration is still on its way to us."""
    async def answer() -> tuple[bytes] | None:
        try:
            return (await t.request(key, payload, timeout=2.0),)
        except MigrationError:
            return None

    return (await until(answer, 10.0, f"an answer on {key}", every=0.05))[0]


def _lines(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _ids_once(path: Path) -> Counter[str]:
    counts = Counter(r["id"] for r in _lines(path))
    assert max(counts.values()) == 1, [i for i, n in counts.items() if n > 1]
    return counts


async def test_records_reach_the_log_once_with_header_ids_and_close(site, tmp_path):
    path = tmp_path / "ev.jsonl"
    log = EventLog(await site.session(), path)
    log.start()
    sink = EventSink(await site.session(), "R1")
    sent = [sink.emit("task_start", robot="R1", n=i) for i in range(50)]
    assert await sink.flush(5.0) and sink.pending == 0
    log.close()
    recs = _lines(path)
    assert recs[0]["kind"] == "log_started" and recs[0]["site"] == PREFIX
    assert recs[0]["pid"] == os.getpid() and recs[0]["version"]
    assert recs[-1]["kind"] == "log_closed" and recs[-1]["records"] == 51  # header + 50
    body = [r for r in recs if r["kind"] == "task_start"]
    assert [r["n"] for r in body] == list(range(50))  # in order, once each
    assert [r["id"] for r in body] == [r["id"] for r in sent]
    assert len({r["id"] for r in recs}) == len(recs)
    assert log.counts["task_start"] == 50


async def test_one_batch_in_flight_and_emit_is_cheap(site, tmp_path):
    log = EventLog(await site.session(), None)
    log.start()
    sink = EventSink(await site.session(), "R1", batch_max=100)
    t0 = time.perf_counter()
    for i in range(2000):
        sink.emit("agent_hop", agent="A", src="R1", dst="R2", i=i)
    emit_s = time.perf_counter() - t0
    assert emit_s < 1.0  # synchronous, no I/O: well under a millisecond a record
    assert await sink.flush(10.0)
    # 2000 records in batches of at most 100, one query at a time
    assert 20 <= sink.attempts <= 40
    assert [r["i"] for r in log.records] == list(range(2000))


async def test_a_lone_record_reaches_the_log_within_milliseconds(site):
    log = EventLog(await site.session(), None)
    log.start()
    sink = EventSink(await site.session(), "R1")
    sink.emit("warm-up")
    assert await sink.flush(5.0)
    delays = []
    for i in range(20):
        t0 = time.monotonic()
        sink.emit("agent_hop", i=i)
        await until(lambda n=i + 1: log.counts["agent_hop"] == n, timeout=5.0, every=0.002)  # fine-grained: the wait is the measurement
        delays.append(time.monotonic() - t0)
    # gathered for FLUSH_DELAY_S (5 ms), then one query: well under 50 ms
    assert sorted(delays)[10] < 0.05, delays


async def test_a_sink_waits_for_a_late_log_without_spinning(site, tmp_path):
    sink = EventSink(await site.session(), "R1")
    for i in range(5):
        sink.emit("robot_joined", robot="R1", i=i)
    cpu0 = time.process_time()
    assert not await sink.flush(1.5)  # nobody serves the inbox yet
    cpu = time.process_time() - cpu0
    assert sink.pending == 5
    assert sink.attempts <= 40 and cpu < 0.5, (sink.attempts, cpu)  # back-off, no busy loop
    log = EventLog(await site.session(), tmp_path / "late.jsonl")
    log.start()  # `teop jdist` comes up after the hosts
    await until(lambda: len(log.records) == 6)  # header + 5, without a flush: retries find it
    assert [r.get("i") for r in log.records[1:]] == list(range(5))
    log.close()


async def test_records_emitted_while_the_log_is_away_arrive_exactly_once(site, tmp_path):
    path = tmp_path / "ev.jsonl"
    log_t = await site.session()
    log = EventLog(log_t, path)
    log.start()
    sink = EventSink(await site.session(), "R1")
    for i in range(10):
        sink.emit("task_end", robot="R1", n=i)
    await until(lambda: len(log.records) == 11)
    # The log's session goes away (its PC reboots)...
    log.close()
    await log_t.close()
    tried = sink.attempts
    for i in range(10, 30):
        sink.emit("task_end", robot="R1", n=i)
    await until(lambda: sink.attempts > tried, 10.0, "the sink trying the absent log")
    assert sink.pending > 0
    # ... and comes back, appending to the same file.
    log2 = EventLog(await site.session(), path)
    log2.start()
    assert await sink.flush(10.0)
    log2.close()
    counts = _ids_once(path)
    recs = _lines(path)
    assert sorted(r["n"] for r in recs if r["kind"] == "task_end") == list(range(30))
    assert [r["kind"] for r in recs].count("log_started") == 2
    assert [r["kind"] for r in recs].count("log_closed") == 2
    assert len(counts) == len(recs)


async def test_records_emitted_while_the_router_restarts_arrive_exactly_once(site, tmp_path):
    path = tmp_path / "ev.jsonl"
    log = EventLog(await site.session(), path)
    log.start()
    sink = EventSink(await site.session(), "R1")
    sink.emit("task_start", robot="R1", n=0)
    await until(lambda: len(log.records) == 2)
    await site.stop_router()  # both sessions lose their link
    tried = sink.attempts
    for i in range(1, 20):
        sink.emit("task_start", robot="R1", n=i)
    await until(lambda: sink.attempts > tried, 10.0, "the sink trying without a router")
    await site.start_router()  # the clients reconnect on their own
    assert await sink.flush(20.0)
    log.close()
    _ids_once(path)
    assert sorted(r["n"] for r in _lines(path) if r["kind"] == "task_start") == list(range(20))


async def test_a_replayed_batch_is_written_once(site, tmp_path):
    path = tmp_path / "ev.jsonl"
    log_t = await site.session()
    log = EventLog(log_t, path)
    log.start()
    raw = await site.session()
    batch = {"stream": "R7/feed.0", "source": "R7", "low": 1, "records": [
        {"ts": time.time(), "kind": "task_start", "robot": "R7", "id": f"R7/feed.0/{i}"}
        for i in range(1, 4)]}
    key = raw.key("events", "inbox")
    for _ in range(3):  # a sender that never saw the acknowledgement
        reply = json.loads(await _ask(raw, key, json.dumps(batch).encode()))
        assert reply["acked"] == 3
    assert log.duplicates == 6 and log.counts["task_start"] == 3
    log.close()
    await log_t.close()  # the log's process is gone (a closed log still serving would refuse)
    # The same batch after a restart of the log: the ids already in the file are not written again.
    log2 = EventLog(await site.session(), path)
    log2.start()
    await _ask(raw, key, json.dumps(batch).encode())
    log2.close()
    _ids_once(path)
    assert sum(1 for r in _lines(path) if r["kind"] == "task_start") == 3


async def test_a_late_acknowledgement_makes_a_duplicate_that_is_dropped(site, tmp_path):
    path = tmp_path / "ev.jsonl"
    log = EventLog(await site.session(), path)
    stalls = [0.6]

    def stall(rec: dict[str, Any]) -> None:
        if rec["kind"] == "slow" and stalls:
            time.sleep(stalls.pop())  # a busy PC: the ack leaves after the sender's timeout

    log.on_event(stall)
    log.start()
    sink = EventSink(await site.session(), "R1", ack_timeout_s=0.2)
    sink.emit("slow", n=0)
    for i in range(1, 5):
        sink.emit("fast", n=i)
    assert await sink.flush(10.0)
    await until(lambda: log.duplicates >= 1, 5.0, "the late batch's copy dropped")
    log.close()
    assert sink.attempts >= 2 and log.duplicates >= 1  # the batch came again and was dropped
    _ids_once(path)
    assert sorted(r["n"] for r in _lines(path) if "n" in r) == [0, 1, 2, 3, 4]


async def test_a_full_buffer_drops_the_oldest_and_says_so(site, tmp_path):
    sink = EventSink(await site.session(), "R1", capacity=10)
    for i in range(25):
        sink.emit("agent_hop", i=i)
    assert sink.pending == 10 and sink.dropped_total == 15
    log = EventLog(await site.session(), None)
    log.start()
    assert await sink.flush(5.0)
    kinds = [r["kind"] for r in log.records]
    assert kinds[0] == "records_dropped" and log.records[0]["count"] == 15
    assert log.records[0]["source"] == "R1"
    assert [r["i"] for r in log.records[1:]] == list(range(15, 25))


async def test_followers_see_each_accepted_record_once_and_serve_nothing(site, tmp_path):
    follower = EventLog(await site.session(), None, follow=True)
    follower.start()
    sink = EventSink(await site.session(), "R1")
    sink.emit("job_submitted", job="J1", tasks=["T1"])
    await until(lambda: sink.attempts >= 2, 10.0, "the sink trying again")  # unacknowledged: it tries again
    assert sink.pending == 1 and not follower.records  # a follower acknowledges nothing
    log = EventLog(await site.session(), None)
    log.start()
    sink.emit("job_done", job="J1")
    assert await sink.flush(5.0)
    assert await follower.wait_finished({"J1"}, timeout=5.0)
    await log.settle(quiet_s=0.2)
    assert [r["kind"] for r in follower.records] == ["job_submitted", "job_done"]
    assert [r["id"] for r in follower.records] == [r["id"] for r in log.records]


async def test_existing_log_is_appended_and_a_torn_tail_cut(site, tmp_path):
    path = tmp_path / "ev.jsonl"
    path.write_text('{"ts": 1.0, "kind": "job_submitted", "job": "old", "tasks": ["T1"]}\n'
                    '{"ts": 2.0, "kind": "task_sta')  # an earlier writer killed mid-line
    log = EventLog(await site.session(), path)
    log.start()
    log.note("script_error", reason="x")
    log.close()
    text = path.read_text()
    assert text.startswith('{"ts": 1.0, "kind": "job_submitted", "job": "old"')
    lines = text.splitlines()
    # The torn line (never acknowledged, so its sink sends it again) is cut off, and the log says so.
    recs = [json.loads(x) for x in lines[1:]]
    assert [r["kind"] for r in recs] == ["log_started", "log_repaired", "script_error", "log_closed"]
    assert recs[1]["cut_bytes"] == len('{"ts": 2.0, "kind": "task_sta')
    assert recs[1]["text"] == '{"ts": 2.0, "kind": "task_sta'


@pytest.mark.parametrize("case", ["directory", "under a file"])
async def test_an_unwritable_events_path_is_one_line(site, tmp_path, case):
    if case == "directory":
        path = tmp_path
    else:
        (tmp_path / "plain").write_text("x")
        path = tmp_path / "plain" / "ev.jsonl"
    log = EventLog(await site.session(), path)
    with pytest.raises(ConfigError) as err:
        log.start()
    msg = str(err.value)
    assert str(path) in msg and "\n" not in msg
    assert ("directory" in msg) if case == "directory" else ("cannot write the event log" in msg)


_LOG_PROCESS = """
import asyncio, sys
from teop_hw.events import EventLog
from teop_hw.transport import Transport

async def main():
    t = await Transport.open(sys.argv[1], connect=[sys.argv[2]])
    log = EventLog(t, sys.argv[3])
    log.start()
    print("up", flush=True)
    await asyncio.Event().wait()  # serves until the test kills it

asyncio.run(main())
"""


async def test_kill_9_of_the_log_process_loses_no_acknowledged_record(site, tmp_path):
    path = tmp_path / "ev.jsonl"
    proc = subprocess.Popen([sys.executable, "-c", _LOG_PROCESS, PREFIX, site.endpoint, str(path)],
                            cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), 30) == "up\n"
        sink = EventSink(await site.session(), "R1")
        for i in range(200):
            sink.emit("task_end", robot="R1", n=i)
        assert await sink.flush(10.0)  # acknowledged means written
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        proc.wait(10)
    records, problems = read_log(path)
    assert not problems
    assert [r["n"] for r in records if r["kind"] == "task_end"] == list(range(200))
    assert records[0]["kind"] == "log_started" and records[-1]["kind"] != "log_closed"


async def test_a_batch_is_re_published_as_one_message_and_followers_take_every_record(site, tmp_path):
    follower_t = await site.session()
    messages: list[bytes] = []
    follower_t.subscribe(follower_t.key("log", "**"), lambda _k, b: messages.append(b))
    follower_log_t = await site.session()
    follower = EventLog(follower_log_t, None, follow=True)
    follower.start()
    log = EventLog(await site.session(), None)
    log.start()
    follower_t.declare_token(follower_t.key("alive", "probe"))
    for t in (follower_t, follower_log_t):  # the subscribers reach the router
        await waits_routed(t, t.key("alive", "probe"))
    sink = EventSink(await site.session(), "R1")
    for i in range(40):
        sink.emit("robot_joined", robot="R1", reason=f"r{i}")
    sink.emit("job_done", job="J1")
    assert await sink.flush(5.0)
    assert await follower.wait_finished({"J1"}, timeout=5.0)
    assert [r["reason"] for r in follower.records if r["kind"] == "robot_joined"] == [f"r{i}" for i in range(40)]
    assert len(messages) < 10  # 41 records, a handful of puts
    assert sum(len(records_of(m)) for m in messages) == 41
