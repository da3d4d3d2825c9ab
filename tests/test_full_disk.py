"""A full disk under the event log and the distributor's state, at the file-write boundary.

The event log's bytes reach its file through one call (``teop_hw.events._write_fd``, a
thin ``os.write``); a disk with N bytes left is that call writing what fits and then
raising ENOSPC, as the kernel does (a short write is what tears a line), so those tests
run anywhere. The distributor's state is tested on a real 2 MB tmpfs filled to the last
byte (root only: skipped where mounts are refused). tests/faults/test_disk.py does the
same under real ``teop jdist`` and ``teop host`` processes.
"""

from __future__ import annotations

import asyncio
import errno
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterator

import pytest

import teop_hw.events as events_mod
from teop_hw.checker import check_file
from teop_hw.config import load_site
from teop_hw.distributor import JobDistributor
from teop_hw.errors import AgentRejected, StorageError
from teop_hw.events import DiskAlarm, EventLog, EventSink, read_log_lines
from teop_hw.model import Job
from teop_hw.runner import SiteRun
from teop_hw.state_store import StateStore

from .conftest import ROOT
from .test_events import Site
from .waits import until

PREFIX = "teop/ev-test"


class Disk:
    """The room left on a disk: writes take what fits, then ENOSPC (``room = None``: plenty)."""

    def __init__(self) -> None:
        self.room: int | None = None
        self.refused = 0
        self.short = 0

    def write(self, fd: int, data: memoryview) -> int:
        if self.room is None:
            return os.write(fd, data)
        if self.room <= 0:
            self.refused += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = os.write(fd, data[:self.room])
        self.short += n < len(data)
        self.room -= n
        return n


@pytest.fixture
def disk(monkeypatch: pytest.MonkeyPatch) -> Disk:
    d = Disk()
    monkeypatch.setattr(events_mod, "_write_fd", d.write)
    return d


@pytest.fixture
async def site():
    s = Site()
    await s.start_router()
    try:
        yield s
    finally:
        await s.close()


def _whole(path: Path) -> list[dict[str, Any]]:
    """Every line of the file is a whole record (no torn line, also not the last)."""
    data = path.read_bytes()
    assert not data or data.endswith(b"\n"), f"torn last line: {data[-80:]!r}"
    return [json.loads(line) for line in data.splitlines()]


async def test_a_full_disk_tears_no_line_and_loses_no_host_record(site, tmp_path, disk):
    path = tmp_path / "ev.jsonl"
    said: list[str] = []
    log = EventLog(await site.session(), path, alarm=DiskAlarm(say=said.append))
    log.start()
    sinks = [EventSink(await site.session(), f"R{i}", batch_max=50) for i in range(1, 4)]
    for s in sinks:
        s.emit("robot_joined", robot=s.source, reason="test")
    assert all([await s.flush(5.0) for s in sinks])
    disk.room = 700  # a few records fit; the batch that does not is cut back, not torn
    for n in range(100):
        for s in sinks:
            s.emit("agent_hop", agent=f"{s.source}-a{n}", src=s.source, dst="X1")
    await until(lambda: disk.refused >= 6, 10)
    before = _whole(path)  # mid-way: only whole records, and nothing refused is in it
    assert disk.short >= 1, "no write was cut short: the test did not hit the torn-line case"
    assert sum(s.pending for s in sinks) > 0
    assert len(said) == 1 and "no space left on" in said[0] and str(path) in said[0]
    disk.room = None  # room again
    assert all([await s.flush(10.0) for s in sinks])
    log.close()
    recs = _whole(path)
    assert len(recs) > len(before)
    hops = [r["agent"] for r in recs if r["kind"] == "agent_hop"]
    assert sorted(hops) == sorted(f"R{i}-a{n}" for i in range(1, 4) for n in range(100)), \
        "every host record once"
    assert len(said) == 2 and "takes writes again" in said[1]
    assert log.refused >= 1 and not [r for r in recs if r["kind"] == "records_dropped"]


async def test_the_logs_own_records_wait_for_room(site, tmp_path, disk):
    path = tmp_path / "ev.jsonl"
    log = EventLog(await site.session(), path, alarm=DiskAlarm(say=lambda _t: None))
    disk.room = 0
    log.start()  # log_started does not fit: it waits
    log.note("script_error", reason="first")
    assert path.read_bytes() == b""
    disk.room = None
    log.note("script_error", reason="second")
    log.close()
    kinds = [r["kind"] for r in _whole(path)]
    assert kinds == ["log_started", "script_error", "script_error", "log_closed"]


def mount_tmpfs(where: Path, size: str) -> str | None:
    """Mount a tmpfs of ``size`` at ``where``; the reason when this machine refuses (not root)."""
    where.mkdir(parents=True, exist_ok=True)
    try:
        out = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    return None if out.returncode == 0 else (out.stderr.strip() or f"mount exited {out.returncode}")


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 2 MB file system (tmpfs), unmounted at the end; skipped where mounts are refused."""
    where = tmp_path / "disk"
    why = mount_tmpfs(where, "2m")
    if why:
        pytest.skip(f"cannot mount a small tmpfs here: {why}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=10)


def fill(path: Path) -> int:
    """Write ``path`` until its disk refuses (ENOSPC), to the last byte; the bytes written."""
    n = 0
    with path.open("wb", buffering=0) as fh:
        for size in (65536, 4096, 512, 1):
            while True:
                try:
                    n += fh.write(b"\0" * size) or 0
                except OSError as exc:
                    assert exc.errno == errno.ENOSPC, exc
                    break
    return n


def _fill_under(store: StateStore, disk: Path) -> None:
    """The disk full, and SQLite's write-ahead log emptied first, so no save fits anywhere."""
    store.checkpoint()
    fill(disk / "filler")


SITE = ROOT / "configs" / "fault-chain2.toml"


def _jobs(prefix: str, n: int) -> list[Job]:
    return [Job(f"{prefix}{i}", (("T1", "T2"),)) for i in range(1, n + 1)]


async def test_a_submission_that_cannot_be_saved_is_refused_and_never_runs(tmp_path, small_disk):
    site = load_site(SITE)
    async with SiteRun(site, events_path=tmp_path / "ev.jsonl") as run:
        jd = run.distributor
        assert jd is not None and run.log is not None
        said: list[str] = []
        jd.alarm.say = said.append
        store = jd.store = StateStore(small_disk / "jdist.state")
        jd.submit(_jobs("a", 2))
        assert await run.log.wait_finished({"a1", "a2"}, timeout=20)
        _fill_under(store, small_disk)
        orders = jd.book.next_order
        with pytest.raises(StorageError) as err:
            jd.submit(_jobs("b", 30))
        msg = str(err.value)
        assert msg == f"no space left on {small_disk} ({small_disk / 'jdist.state'})", msg
        assert not [j for j in jd.book.known_ids() if j.startswith("b")] and jd.book.next_order == orders
        assert not jd.book.waiting() and not jd.book.agents_out()
        assert len(said) == 1 and "nothing new is accepted" in said[0]
        with pytest.raises(StorageError):  # still full: the next one is refused before it is applied
            jd.submit(_jobs("c", 1))
        with pytest.raises(AgentRejected) as refused:  # an operator's order likewise
            await jd.order({"op": "pause"})
        assert str(refused.value).endswith(f"({small_disk / 'jdist.state'}): order not applied")
        assert not jd.book.paused
        assert jd.status()["jobs"] == {"a1": "done", "a2": "done"}  # asking how it is still works
        (small_disk / "filler").unlink()
        await until(lambda: jd.unsaved is None, 5)  # J_Dist retries by itself
        assert len(said) == 2 and "takes writes again" in said[1]
        assert jd.submit(_jobs("d", 2)) == ["d1", "d2"]
        assert await run.log.wait_finished({"d1", "d2"}, timeout=20)
        await run.log.settle()
        again = JobDistributor(site, jd.transport)  # what a restart would find
        assert StateStore(small_disk / "jdist.state").load(again)
        assert not [j for j in again.book.known_ids() if j[0] in "bc"] and {"a1", "a2", "d1", "d2"} <= set(again.book.known_ids())
        jd.store = None
        store.close()
    recs, problems = read_log_lines(tmp_path / "ev.jsonl")
    assert not problems
    submitted = {r["job"] for r in recs if r["kind"] == "job_submitted"}
    assert submitted == {"a1", "a2", "d1", "d2"}, submitted
    assert [r["kind"] for r in recs if r["kind"].startswith("disk_")] == ["disk_full", "disk_ok"]
    assert check_file(tmp_path / "ev.jsonl").ok


async def test_nothing_of_a_decision_leaves_before_it_is_saved(tmp_path, small_disk):
    site = load_site(SITE)
    async with SiteRun(site, events_path=tmp_path / "ev.jsonl") as run:
        jd = run.distributor
        assert jd is not None and run.log is not None
        jd.alarm.say = lambda _t: None
        store = jd.store = StateStore(small_disk / "jdist.state")
        jd.book.pause(True)
        jd.submit(_jobs("a", 6))  # saved: accepted, waiting
        await run.log.settle()
        _fill_under(store, small_disk)
        jd.book.pause(False)  # the release decision, saved on the next loop turn: that fails
        await until(lambda: jd.unsaved is not None, 5.0, "the failed save")
        released_in_memory = set(jd.book.agents_out())
        assert released_in_memory, "nothing was released: the test proves nothing"
        await asyncio.sleep(1.5)  # the behaviour under test: for 1.5 s nothing leaves J_Dist
        gone = [r for r in run.log.records if r["kind"] in ("agent_released", "agent_hop", "task_start")]
        assert not gone, f"left J_Dist before its release was saved: {gone[:3]}"
        t_room = time.time()
        (small_disk / "filler").unlink()
        jobs = {f"a{i}" for i in range(1, 7)}
        assert await run.log.wait_finished(jobs, timeout=30)
        await run.log.settle()
        jd.store = None
        store.close()
    report = check_file(tmp_path / "ev.jsonl")
    assert report.ok, report.violations
    recs, _ = read_log_lines(tmp_path / "ev.jsonl")
    full = next(r for r in recs if r["kind"] == "disk_full")
    first_release = min(r["ts"] for r in recs if r["kind"] == "agent_released")
    # The releases are logged when they took effect (once saved), the disk_full when it was hit.
    assert full["at"] < t_room - 1.0 < first_release


def test_doctor_says_how_much_room_the_event_log_and_the_state_have(tmp_path, small_disk):
    from teop_hw.doctor import free_space

    (roomy,) = free_space({"--events": tmp_path / "logs" / "ev.jsonl"})  # a folder still to be made
    assert roomy.status in ("ok", "warn") and str(tmp_path / "logs" / "ev.jsonl") in roomy.what
    (small,) = free_space({"--state": small_disk / "jdist.state"})
    assert small.status == "warn" and f"on {small_disk}" in small.what and "low" in small.what, small
    fill(small_disk / "filler")
    (full,) = free_space({"--events": small_disk / "ev.jsonl"})
    assert full.status == "FAIL" and "0 B free of 2.0 MB" in full.what and full.fix, full
    (folder,) = free_space({"--events": tmp_path})
    assert folder.status == "FAIL" and "is a directory" in folder.what
    out = subprocess.run([sys.executable, "-m", "teop_hw", "doctor", "--events", str(small_disk / "ev.jsonl"),
                          "--state", str(small_disk / "jdist.state")], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    assert out.stdout.count(f"on {small_disk}: the site will stall") == 2, out.stdout
