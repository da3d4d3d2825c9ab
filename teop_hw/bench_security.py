"""What signing costs: the guard's time per hop, and the pipeline with every hop over the network.

``python -m teop_hw.bench_security [--hops N] [--robots 1,4] [--jobs 4] [--tasks 4]
[--task-seconds S] [--json FILE]``

1. Per hop, in-process: the sender seals an agent hand-over (~1 KB), the receiver opens it
   (signature, replay window, authorisation, the grant), then the receiver seals its ``ack``
   and the sender opens it; p50/p99 in microseconds, Ed25519 and HMAC.
2. The pipeline bench with J_Dist and the event log on the router's session and every host on
   a client session of its own (so every hand-over crosses Zenoh and is sealed and opened),
   unsigned, then signed: makespan, speedup over one robot against the ideal, and the median
   and p99 of the hand-over overhead (task_end that enables a task_start to that start).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Sequence, TextIO

from .bench import handover_overheads, ideal_makespan_slots, pipeline_site
from .distributor import JobDistributor
from .events import EventLog
from .packing import pack_job
from .runner import free_port, start_hosts, stop_hosts
from .security import SiteSecurity
from .transport import Transport


def _pct(values: Sequence[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))] if s else 0.0


def guard_per_hop(hops: int = 5000, mode: str = "sign") -> dict[str, Any]:
    """Microseconds the guards add to one hand-over R1 -> R2 (query and ack), p50/p99."""
    site = pipeline_site(2, 1, 4, 1.0)
    sec = SiteSecurity.ephemeral(site, mode=mode)
    jd, r1, r2 = sec.guard("jdist"), sec.guard("R1"), sec.guard("R2")
    agent = pack_job(site.jobs[0], site.tasks, site.prefix)[0]
    p = site.prefix
    granted = json.loads(r1.open(f"{p}/node/R1/inbox", jd.seal(f"{p}/node/R1/inbox", agent.to_bytes())))
    key = f"{p}/node/R2/inbox"
    times: list[float] = []
    size = 0
    for i in range(hops):
        granted["hop_seq"] = i + 2
        payload = json.dumps(granted, separators=(",", ":")).encode()
        t0 = time.perf_counter()
        sealed = r1.seal(key, payload)
        r2.open(key, sealed)
        r1.open(key, r2.seal(key, b"ack"))
        times.append(time.perf_counter() - t0)
        size = len(sealed) - len(payload)
    dispatch: list[float] = []
    for _ in range(min(hops, 1000)):
        t0 = time.perf_counter()
        jd.seal(f"{p}/node/R1/inbox", agent.to_bytes())
        dispatch.append(time.perf_counter() - t0)
    return {"mode": mode, "hops": hops, "payload_bytes": len(agent.to_bytes()), "envelope_bytes": size,
            "per_hop_us": {"p50": round(_pct(times, 0.5) * 1e6, 1), "p99": round(_pct(times, 0.99) * 1e6, 1)},
            "dispatch_grant_us": {"p50": round(_pct(dispatch, 0.5) * 1e6, 1),
                                  "p99": round(_pct(dispatch, 0.99) * 1e6, 1)}}


async def _pipeline_over_network(robots: int, jobs: int, tasks: int, task_seconds: float,
                                 signed: bool, mode: str = "sign") -> dict[str, Any]:
    site = pipeline_site(robots, jobs, tasks, task_seconds)
    sec = SiteSecurity.ephemeral(site, mode=mode) if signed else None
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = await Transport.open(site.prefix, mode="router", listen=[ep])
    log = EventLog(router.share() if sec is None else sec.share(router, "log"), None)
    log.start()
    dist = JobDistributor(site, router.share() if sec is None else sec.share(router, "jdist"))
    await dist.start()
    hosts: list[Any] = []
    sessions: list[Transport] = []
    try:
        for nid in site.nodes:  # a session per host: every hop crosses Zenoh
            t = await Transport.open(site.prefix, connect=[ep])
            sessions.append(t)
            hosts += await start_hosts(site, [nid], [ep], time_scale=1.0, transport=t, security=sec)
        while not {n.id for n in site.robot_nodes} <= dist.book.robots:
            await asyncio.sleep(0.05)
        t0 = time.monotonic()
        ids = set(dist.submit(site.jobs))
        ok = await log.wait_finished(ids, timeout=60 + 4 * jobs * tasks * task_seconds)
        makespan = time.monotonic() - t0
        await log.settle(quiet_s=0.2)
        records = list(log.records)
    finally:
        await stop_hosts(hosts)
        for t in sessions:
            await t.close()
        await dist.stop()
        log.close()
        await router.close()
    over = handover_overheads(records)
    starts = [r["ts"] for r in records if r["kind"] == "task_start"]
    ends = [r["ts"] for r in records if r["kind"] == "task_end"]
    span = max(ends) - min(starts) if starts and ends else makespan
    return {"robots": robots, "signed": mode if signed else "", "finished": ok, "makespan_s": round(span, 4),
            "rejected": sum(1 for r in records if r["kind"] == "message_rejected"),
            "handover_ms": {"median": round(statistics.median(over) * 1e3, 3) if over else None,
                            "p99": round(_pct(over, 0.99) * 1e3, 3), "n": len(over)}}


async def pipeline(robot_counts: Sequence[int], jobs: int, tasks: int, task_seconds: float,
                   modes: Sequence[str] = ("off", "sign")) -> list[dict[str, Any]]:
    rows = []
    for mode in modes:
        base = None
        for k in sorted(set(robot_counts) | {1}):
            row = await _pipeline_over_network(k, jobs, tasks, task_seconds, mode != "off", mode)
            base = base or row["makespan_s"]
            ideal = ideal_makespan_slots(1, jobs, tasks) / ideal_makespan_slots(k, jobs, tasks)
            row["speedup"] = round(base / row["makespan_s"], 4)
            row["ratio_to_ideal"] = round(row["speedup"] / ideal, 4)
            rows.append(row)
    return rows


def main(argv: Sequence[str] | None = None, out: TextIO = sys.stdout) -> int:
    ap = argparse.ArgumentParser(prog="python -m teop_hw.bench_security", description=__doc__.split("\n")[0])
    ap.add_argument("--hops", type=int, default=5000)
    ap.add_argument("--robots", default="1,4")
    ap.add_argument("--jobs", type=int, default=4)
    ap.add_argument("--tasks", type=int, default=4)
    ap.add_argument("--task-seconds", type=float, default=0.3)
    ap.add_argument("--modes", default="off,sign,hmac", help="pipeline runs: off, sign, hmac")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    result: dict[str, Any] = {"per_hop": [guard_per_hop(args.hops, "sign"), guard_per_hop(args.hops, "hmac")]}
    for r in result["per_hop"]:
        print(f"guard per hop ({r['mode']}): p50 {r['per_hop_us']['p50']} us, p99 {r['per_hop_us']['p99']} us "
              f"(payload {r['payload_bytes']} B + envelope {r['envelope_bytes']} B); J_Dist's dispatch with its "
              f"grant p50 {r['dispatch_grant_us']['p50']} us", file=out)
    counts = [int(x) for x in args.robots.split(",") if x]
    modes = [m for m in args.modes.split(",") if m]
    result["pipeline"] = asyncio.run(pipeline(counts, args.jobs, args.tasks, args.task_seconds, modes))
    for r in result["pipeline"]:
        print(f"pipeline {r['signed'] or 'unsigned':<8} {r['robots']} robots: makespan "
              f"{r['makespan_s']} s, speedup {r['speedup']} ({100 * r['ratio_to_ideal']:.1f}% of ideal), hand-over "
              f"median {r['handover_ms']['median']} ms p99 {r['handover_ms']['p99']} ms, "
              f"{r['rejected']} rejected", file=out)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
