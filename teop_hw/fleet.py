"""``teop fleet``: the operator's orders for one robot (drain, resume, clear) and the fleet's
status as the distributor sees it (the pool, robots held out of service after a failed task
and what they hold, what waits).

``clear`` is the answer to a failed task: with ``[distributor] on_task_failure = "hold"`` a
robot whose task failed keeps its zone and leaves the pool, so no other robot is sent into
it; once an operator has seen to the robot, ``teop fleet clear ROBOT`` releases what it
held and puts it back in the pool.
"""

from __future__ import annotations

import argparse
import asyncio
import getpass
import json
import socket
from typing import Any, Sequence

from .errors import ConfigError
from .model import Site, show_id

ACTIONS = ("drain", "resume", "clear", "status")


def operator_name() -> str:
    """Who clears (for the log): user@host, or just the host when the user is unknown."""
    try:
        user = getpass.getuser()
    except (OSError, KeyError):  # no login name (a container without a passwd entry)
        user = ""
    host = socket.gethostname()
    return f"{user}@{host}" if user else host


def main(site: Site, args: argparse.Namespace) -> int:
    """``teop fleet ACTION [ROBOT]``: one order, printed as the distributor applied it."""
    from .daemons import control

    if args.action == "status":
        return asyncio.run(show_status(site, connect=args.connect))
    robot = args.robot
    if robot is None:
        raise ConfigError("<command line>", "ROBOT", f"teop fleet {args.action} needs the robot's id")
    if robot not in site.nodes or site.nodes[robot].robot is None:
        raise ConfigError(str(args.site), "nodes", f"no robot node {show_id(robot)}")
    order: dict[str, Any] = {"op": args.action, "robot": robot}
    if args.action == "clear":
        order["by"] = operator_name()
        order["then"] = getattr(args, "then", "fail")
    return asyncio.run(control(site, order, connect=args.connect))


async def show_status(site: Site, *, connect: Sequence[str], timeout_s: float = 10.0) -> int:
    from .daemons import _ask_jdist
    from .keys import open_site_transport

    transport = await open_site_transport(site, "operator", connect=connect)
    try:
        await asyncio.sleep(0.2)  # let the session find the distributor's queryable
        status = json.loads(await _ask_jdist(transport, site, "control", {"op": "status"}, timeout_s))
    finally:
        await transport.close()
    for line in status_lines(status):
        print(line, flush=True)
    return 0


def status_lines(status: dict[str, Any]) -> list[str]:
    """The distributor's status for an operator: one line a fact."""
    on_hold: dict[str, list[dict[str, Any]]] = status.get("on_hold") or {}
    robots = list(status.get("robots") or [])
    pool = [r for r in robots if r not in on_hold]
    lines = [f"pool: {', '.join(pool) or 'empty'}"
             + (" (distributor paused: no new agent is released)" if status.get("paused") else "")]
    lost = status.get("lost_robots") or []
    if lost:
        lines.append(f"lost: {', '.join(lost)} (no lease renewal; their work was taken back)")
    kept: set[str] = set()
    for robot, holds in sorted(on_hold.items()):
        for h in holds:
            res = list(h.get("resources") or [])
            kept.update(res)
            lines.append(f"out of service: {robot} holds {', '.join(res) or 'nothing'} since {h.get('reason')} "
                         f"(clear it with: teop fleet clear {robot})")
    held = {r: a for r, a in (status.get("held") or {}).items() if r not in kept}
    if held:
        lines.append("held by agents out: " + ", ".join(f"{r} ({a})" for r, a in sorted(held.items())))
    count = int(status.get("waiting_count", len(status.get("waiting") or [])))
    if count:
        first = list(status.get("waiting") or [])[:5]
        lines.append(f"waiting: {count} agent(s), first {', '.join(first)}")
    jobs = status.get("jobs") or {}
    running = sorted(j for j, s in jobs.items() if s == "running")
    lines.append(f"jobs: {len(running)} running, {sum(1 for s in jobs.values() if s == 'done')} done, "
                 f"{sum(1 for s in jobs.values() if s == 'failed')} failed")
    return lines


__all__ = ["ACTIONS", "main", "operator_name", "show_status", "status_lines"]
