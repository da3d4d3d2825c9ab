"""``teop fleet``: the operator's orders for one robot (drain, resume, clear) and the fleet's
status as the distributor sees it (every robot: in the pool or out and why, its link and
battery; robots held out of service after a failed task or lost during one, and what they
hold; what waits).

``clear`` is the answer to a hold: with ``[distributor] on_task_failure = "hold"`` a robot
whose task failed keeps its zone and leaves the pool, so no other robot is sent into it (and
a robot lost during a task keeps its zones the same way); once an operator has seen to the
robot, ``teop fleet clear ROBOT`` releases what it held and puts it back in the pool.

Every line that names a hold names the complete command that clears it (``--site`` and
``--connect`` as the reader would type them): :func:`clear_command`, :func:`hold_text`.
"""

from __future__ import annotations

import getpass
import shlex
import socket
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from .keys import non_loopback_without_tls
from .model import Site

ACTIONS = ("drain", "resume", "clear", "status")
THEN = ("fail", "rerun", "restart")
"""What ``clear --then`` does with the held task: fail its job (the default, the safe one),
re-run it on another robot (idempotent tasks), or run it again on this robot from its start."""

ClearCommand = Callable[[str], str]
"""Robot id -> the complete shell command that clears it."""


def operator_name() -> str:
    """Who clears (for the log): user@host, or just the host when the user is unknown."""
    try:
        user = getpass.getuser()
    except (OSError, KeyError):  # no login name (a container without a passwd entry)
        user = ""
    host = socket.gethostname()
    return f"{user}@{host}" if user else host


def clear_command(robot: str, site_path: str | Path | None, connect: Sequence[str], then: str | None = None) -> str:
    """``teop fleet clear ROBOT --site SITE --connect EP`` ready to paste into a shell."""
    words = ["teop", "fleet", "clear", robot, "--site", str(site_path or "SITE.toml")]
    for ep in connect or ["ENDPOINT"]:
        words += ["--connect", ep]
    if then:
        words += ["--then", then]
    if non_loopback_without_tls(connect or []):  # the command would be refused without it
        words.append("--insecure")
    return " ".join(shlex.quote(w) for w in words)


def clearer(site: Site, connect: Sequence[str]) -> ClearCommand:
    """The clear command for robots of ``site`` reached through ``connect``."""
    return lambda robot: clear_command(robot, site.path, connect)


def _clock(ts: Any, now: float | None = None) -> str:
    """``22:41:07, 35 s ago`` for a Unix time, "" when unknown."""
    try:
        t = float(ts)
    except (TypeError, ValueError):
        return ""
    ago = (time.time() if now is None else now) - t
    return time.strftime("%H:%M:%S", time.localtime(t)) + (f", {ago:.0f} s ago" if ago >= 0 else "")


def then_hint(robot: str, hold: Mapping[str, Any]) -> str:
    """What the operator does with the robot before clearing, and what ``--then`` does to the job."""
    task = str(hold.get("task") or "its task")
    return (f"(carry {robot} out to its bay slot first: its job then fails; add `--then rerun` to run {task} "
            f"again on another robot if it is idempotent, or put {robot} back at the start of {task} and add "
            "`--then restart`)")


def hold_text(robot: str, hold: Mapping[str, Any], command: ClearCommand | None = None, *,
              now: float | None = None, hint: bool = True) -> str:
    """One hold for an operator: who, what it holds, where it was and since when, and the
    complete command that clears it."""
    res = ", ".join(str(r) for r in hold.get("resources") or []) or "nothing"
    task, job = hold.get("task"), hold.get("job")
    reason = str(hold.get("reason") or "")
    if hold.get("cause") == "lost":
        where = (f" task {task}" if task else " a task") + (f" of job {job}" if job else "")
        what, detail = f"it was lost during{where}", reason
    else:
        what, detail = reason or (f"task {task} of job {job} failed" if task else "a failed task"), ""
    when = _clock(hold.get("since"), now)
    text = f"{robot} holds {res} since {what}" + (f" ({when})" if when else "") + (f": {detail}" if detail else "")
    if command is not None:
        text += f"; make it safe, then clear it: {command(robot)}"
        if hint and hold.get("cause") == "lost":
            text += " " + then_hint(robot, hold)
    return text


def robot_line(robot: str, info: Mapping[str, Any]) -> str:
    """``R2: out of the pool (battery low: ...); link ok; battery 6900 mV``; a robot whose host
    is gone shows what it said last, and when."""
    pool = "in the pool" if info.get("pool") else "out of the pool"
    why = str(info.get("why") or "")
    head = f"{robot}: {pool}" + (f" ({why})" if why else "")
    link = info.get("link")
    mv = info.get("battery_mv")
    now = [f"link {link}" if link else "link unknown",
           f"battery {float(mv):.0f} mV" if isinstance(mv, (int, float)) else "battery unknown"]
    age = info.get("report_age_s")
    if not info.get("host", True):
        heard = f"; last heard {age:.0f} s ago ({', '.join(now)})" if isinstance(age, (int, float)) else ""
        return f"{head}; no host{heard}"
    if isinstance(age, (int, float)) and age > 5:
        now.append(f"last heard {age:.0f} s ago")
    return "; ".join([head, *now])


def status_lines(status: dict[str, Any], command: ClearCommand | None = None, *,
                 now: float | None = None) -> list[str]:
    """The distributor's status for an operator: one line a fact."""
    on_hold: dict[str, list[dict[str, Any]]] = status.get("on_hold") or {}
    robots = list(status.get("robots") or [])
    fleet: dict[str, dict[str, Any]] = status.get("fleet") or {}
    pool = [r for r in robots if r not in on_hold]
    lines = [f"pool: {', '.join(pool) or 'empty'}"
             + (" (distributor paused: no new agent is released)" if status.get("paused") else "")]
    for robot, info in sorted(fleet.items()):
        lines.append("robot " + robot_line(robot, info))
    lost = status.get("lost_robots") or []
    if lost:
        lines.append(f"lost: {', '.join(lost)} (no lease renewal; they stopped where they were)")
    kept: set[str] = set()
    for robot, holds in sorted(on_hold.items()):
        for h in holds:
            kept.update(str(r) for r in h.get("resources") or [])
            lines.append("out of service: " + hold_text(robot, h, command, now=now))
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


__all__ = ["ACTIONS", "THEN", "clear_command", "clearer", "hold_text", "operator_name", "robot_line",
           "then_hint", "status_lines"]
