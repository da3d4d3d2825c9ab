"""The processes a lab runs on its PCs: ``teop jdist`` and the clients that talk to it
(``teop submit``, ``teop fleet``, ``teop cancel``). Each waits with a bound and says what
was applied, never just "sent"."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from . import event_catalogue as ev
from . import protocol as wire
from .config import read_toml
from .diagnose import hosted_nodes, stall_reason, unhosted
from .distributor import JobDistributor
from .doctor import free_space
from .errors import ConfigError, RunError, TeopError
from .events import EventLog, records_of
from .fleet import ClearCommand, clear_command, clearer, hold_text, operator_name, status_lines
from .keys import open_site_transport, refuse_open, site_security, zenoh_tls
from .model import Site, show_id
from .runner import news
from .security import SiteGuard, SitePlan
from .site_api import ControlError, SiteControl
from .state_store import ClockMarks, StateStore
from .transport import Transport, open_session, sessions_for

GRACE_S = 3.0  # after start, how long hosts get to come up before unhosted nodes are named
HOSTING_POLL_S = 0.25  # then how often the hosted set is looked at (a change is said once)
HOSTING_SETTLE_S = 1.0  # ... and how long it holds still before it is said
RECALL_WAIT_S = 30.0
CLOCKS_S = 2.0  # how often J_Dist writes the signers' clock offsets beside its --state file
STALL_S = 5.0  # submit --wait explains a site where none of its jobs moved this long
STUCK_S = 60.0  # ... and gives up when the reason stays this long
GONE_S = 15.0  # submit --wait gives up when the distributor has not answered this long  # on stop without --state: how long recalled agents get to come home


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _stop_on_signals(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)


async def run_jdist(site: Site, *, listen: Sequence[str], connect: Sequence[str], events: Path | None,
                    state: Path | None, submit_site_jobs: bool) -> int:
    """``teop jdist``: the distributor until SIGINT/SIGTERM, every job accounted for."""
    if not listen and not connect:
        raise ConfigError("<command line>", "--listen/--connect", "give at least one endpoint")
    for finding in free_space({flag: p for flag, p in (("--events", events), ("--state", state)) if p}):
        if finding.status != "ok":  # teop doctor says the same; a full disk stalls the site
            _say(f"jdist: {finding.status}: {finding.what}")
    store = StateStore(state) if state else None
    mode = "router" if listen else "client"
    transport = await open_site_transport(site, "jdist", mode=mode, listen=listen, connect=connect,
                                          max_sessions=sessions_for(len(site.nodes)) if listen else None)
    stop = asyncio.Event()
    _stop_on_signals(stop)
    dist = JobDistributor(site, transport)
    dist.alarm.say = lambda text: _say(f"jdist: {text}")
    # without a file it still takes the hosts' records for followers; a full disk is told once
    log = EventLog(transport, events, alarm=dist.alarm, keep=False)  # memory flat however long it runs
    clocks: asyncio.Future | None = None
    if state is not None and isinstance(transport.guard, SiteGuard):
        transport.guard.restore_offsets(ClockMarks(state).load())  # before anything is served
    try:
        if store is not None and store.load(dist):
            running = dist.book.unfinished()
            _say(f"jdist: restored {len(dist.book.jobs) + len(dist.book.ended)} jobs ({len(running)} running) from {state}")
        dist.store = store
        log.start()
        await dist.start()
        where = ", ".join(list(listen) + list(connect))
        _say(f"jdist for {site.name} ({site.prefix}) up on {where}; Ctrl-C to stop")
        asyncio.ensure_future(_report_hosting(site, dist, stop))
        if state is not None and isinstance(transport.guard, SiteGuard):
            clocks = asyncio.ensure_future(_keep_clocks(transport.guard, ClockMarks(state), stop))
        if submit_site_jobs and not any(dist.book.known_ids()):
            want = {n.id for n in site.robot_nodes}
            while not want <= dist.book.robots and not stop.is_set():
                await asyncio.sleep(0.1)
            dist.submit(site.jobs)
        await stop.wait()
        stop_now = asyncio.Event()  # a second signal: do not wait for agents
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop_now.set)
        running = dist.book.unfinished()
        if store is not None:
            dist.events.emit("distributor_stopped", running=running, kept=True,
                             reason=f"stopped; {len(running)} running jobs kept in {state}")
            if dist.persist():
                _say(f"jdist: stopped; {len(running)} running jobs kept in {state} for the next start")
            else:
                _say(f"jdist: stopped; {dist.unsaved}: {state} keeps the decisions saved before that")
        else:
            for job in running:
                dist.fail_job(job, "the distributor was stopped (run it with --state to keep jobs)")
            _say(f"jdist: stopping; {len(running)} running jobs failed"
                 + (f": {', '.join(running)}" if running else ""))
            # Their agents come home (a task under way ends first), so the log is complete.
            end = time.monotonic() + RECALL_WAIT_S
            while dist.book.agents_out() and time.monotonic() < end and not stop_now.is_set():
                await asyncio.sleep(0.05)
            if dist.book.agents_out():
                _say(f"jdist: {len(dist.book.agents_out())} agents did not come back in {RECALL_WAIT_S:g} s: "
                     f"{', '.join(sorted(dist.book.agents_out())[:10])}")
        await asyncio.sleep(0.2)  # let the last records reach the log
        if clocks is not None:
            await clocks
    finally:
        if clocks is not None:
            clocks.cancel()  # done already unless the run ended by an error
        await dist.stop()
        with contextlib.suppress(Exception):
            await log.settle(quiet_s=0.1, max_s=1.0)
        log.close()
        await transport.close()
        if store is not None:
            store.close()
    return 0


async def run_router(site: Site, *, listen: Sequence[str], connect: Sequence[str]) -> int:
    """``teop router``: one more Zenoh router for a site that outgrew one machine (a router
    per PC or subnet, linked to the others with ``--connect``). Hosts connect to their
    nearest router, so no single process carries every session; queries, publications and
    liveliness tokens cross router to router. TLS and access control as the site file says."""
    if not listen:
        raise ConfigError("<command line>", "--listen", "a router listens on at least one endpoint")
    spec = site_security(site)
    note = refuse_open(spec, [*listen, *connect], listening=True)
    if note:
        _say(note)
    extra: dict[str, str] = {}
    if spec.on and spec.tls:
        assert spec.keys is not None
        extra = zenoh_tls(spec.keys, acl=spec.acl, plan=SitePlan.of(site), pcs=spec.pcs, routers=spec.routers)
    session = await asyncio.to_thread(open_session, mode="router", listen=listen, connect=connect, extra=extra,
                                      max_sessions=sessions_for(len(site.nodes)))
    stop = asyncio.Event()
    _stop_on_signals(stop)
    linked = f", linked to {', '.join(connect)}" if connect else ""
    _say(f"router for {site.name} ({site.prefix}) up on {', '.join(listen)}{linked}; Ctrl-C to stop")
    try:
        await stop.wait()
    finally:
        with contextlib.suppress(Exception):
            await asyncio.to_thread(session.close)
    return 0


def hosting_line(site: Site, up: set[str]) -> str:
    """``3 of 7 nodes hosted; nobody hosts ...`` or ``all 7 nodes hosted``."""
    missing = unhosted(site, up)
    if not missing:
        return f"all {len(site.nodes)} nodes hosted"
    return f"{len(up)} of {len(site.nodes)} nodes hosted; {missing}"


async def _keep_clocks(guard: SiteGuard, marks: ClockMarks, stop: asyncio.Event) -> None:
    """The signers' clock offsets beside the state file every CLOCKS_S, and once at the stop."""
    while True:
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), CLOCKS_S)
        await asyncio.to_thread(marks.save, guard.clock_offsets())
        if stop.is_set():
            return


async def _report_hosting(site: Site, dist: Any, stop: asyncio.Event) -> None:
    """Say which nodes are hosted after a grace period, then again at every change (once the
    set has held still for a moment, so hosts coming up one by one make one line, not seven)."""
    last, since = dist.nodes.names() & set(site.nodes), time.monotonic()
    await asyncio.sleep(GRACE_S)
    said: set[str] | None = None
    while not stop.is_set():
        up = dist.nodes.names() & set(site.nodes)
        if up != last:
            last, since = up, time.monotonic()
        if up != said and time.monotonic() - since >= HOSTING_SETTLE_S:
            _say(f"jdist: {hosting_line(site, up)}")
            said = up
        await asyncio.sleep(HOSTING_POLL_S)


def _operator_error(site: Site, exc: ControlError) -> TeopError:
    """A client's failed query as the command line says it: the distributor's refusal, or why it was not heard."""
    return TeopError(f"{site.prefix}: {exc.said}") if exc.refused else RunError(exc.said)


async def _operator(site: Site, connect: Sequence[str]) -> tuple[Transport, SiteControl]:
    """An operator's session and its control, once the session sees the distributor (or gave up looking)."""
    transport = await open_site_transport(site, "operator", connect=connect)
    control = SiteControl.client(site, transport, endpoints=connect)
    await control.reach()
    return transport, control


async def submit(site: Site, jobs_path: Path, *, connect: Sequence[str], wait: bool,
                 timeout_s: float | None) -> int:
    """``teop submit``: send a jobs file; with ``wait``, follow the jobs to their end."""
    tables = read_toml(jobs_path).get("jobs", [])
    transport, control = await _operator(site, connect)
    try:
        seen: list[dict[str, Any]] = []
        if wait:
            transport.subscribe(transport.key(wire.LOG_ALL),  # records the site's log accepted
                                lambda _k, p: seen.extend(records_of(p)))
        try:
            accepted = await control.submit(tables, source=str(jobs_path), timeout_s=10.0)
        except ControlError as exc:
            raise _operator_error(site, exc) from None
        print(f"accepted: {', '.join(accepted)}", flush=True)
        if not wait:
            return 0
        return await _follow(control, accepted, seen, timeout_s, clear=clearer(site, connect))
    finally:
        await transport.close()


def holds_reason(site: Site, status: dict[str, Any], clear: ClearCommand | None) -> str | None:
    """What the held zones wait for: each robot held after a failed task or lost during one,
    and the command that clears it."""
    parts = [hold_text(robot, h, clear, hint=False)
             for robot, holds in sorted((status.get("on_hold") or {}).items()) for h in holds]
    return "; ".join(parts) or None


async def _follow(control: SiteControl, jobs: list[str], seen: list[dict[str, Any]],
                  timeout_s: float | None, clear: ClearCommand | None = None) -> int:
    """Print faults and job ends as they come; the distributor's status settles the rest."""
    transport, site = control.transport, control.site
    left = set(jobs)
    failed: dict[str, str] = {}
    start = time.monotonic()
    last_poll = 0.0
    shown = 0
    unreachable_since: float | None = None
    moved, said = start, ""
    status: dict[str, Any] = {}
    while left:
        for rec in seen[shown:]:
            kind = rec.get("kind")
            if rec.get("job") in left:
                moved = time.monotonic()
            if kind == ev.JOB_DONE and rec.get("job") in left:
                left.discard(rec["job"])
                print(f"job {rec['job']} done", flush=True)
            elif kind == ev.JOB_FAILED and rec.get("job") in left:
                left.discard(rec["job"])
                failed[rec["job"]] = str(rec.get("reason"))
                print(f"job {rec['job']} failed: {rec.get('reason')}", flush=True)
            elif kind in (ev.ROBOT_LOST, ev.NODE_DOWN, ev.AGENT_FENCED, ev.ROBOT_LEFT, ev.ROBOT_RECONNECTED,
                          ev.ROBOT_RESUMED, ev.LINK_LOST, ev.LINK_RESTORED):
                detail = rec.get("reason") or (f"down {rec['down_s']:g} s" if rec.get("down_s") is not None else "")
                what = rec.get("robot") or rec.get("node") or rec.get("agent")
                print(f"{kind.replace('_', ' ')}: {what}{f' ({detail})' if detail else ''}", flush=True)
            elif kind in (ev.RESOURCES_HELD, ev.RESOURCES_CLEARED):
                print(news(rec, clear=clear), flush=True)
        shown = len(seen)
        now = time.monotonic()
        if timeout_s is not None and now - start > timeout_s:
            why = f" ({said})" if said else ""
            print(f"timed out after {timeout_s:g} s; still running: {', '.join(sorted(left))}{why}", flush=True)
            return 1
        if now - moved > STALL_S and now - last_poll > 2.0:  # nothing moves: say why, give up if it stays
            why = "; ".join(p for p in (holds_reason(site, status, clear),
                                        stall_reason(site, await hosted_nodes(transport, site), status)) if p)
            if why and why != said:
                print(f"waiting: {len(jobs) - len(left)} of {len(jobs)} jobs ended, nothing moved for "
                      f"{now - moved:.0f} s: {why}", flush=True)
            said = why
            if why and now - moved > STUCK_S:
                print(f"giving up after {now - moved:.0f} s without progress: {why}; "
                      f"still running: {', '.join(sorted(left))}", flush=True)
                return 1
        if now - last_poll > 2.0:  # records can be missed; the distributor's book cannot
            last_poll = now
            try:
                status = await control.status(timeout_s=5.0)
                unreachable_since = None
            except ControlError as exc_:
                exc = _operator_error(site, exc_)
                unreachable_since = unreachable_since or now
                if now - unreachable_since > GONE_S:
                    print(f"the Job Distributor is gone ({exc}); still running: {', '.join(sorted(left))}",
                          flush=True)
                    return 1
                status = {}
            if status:
                for job in list(left):
                    verdict = status.get("jobs", {}).get(job)
                    if verdict == "done":
                        left.discard(job)
                        print(f"job {job} done", flush=True)
                    elif verdict == "failed":
                        left.discard(job)
                        failed[job] = status.get("reasons", {}).get(job, "failed")
                        print(f"job {job} failed: {failed[job]}", flush=True)
        await asyncio.sleep(0.05)
    if failed:
        print(f"{len(failed)} of {len(jobs)} jobs failed", flush=True)
        return 1
    print(f"all {len(jobs)} jobs done", flush=True)
    return 0


async def control(site: Site, order: dict[str, Any], *, connect: Sequence[str], timeout_s: float = 10.0) -> int:
    """``teop fleet`` / ``teop cancel``: one order, printed as the distributor applied it."""
    transport, client = await _operator(site, connect)
    try:
        applied = await client.control(timeout_s=timeout_s, **order)
    except ControlError as exc:
        raise _operator_error(site, exc) from None
    finally:
        await transport.close()
    print(applied, flush=True)
    return 0


def fleet_main(site: Site, args: argparse.Namespace) -> int:
    """``teop fleet ACTION [ROBOT]``: one order, printed as the distributor applied it."""
    if args.action == "status":
        return asyncio.run(show_status(site, connect=args.connect, as_json=bool(getattr(args, "json", False))))
    robot = args.robot
    if robot is None:
        raise ConfigError("<command line>", "ROBOT", f"teop fleet {args.action} needs the robot's id")
    if robot not in site.nodes or site.nodes[robot].robot is None:
        raise ConfigError(str(args.site), "nodes", f"no robot node {show_id(robot)}")
    order: dict[str, Any] = {"op": args.action, "robot": robot}
    if args.action == "clear":
        order["by"] = operator_name()
        if getattr(args, "then", None):
            order["then"] = args.then
    return asyncio.run(control(site, order, connect=args.connect))


async def show_status(site: Site, *, connect: Sequence[str], timeout_s: float = 10.0, as_json: bool = False) -> int:
    """``teop fleet status``: every robot as the distributor sees it, and the holds with their clear commands."""
    transport, client = await _operator(site, connect)
    try:
        status = await client.fleet_status(timeout_s=timeout_s)
    except ControlError as exc:
        raise _operator_error(site, exc) from None
    finally:
        await transport.close()
    if as_json:
        # each hold carries the command that clears it, as the text shows it
        for robot, holds in (status.get("on_hold") or {}).items():
            for h in holds:
                h["clear"] = clear_command(robot, site.path, connect)
        print(json.dumps(status, indent=2, sort_keys=True), flush=True)
        return 0
    for line in status_lines(status, clearer(site, connect)):
        print(line, flush=True)
    return 0


__all__ = ["control", "fleet_main", "run_jdist", "run_router", "show_status", "submit"]
