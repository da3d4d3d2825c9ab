"""``teop bench hop``: what one agent hand-over costs, next to Zenoh's own round trip, in one run.

Four figures, each the round trip the sender waits for:

* ``zenoh_raw_2proc``: a plain Zenoh query from a router session in this process to a
  queryable in a child process that replies from its callback (no asyncio, no teop code);
* ``ask_2proc``: the same queryable asked through :meth:`Transport.ask` (the loop bridge);
* ``ask_served_2proc``: a queryable served through :meth:`Transport.serve` on the child's
  loop (both bridges, as between two hosts, but no agent);
* ``hop_2proc``: a real hand-over (:func:`teop_hw.migration.hand_over`) of an agent to a
  host in a worker process, acknowledged once the host owns it (decode once, checks, hop
  filter);
* ``ask_1proc`` / ``hop_1proc``: the same with every node in this process (one shared
  session: local queries never leave the process).

The agents handed over serve S1*: at the robot node they claim, the distributor (which never
released them) answers stale, and the host drops them, so no sample leaves load behind.
"""

from __future__ import annotations

import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence, TextIO

from . import cliargs
from .agent import AgentTask, MobileAgent
from .bench import write_json
from .config import load_site
from .migration import hand_over
from .model import FREE, RobotState, Step
from .protocol import node_inbox
from .runner import SiteRun, free_port
from .transport import Transport, open_session

SITE_TOML = """\
[site]
name = "bench-hop"

[distributor]
neighbours = ["X1"]

[[resources]]
id = "psi"

[[tasks]]
id = "T1"
resources = ["psi"]
duration_s = 0.1
program = [{op = "sort"}]

[[nodes]]
id = "X1"
kind = "relay"
neighbours = ["R1"]

[[nodes]]
id = "R1"
kind = "robot"
driver = "timed"
neighbours = ["X1"]
"""

ECHO_KEY = "bench/echo"


def _stats(samples: Sequence[float]) -> dict[str, float]:
    s = sorted(samples)
    return {"p50_ms": round(statistics.median(s) * 1e3, 4), "p90_ms": round(s[int(0.9 * (len(s) - 1))] * 1e3, 4),
            "min_ms": round(s[0] * 1e3, 4), "n": len(s)}


def _ghost(site_prefix: str, i: int, visits: int) -> MobileAgent:
    agent = MobileAgent(id=f"hop:{i}", site=site_prefix, job=f"hop{i}", seq=0,
                        tasks=[AgentTask("T1", ("psi",), (Step("sort"),), 0.1)],
                        serves=FREE, sets=RobotState(f"hop{i}", 0, "T1"), hop_seq=1, hops=1)
    for n in range(visits):  # a payload like an agent that has walked a while
        agent.hops = n
        agent.remember(f"N{n}")
    return agent


async def _hops(run: SiteRun, samples: int, visits: int) -> list[float]:
    assert run.distributor is not None
    t = run.distributor.transport
    key = t.key(node_inbox("X1"))
    out = []
    for i in range(samples):
        payload = _ghost(run.site.prefix, i, visits).to_bytes()
        t0 = time.perf_counter()
        res = await hand_over(t, key, payload, timeout=2.0, give_up_s=5.0)
        out.append(time.perf_counter() - t0)
        if not res.ok:
            raise RuntimeError(f"hand-over {i} to X1: {res.delivery.value} {res.reason}")
        await asyncio.sleep(0.01)  # the host has dropped the copy before the next sample
    return out


async def _asks(transport: Any, key: str, samples: int, payload: bytes) -> list[float]:
    out = []
    for _ in range(samples):
        t0 = time.perf_counter()
        answer = await transport.ask(key, payload, timeout=2.0)
        out.append(time.perf_counter() - t0)
        if not answer.ok:
            raise RuntimeError(f"ask {key}: {answer.outcome.value} {answer.reason}")
    return out


def _raw_gets(session: Any, key: str, samples: int, payload: bytes) -> list[float]:
    """Blocking Zenoh queries, one after the other (run in a worker thread)."""
    out = []
    for _ in range(samples):
        t0 = time.perf_counter()
        replies = list(session.get(key, payload=payload, timeout=2.0))
        out.append(time.perf_counter() - t0)
        if not replies or replies[0].ok is None:
            raise RuntimeError(f"raw query {key}: no reply")
    return out


def _echo_child(endpoint: str, key: str, *, loop: bool) -> subprocess.Popen:
    """A process answering queries on ``key`` with their payload: from Zenoh's callback
    (raw), or through a :class:`Transport` on an asyncio loop, as a host answers."""
    raw = ("import sys, zenoh\n"
           "from teop_hw.transport import open_session\n"
           "s = open_session(mode='client', connect=[sys.argv[1]])\n"
           "def on_query(q):\n"
           "    q.reply(q.key_expr, q.payload.to_bytes() if q.payload is not None else b'')\n"
           "    q.drop()\n"
           "qb = s.declare_queryable(sys.argv[2], zenoh.handlers.Callback(on_query, indirect=False))\n"
           "print('ready', flush=True)\n"
           "sys.stdin.read()\n")
    served = ("import asyncio, sys\n"
              "from teop_hw.transport import Transport\n"
              "async def main():\n"
              "    t = await Transport.open('bench', connect=[sys.argv[1]])\n"
              "    async def echo(data, _key):\n"
              "        return data\n"
              "    t.serve(sys.argv[2], echo)\n"
              "    print('ready', flush=True)\n"
              "    await asyncio.to_thread(sys.stdin.read)\n"
              "    await t.close()\n"
              "asyncio.run(main())\n")
    return subprocess.Popen([sys.executable, "-c", served if loop else raw, endpoint, key], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)


async def _against_echo(endpoint: str, router: Any, raw_t: Transport, key: str, samples: int, payload: bytes, *,
                        loop: bool) -> tuple[list[float], list[float]]:
    """(raw Zenoh round trips, Transport.ask round trips) to an echo process (no raw ones
    to one that answers through its loop)."""
    child = _echo_child(endpoint, key, loop=loop)
    try:
        assert child.stdout is not None
        if (await asyncio.to_thread(child.stdout.readline)).strip() != "ready":
            raise RuntimeError("the echo process did not start")
        await asyncio.sleep(0.3)  # its queryable reaches the router
        await _asks(raw_t, key, 20, payload)  # warm-up
        raw = [] if loop else await asyncio.to_thread(_raw_gets, router, key, samples, payload)
        return raw, await _asks(raw_t, key, samples, payload)
    finally:
        if child.stdin is not None:
            child.stdin.close()
        await asyncio.to_thread(child.wait, 5)


async def bench_hop(*, samples: int = 300, visits: int = 16, out: TextIO = sys.stdout) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="teop-bench-hop-") as tmp:
        path = Path(tmp) / "hop.toml"
        path.write_text(SITE_TOML)
        site = load_site(path)
        payload = _ghost(site.prefix, 0, visits).to_bytes()
        rows: dict[str, Any] = {"bench": "hop", "samples": samples, "payload_bytes": len(payload),
                                "load_average": list(os.getloadavg())}

        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = await asyncio.to_thread(open_session, mode="router", listen=[endpoint])
        raw_t = Transport(site.prefix, router, asyncio.get_running_loop())
        key = raw_t.key(ECHO_KEY)
        try:
            raw, asked = await _against_echo(endpoint, router, raw_t, key, samples, payload, loop=False)
            rows["zenoh_raw_2proc"], rows["ask_2proc"] = _stats(raw), _stats(asked)
            _raw, asked = await _against_echo(endpoint, router, raw_t, key, samples, payload, loop=True)
            rows["ask_served_2proc"] = _stats(asked)
        finally:
            await raw_t.close()

        # The same topology for the hop: the router in this process, the host a client in another.
        async with SiteRun(site, events_path=None, processes=2) as run:
            await _hops(run, 10, visits)  # warm-up
            rows["hop_2proc"] = _stats(await _hops(run, samples, visits))

        async with SiteRun(site, events_path=None) as run:
            assert run.distributor is not None
            t = run.distributor.transport
            echo = t.share()

            async def reply(data: bytes, _key: str) -> bytes:
                return data

            echo.serve(echo.key(ECHO_KEY), reply)
            await _asks(t, t.key(ECHO_KEY), 20, payload)
            rows["ask_1proc"] = _stats(await _asks(t, t.key(ECHO_KEY), samples, payload))
            await _hops(run, 10, visits)
            rows["hop_1proc"] = _stats(await _hops(run, samples, visits))
            await echo.close()

    raw = rows["zenoh_raw_2proc"]["p50_ms"]
    rows["hop_2proc_over_raw"] = round(rows["hop_2proc"]["p50_ms"] / raw, 2) if raw else None
    for name in ("zenoh_raw_2proc", "ask_2proc", "ask_served_2proc", "hop_2proc", "ask_1proc", "hop_1proc"):
        r = rows[name]
        print(f"{name:16} p50 {r['p50_ms']:7.3f} ms  p90 {r['p90_ms']:7.3f} ms  min {r['min_ms']:7.3f} ms  "
              f"(n={r['n']})", file=out, flush=True)
    print(f"hop over raw Zenoh round trip (two processes, p50): {rows['hop_2proc_over_raw']}x; "
          f"agent payload {len(payload)} bytes; load average {rows['load_average'][0]:.2f}", file=out, flush=True)
    return rows


def add_parser(bsub: Any) -> None:
    """``teop bench hop`` (registered by cli.py)."""
    p = bsub.add_parser("hop", help="one hand-over next to Zenoh's raw round trip",
                        description="Round trips of a plain Zenoh query to another process, of "
                                    "Transport.ask, and of a real agent hand-over to a host in another "
                                    "process and in this one (p50/p90, milliseconds).")
    p.add_argument("--samples", type=cliargs.count, default=300)
    p.add_argument("--visits", type=cliargs.count, default=16, help="nodes the agents handed over remember")
    p.add_argument("--json", type=Path, metavar="FILE")


async def run_cli(args: Any, out: TextIO = sys.stdout) -> int:
    data = await bench_hop(samples=args.samples, visits=args.visits, out=out)
    if args.json:
        write_json(args.json, data)
    return 0


__all__ = ["add_parser", "bench_hop", "run_cli"]
