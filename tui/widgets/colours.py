"""One colour per job (Gantt boxes, held zones) and per robot (the floor)."""

from __future__ import annotations

JOB_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
               "#7f7f7f", "#bcbd22", "#17becf"]
ROBOT_COLOURS = ["#0078c8", "#dc7800", "#8c3cb4", "#00968c", "#c82878", "#5a5a5a"]


def job_colour(jobs: list[str], job: str) -> str:
    """The colour of ``job``: by its place in submission order, so it never changes."""
    try:
        i = jobs.index(job)
    except ValueError:
        i = sum(map(ord, job))
    return JOB_COLOURS[i % len(JOB_COLOURS)]


def robot_colour(robots: list[str], robot: str) -> str:
    i = robots.index(robot) if robot in robots else sum(map(ord, robot))
    return ROBOT_COLOURS[i % len(ROBOT_COLOURS)]


def bar(fraction: float, width: int) -> str:
    """A text bar of ``width`` cells, ``fraction`` (0..1) of it full."""
    fraction = min(1.0, max(0.0, fraction))
    eighths = int(round(fraction * width * 8))
    full, part = divmod(eighths, 8)
    partial = " ▏▎▍▌▋▊▉"[part] if part and full < width else ""
    return ("█" * full + partial).ljust(width)
