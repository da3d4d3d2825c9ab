"""Cost flat in history (issue 21 item 5): what J_Dist, its log and the hosts remember of the
jobs already finished is bounded, by time or by count, however many jobs have run."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import pytest

from teop_hw.bench_soak import growth, slope
from teop_hw.config import load_site
from teop_hw.errors import ConfigError
from teop_hw.events import EventLog, EventSink
from teop_hw.gen import write_ring
from teop_hw.migration import HopFilter
from teop_hw.model import Job
from teop_hw.runner import SiteRun, free_port
from teop_hw.transport import Transport, open_session


def test_the_hop_filter_forgets_a_hand_over_once_its_retry_window_passed() -> None:
    hops = HopFilter(window_s=0.2)
    for i in range(100):
        hops.take((f"a{i}", "inc", 0), 3)
    assert hops.taken(("a7", "inc", 0), 3) and hops.taken(("a7", "inc", 0), 2)  # a retry, an older copy
    assert not hops.taken(("a7", "inc", 0), 4)  # its next hop is new
    time.sleep(0.12)  # the behaviour under test: the filter's window is time (HopFilter reads the clock)
    assert hops.taken(("a9", "inc", 0), 3)  # a retry keeps its entry while retries come
    time.sleep(0.12)  # the behaviour under test: the window runs out
    hops.take(("b", "inc", 0), 1)
    assert len(hops) == 2  # a9 (retried 0.12 s ago) and b: the other 99 are forgotten
    assert hops.taken(("a9", "inc", 0), 3) and not hops.taken(("a1", "inc", 0), 3)


def test_a_paused_node_still_knows_the_hand_overs_it_took_just_before() -> None:
    hops = HopFilter(window_s=0.2)
    hops.GAP_S = 0.05  # a gap between calls counts at most this much (the default is 1 s)
    hops.take(("a", "inc", 0), 3)
    time.sleep(0.4)  # paused (SIGSTOP, a cut link) for twice the window
    assert hops.taken(("a", "inc", 0), 3)  # the retry queued meanwhile is known as a retry
    end = time.monotonic() + 0.5
    while time.monotonic() < end:  # traffic again: the window runs
        hops.take(("b", "inc", 0), 1)
        time.sleep(0.01)  # the behaviour under test: traffic spread over 0.5 s
    assert not hops.taken(("a", "inc", 0), 3) and len(hops) == 1


def test_the_hop_filter_is_bounded_by_count_too() -> None:
    hops = HopFilter(size=50, window_s=3600.0)
    for i in range(500):
        hops.take((f"a{i}", "inc", 0), 1)
    assert len(hops) == 50 and hops.taken(("a499", "inc", 0), 1) and not hops.taken(("a0", "inc", 0), 1)


async def test_a_daemons_log_keeps_no_record_in_memory_but_writes_and_counts_every_one(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = await asyncio.to_thread(open_session, mode="router", listen=[endpoint])
    sessions = [await Transport.open("teop/mem-test", connect=[endpoint]) for _ in range(2)]
    try:
        path = tmp_path / "ev.jsonl"
        log = EventLog(sessions[0], path, keep=False)
        log.start()
        sink = EventSink(sessions[1], "R1")
        for i in range(300):
            sink.emit("task_end", robot="R1", job=f"J{i}", task="T1", ok=True)
            sink.emit("job_done", job=f"J{i}")
        assert await sink.flush(10.0)
        log.close()
        assert log.records == [] and log.finished == {}  # nothing of the finished jobs stays
        assert log.counts["job_done"] == 300 and log.counts["task_end"] == 300
        lines = [json.loads(line) for line in path.read_text().splitlines()]
        assert sum(1 for r in lines if r["kind"] == "job_done") == 300  # the file has them all
    finally:
        await asyncio.gather(*(t.close() for t in sessions), return_exceptions=True)
        await asyncio.to_thread(router.close)


async def test_jdist_remembers_the_finished_jobs_only_up_to_its_limit(tmp_path: Path) -> None:
    site = load_site(write_ring(tmp_path / "ring.toml", 10, jobs=1, tasks=2, duration_s=0.001))
    async with SiteRun(site, events_path=tmp_path / "ev.jsonl") as run:
        assert run.log is not None and run.distributor is not None
        dist = run.distributor
        dist.book.ended.limit = 20  # the default is 10,000: the same bound, reached sooner
        ids: list[str] = []
        for b in range(4):
            ids += dist.submit([Job(f"m{b}-{i}", site.jobs[0].sequences) for i in range(20)])
            assert await run.log.wait_finished(set(ids), timeout=120.0)
        status = dist.status()
        memory = status["memory"]
        assert memory["jobs"] == 0 and memory["waiting_agents"] == 0  # nothing of a finished job in the book
        assert memory["ended_ids"] == 20 == len(status["jobs"])  # the newest 20 of 80
        assert set(status["jobs"]) == set(ids[-20:]) and set(status["jobs"].values()) == {"done"}
        assert memory["fences"] == memory["cancels"] == memory["recalls"] == 0
        assert status["plans"] == {} and status["active_sequences"] == []
        with pytest.raises(ConfigError, match="m3-19"):  # a recent id is still refused
            dist.submit([Job("m3-19", site.jobs[0].sequences)])
        dist.book.orders.limit = 5  # the default is 10,000: the same bound
        for i in range(8):
            dist.book.fence(f"gone{i}:0", 1)
        assert dist.status()["memory"]["fences"] == 5
        assert [a for a, _i, _e in dist.book.control_state().fenced] == [f"gone{i}:0" for i in range(3, 8)]


def test_growth_is_the_least_squares_slope_after_the_warm_up() -> None:
    assert slope([(0, 0), (1, 2), (2, 4)]) == pytest.approx(2.0) and slope([(1, 1)]) is None
    samples = [{"finished": n, "rss_kb": {"jdist": 1000 + (5000 if n < 100 else n * 0.5), "hosts": 800}}
               for n in range(0, 1000, 50)]
    g = growth(samples, ["jdist", "hosts"], warmup=100)
    assert g["jdist"]["kb_per_job"] == pytest.approx(0.5) and g["hosts"]["kb_per_job"] == pytest.approx(0.0)


def test_teop_bench_soak_samples_every_process_and_prints_kb_per_finished_job(tmp_path: Path, capsys) -> None:
    from teop_hw.cli import main

    out = tmp_path / "soak.json"
    assert main(["bench", "soak", "--jobs", "150", "--nodes", "10", "--tasks", "2", "--warmup", "50",
                 "--batch", "25", "--samples", "6", "--host-processes", "2", "--dir", str(tmp_path / "run"),
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "memory growth per finished job after the first 50" in text and "clean" in text
    data = json.loads(out.read_text())
    assert data["jobs_done"] == 150 and data["jobs_failed"] == 0 and data["check"] == "ok"
    assert set(data["growth"]) == {"jdist", "hosts1", "hosts2"}  # J_Dist and both host processes
    assert all(s["rss_kb"]["jdist"] > 10_000 for s in data["samples"])  # a live process's RSS, in KiB
    assert all(g["kb_per_job"] is not None for g in data["growth"].values())
    assert (tmp_path / "run" / "events.jsonl").is_file()


def test_the_console_keeps_the_newest_ended_jobs_and_counts_the_rest() -> None:
    from teop_hw.site_api import SHOWN_ENDED, SiteState

    state = SiteState("soak")
    n = 3 * SHOWN_ENDED
    for i in range(n):
        job, ts = f"J{i}", float(i)
        state.apply({"kind": "job_submitted", "ts": ts, "job": job, "tasks": ["T1"], "sequences": [["T1"]]})
        state.apply({"kind": "task_start", "ts": ts, "robot": "R1", "job": job, "task": "T1", "agent": f"{job}:0"})
        state.apply({"kind": "task_end", "ts": ts + 0.5, "robot": "R1", "job": job, "task": "T1", "ok": True})
        state.apply({"kind": "job_failed" if i % 10 == 0 else "job_done", "ts": ts + 0.6, "job": job,
                     "reason": "cancelled by the operator"})
    state.apply({"kind": "job_submitted", "ts": n + 1.0, "job": "live", "tasks": ["T1"], "sequences": [["T1"]]})
    assert SHOWN_ENDED < len(state.jobs) <= SHOWN_ENDED + SHOWN_ENDED // 4 + 1 and "live" in state.jobs
    assert len(state.bars) <= SHOWN_ENDED + SHOWN_ENDED // 4 and f"J{n - 1}" in state.jobs
    assert state.job_counts() == (n - n // 10, n // 10, n + 1)  # every job still counted
