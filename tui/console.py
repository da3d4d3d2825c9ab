"""Running the console: on a site started here, attached to a remote one, or on a log."""

from __future__ import annotations

import asyncio
import resource
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from teop_hw.checker import check_records
from teop_hw.model import Site
from teop_hw.runner import RunResult
from teop_hw.site_api import open_embedded, open_remote, open_replay

from .app import TeopApp
from .web import WebOptions, console_command, serve, web_options

__all__ = ["run_attached", "run_embedded", "run_replay", "web_options", "world_summary"]

QUIT_REASON = "the operator closed the console before it finished"
SETTLE_S = 15.0  # at most this long for tasks still running at quit to end


def world_summary(world: Any) -> dict[str, Any] | None:
    """The ``world`` part of a run's summary (as ``teop run`` prints it)."""
    if world is None:
        return None
    return {"sim_time_s": round(world.sim_time_s, 2), "items_packed": world.items_in_packaging(),
            "breaches": list(world.breaches),
            "robots": {n: {"pose": [round(v, 1) for v in r.pose], "battery_mv": round(r.battery_mv),
                           "zones": world.zone_of(n)} for n, r in world.robots.items()}}


def _cpu_s() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


async def run_embedded(site: Site, *, events_path: Path | None, time_scale: float,
                       port: int | None = None, web: WebOptions | None = None) -> Any:
    """Start the site here, run the console until the operator quits (with ``web``: serve it to
    browsers until Ctrl-C); returns the run's :class:`~teop_hw.runner.RunResult` (jobs still
    open at quit fail with a reason)."""
    wall0, cpu0 = time.monotonic(), _cpu_s()
    async with open_embedded(site, events_path=events_path, time_scale=time_scale, port=port) as (control, run):
        if web is None:
            await TeopApp(control).run_async()
        else:  # each browser tab is a console attached to this run's router
            await serve(console_command(site, connect=control.endpoints,
                                        time_scale=time_scale / (site.time_scale or 1.0)), site.name, web)
        unfinished = set(run.distributor.book.unfinished())
        for jid in unfinished:
            run.distributor.fail_job(jid, QUIT_REASON)
        await run.log.wait_finished(unfinished, timeout=5.0)  # their job_failed records reach the log
        running = [r.id for r in control.events.state.robots.values() if r.task]
        if running:  # a task under way ends on its robot; wait for it so the log stays whole
            print(f"closing: waiting for the tasks running on {', '.join(running)} to end", file=sys.stderr)
            deadline = time.monotonic() + SETTLE_S
            while any(r.task for r in control.events.state.robots.values()) and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
        await run.log.settle()
        records = list(run.log.records)
        finished = dict(run.log.finished)
        world = world_summary(run.world)
    jobs = sorted({str(r["job"]) for r in records if r.get("kind") == "job_submitted"})
    done = sorted(j for j, r in finished.items() if r["kind"] == "job_done")
    failed = {j: str(r.get("reason", "")) for j, r in finished.items() if r["kind"] == "job_failed"}
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return RunResult(site.name, events_path, jobs, done, failed, time.monotonic() - wall0, _cpu_s() - cpu0,
                     peak, [], records, check_records(records), world, [])


async def run_attached(site: Site, connect: Sequence[str], *, time_scale: float,
                       web: WebOptions | None = None) -> None:
    if web is not None:
        await serve(console_command(site, connect=connect, time_scale=time_scale / (site.time_scale or 1.0)),
                    site.name, web)
        return
    async with open_remote(site, connect, time_scale=time_scale) as control:
        await TeopApp(control).run_async()


async def run_replay(site: Site, log: Path, *, time_scale: float, web: WebOptions | None = None) -> None:
    if web is not None:
        await serve(console_command(site, replay=log, time_scale=time_scale / (site.time_scale or 1.0)),
                    site.name, web)
        return
    await TeopApp(open_replay(site, log, time_scale=time_scale)).run_async()
