"""Scale: one Zenoh session per process, generated rings, the walks and ``teop bench scale``."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from teop_hw.bench_scale import bench_scale, markdown
from teop_hw.config import load_site
from teop_hw.errors import ConfigError
from teop_hw.gen import write_ring
from teop_hw.model import NodeKind
from teop_hw.runner import SiteRun
from teop_hw.transport import Transport
from teop_hw.walk import hop_table, next_hop

from . import waits
from .conftest import CONFIGS


def _os_threads() -> int:
    return len(os.listdir("/proc/self/task"))


def test_the_generated_100_node_ring_is_the_emulation_site(tmp_path: Path) -> None:
    made = load_site(write_ring(tmp_path / "r.toml", 100))
    paper = load_site(CONFIGS / "emulation-100.toml")
    assert made.nodes == paper.nodes and made.tasks == paper.tasks and made.jobs == paper.jobs
    assert made.distributor_neighbours == paper.distributor_neighbours
    other = load_site(write_ring(tmp_path / "s.toml", 100, seed=3, policy="guided"))
    assert other.migration.policy == "guided"
    kinds = [n.kind for n in other.nodes.values()]
    assert kinds.count(NodeKind.ROBOT) == 10 and kinds.count(NodeKind.RESOURCE) == 10
    assert {n.id for n in other.robot_nodes} != {n.id for n in paper.robot_nodes}
    with pytest.raises(ConfigError, match="multiple of 10"):
        write_ring(tmp_path / "bad.toml", 25)


def test_the_hop_table_matches_breadth_first_search_and_guides_the_walk(tmp_path: Path) -> None:
    site = load_site(write_ring(tmp_path / "r.toml", 200, seed=1))
    table = hop_table(site)
    assert hop_table(site) is table  # computed once per site
    robots = sorted(table.robots)
    assert robots == sorted(n.id for n in site.robot_nodes)
    for node in list(site.nodes)[::7]:
        dist, queue = {node: 0}, [node]  # the reference: a breadth-first search from this node
        for n in queue:
            for m in site.nodes[n].neighbours:
                if m not in dist:
                    dist[m] = dist[n] + 1
                    queue.append(m)
        for robot in robots[::3]:
            assert table.hops(node, robot) == dist[robot]

    class Agent:
        visits: dict[str, int] = {}

    target = {robots[5]}
    node = robots[0]
    steps = 0
    while node not in target:  # guided: every hop gets one closer
        nxt = next_hop(Agent(), site.nodes[node].neighbours, prefer=target, distance=table.to(target))
        assert nxt is not None and table.hops(nxt, robots[5]) == table.hops(node, robots[5]) - 1
        node, steps = nxt, steps + 1
    assert steps == table.hops(robots[0], robots[5])


@pytest.mark.parametrize("nodes", [20, 40])
async def test_a_site_in_one_process_runs_on_one_session_and_hops_never_leave_it(tmp_path: Path, nodes: int) -> None:
    site = load_site(write_ring(tmp_path / "r.toml", nodes, jobs=3, tasks=3, policy="guided"))
    before, threads = Transport.sessions_open(), _os_threads()
    async with SiteRun(site, events_path=None, time_scale=0.05) as run:
        assert run.log is not None and run.distributor is not None
        assert Transport.sessions_open() == before + 1  # the router's session carries everything
        # No thread per node, entity or query: the router's few and asyncio's executor.
        assert _os_threads() - threads <= 10 < nodes
        ids = set(run.distributor.submit(site.jobs))
        assert await run.log.wait_finished(ids, timeout=60)
        await run.log.settle()
        stats = run.host("N000").transport.stats()
        hops = [r for r in run.log.records if r["kind"] == "agent_hop"]
        assert all(run.log.finished[j]["kind"] == "job_done" for j in ids)
    assert stats["remote_asks"] == 0  # every hand-over was answered in the process
    assert stats["local_asks"] >= len(hops) > 0
    assert stats["subscribers"] <= 3  # one per key expression, not one per host
    assert Transport.sessions_open() == before


def test_bench_scale_rows_over_worker_processes(tmp_path: Path) -> None:
    data = bench_scale([30], ["guided", "conscientious"], processes=2, time_scale=0.05,
                       jobs=2, tasks=3, idle_s=0.5, keep=tmp_path)
    rows = {r["policy"]: r for r in data["rows"]}
    for row in rows.values():
        assert row["result"] == "ok", row
        assert row["nodes"] == 30 and row["tasks"] == 6 and row["jobs_done"] == 2
        assert len(row["rss_mb"]["workers"]) == 2 and row["rss_mb"]["sum"] > row["rss_mb"]["max"] > 0
        assert row["startup_s"] > 0 and row["idle_cpu_pct"] >= 0 and row["cpu_s"] > 0
        assert row["handover_ms"]["n"] > 0 and row["handover_ms"]["p50"] is not None
        assert len(row["threads"]) == 3 and max(row["threads"]) <= 12
        assert 0 <= row["hops_in_process_pct"] <= 100
    # The guided walk goes straight to the robot; the paper's walk searches.
    assert rows["guided"]["hops_per_task"] < rows["conscientious"]["hops_per_task"]
    assert (tmp_path / "ring-30-guided.jsonl").is_file()
    table = markdown(data)
    assert table.count("\n") == 3 and "| 30 | guided | 2 | ok |" in table


def test_a_site_over_two_routers_runs_its_jobs(tmp_path: Path) -> None:
    """`teop jdist --listen A`, `teop router --listen B --connect A`, one `teop host` on each
    router: agents cross from router to router, every job ends and the check is clean."""
    import json
    import signal
    import socket
    import subprocess
    import sys

    from teop_hw.checker import check_records
    from teop_hw.events import read_log

    def port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    site_path = write_ring(tmp_path / "ring.toml", 20, jobs=3, tasks=3, duration_s=0.05, policy="guided")
    site = load_site(site_path)
    a, b = f"tcp/127.0.0.1:{port()}", f"tcp/127.0.0.1:{port()}"
    events = tmp_path / "events.jsonl"
    teop = [sys.executable, "-m", "teop_hw"]
    ids = list(site.nodes)
    procs: list[subprocess.Popen] = []

    def start(*args: str, name: str) -> subprocess.Popen:
        err = open(tmp_path / f"{name}.stderr", "w")
        p = subprocess.Popen([*teop, *args], stdin=subprocess.DEVNULL, stdout=err, stderr=err)
        procs.append(p)
        return p

    def listening(endpoint: str, timeout: float = 30.0) -> None:
        def up() -> bool:
            assert all(pr.poll() is None for pr in procs), "a process exited early"
            return waits.listening(endpoint)

        waits.until_sync(up, timeout, f"a listener on {endpoint}", every=0.1)

    try:
        start("jdist", str(site_path), "--listen", a, "--events", str(events), "--submit-site-jobs", name="jdist")
        listening(a)
        start("router", str(site_path), "--listen", b, "--connect", a, name="router")
        listening(b)
        start("host", str(site_path), "--connect", a, *[x for n in ids[:10] for x in ("--node", n)], name="host-a")
        start("host", str(site_path), "--connect", b, *[x for n in ids[10:] for x in ("--node", n)], name="host-b")
        done: set[str] = set()

        def ended() -> bool:
            assert all(p.poll() is None for p in procs), "a process exited early"
            if events.is_file():
                for line in events.read_text().splitlines():
                    rec = json.loads(line) if line.strip() else {}
                    if rec.get("kind") in ("job_done", "job_failed"):
                        done.add(rec["job"])
            return len(done) >= 3

        waits.until_sync(ended, 90.0, "three jobs ended", every=0.2)
        assert len(done) == 3, f"jobs ended: {sorted(done)}"
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    records, bad = read_log(events)
    assert not bad and check_records(records).ok
    assert [r["job"] for r in records if r["kind"] == "job_done"] and not any(
        r["kind"] == "job_failed" for r in records)
    crossing = [r for r in records if r["kind"] == "agent_hop" and r.get("src") in ids and r.get("dst") in ids
                and (r["src"] in ids[:10]) != (r["dst"] in ids[:10])]
    assert crossing, "no agent crossed from one router's hosts to the other's"
    assert "linked to" in (tmp_path / "router.stderr").read_text()
