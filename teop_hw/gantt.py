"""Paper-style figures from event logs (matplotlib, drawn off screen).

* :func:`draw_log` / ``teop gantt LOG --out FILE.png|svg``: the Gantt charts of the paper's
  Fig. 6-8: a row per robot (and/or per job), a box per task labelled with its id and
  coloured by job, idle periods blank, sequence edits as dashed lines, robots leaving and
  joining the pool marked on their row, failed tasks hatched.
* :func:`plot_pipeline` / ``teop bench pipeline --plot FILE.png``: the measured speedup
  against robots, with the ideal pipeline bound and the paper's NXT robots (Section 7.2).
"""

from __future__ import annotations

import colorsys
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

from .errors import ConfigError
from .events import read_log

JOB_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
               "#7f7f7f", "#bcbd22", "#17becf"]


def job_colours(n: int) -> list[str]:
    """``n`` distinct colours: the ten above, then hues a golden angle apart at three lightnesses
    (no two jobs of a chart share a colour, however many there are)."""
    out = list(JOB_COLOURS[:n])
    i = 0
    while len(out) < n:
        hue = (0.07 + i * 0.618034) % 1.0
        light, sat = (0.35, 0.55, 0.72)[i % 3], (0.85, 0.65, 0.9)[(i // 3) % 3]
        r, g, b = colorsys.hls_to_rgb(hue, light, sat)
        colour = f"#{round(r * 255):02x}{round(g * 255):02x}{round(b * 255):02x}"
        if colour not in out:
            out.append(colour)
        i += 1
    return out


PAPER_SPEEDUP = {1: 1.0, 2: 1.75, 3: 1.84, 4: 2.21}
"""Speedups the paper measured on its NXT robots for 1-4 robots (Section 7.2, Fig. 6)."""
PAPER_SHAPE = (4, 4)
"""The experiment those speedups are of: 4 jobs of 4 tasks (Fig. 6)."""


@dataclass(frozen=True)
class Box:
    robot: str
    job: str
    task: str
    start: float
    end: float
    ok: bool


@dataclass(frozen=True)
class Mark:
    at: float
    kind: str  # "edit", "left", "joined", "failed" (a job cancelled or failed)
    text: str
    robot: str | None = None
    job: str | None = None


def _robot_clock(records: Sequence[dict[str, Any]]) -> bool:
    tasks = [r for r in records if r.get("kind") in ("task_start", "task_end")]
    return bool(tasks) and all(isinstance(r.get("robot_time_s"), (int, float)) for r in tasks)


def boxes_and_marks(records: Sequence[dict[str, Any]], clock: str = "auto"
                    ) -> tuple[list[Box], list[Mark], str]:
    """Task boxes and event marks on one time axis starting at 0; the axis's clock name."""
    robot_clock = _robot_clock(records) if clock == "auto" else clock == "robot"
    if robot_clock and not _robot_clock(records):
        raise ConfigError("<log>", "robot_time_s", "--clock robot: the log's task records have no robot clock")
    tasks = [r for r in records if r.get("kind") in ("task_start", "task_end")]
    if not tasks:
        raise ConfigError("<log>", "", "no task_start/task_end records to draw")

    # Robot-clock times for records without one (edits, pool changes) by the nearest task record.
    pairs = sorted((float(r["ts"]), float(r["robot_time_s"])) for r in tasks) if robot_clock else []

    def at(rec: dict[str, Any]) -> float:
        if not robot_clock:
            return float(rec["ts"])
        if isinstance(rec.get("robot_time_s"), (int, float)):
            return float(rec["robot_time_s"])
        ts = float(rec["ts"])
        before = [p for p in pairs if p[0] <= ts]
        base = before[-1] if before else pairs[0]
        return base[1] + (ts - base[0]) * (pairs[-1][1] - pairs[0][1]) / max(1e-9, pairs[-1][0] - pairs[0][0])

    open_: dict[tuple[str, str, str], dict[str, Any]] = {}
    boxes: list[Box] = []
    for rec in tasks:
        key = (str(rec["robot"]), str(rec["job"]), str(rec["task"]))
        if rec["kind"] == "task_start":
            open_[key] = rec
        elif key in open_:
            start = open_.pop(key)
            boxes.append(Box(*key, at(start), at(rec), bool(rec.get("ok", True))))
    last = max(at(r) for r in tasks)
    for key, start in open_.items():  # a task still running when the log ends
        boxes.append(Box(*key, at(start), last, False))
    marks: list[Mark] = []
    for rec in records:
        kind = rec.get("kind")
        if kind == "sequence_edit":
            marks.append(Mark(at(rec), "edit", str(rec.get("text") or rec.get("edit"))))
        elif kind in ("robot_left", "robot_joined") and rec.get("reason") != "started":
            marks.append(Mark(at(rec), "left" if kind == "robot_left" else "joined",
                              f"{rec['robot']} {'leaves' if kind == 'robot_left' else 'joins'} "
                              f"({rec.get('reason', '')})", str(rec["robot"])))
        elif kind == "job_failed" and rec.get("job") is not None:
            reason = str(rec.get("reason") or "failed")
            word = "cancelled" if "cancel" in reason else f"failed: {reason}"
            marks.append(Mark(at(rec), "failed", f"{rec['job']} {word}", job=str(rec["job"])))
    t0 = min(b.start for b in boxes)
    boxes = [Box(b.robot, b.job, b.task, b.start - t0, b.end - t0, b.ok) for b in boxes]
    marks = [Mark(max(0.0, m.at - t0), m.kind, m.text, m.robot, m.job) for m in marks
             if m.at >= t0 - 1e-6 or m.kind == "failed"]
    return boxes, marks, "robot clock (simulated s)" if robot_clock else "wall clock (s)"


def _ordered(items: Iterable[str]) -> list[str]:
    """Ids in natural order (R2 before R10, order-2 before order-10)."""
    return sorted(set(items), key=lambda s: [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", s)])


@dataclass
class _Run:
    title: str
    boxes: list[Box]
    marks: list[Mark]
    axis: str
    jobs: list[str]
    robots: list[str]

    @classmethod
    def of(cls, title: str, records: Sequence[dict[str, Any]], clock: str) -> "_Run":
        boxes, marks, axis = boxes_and_marks(records, clock)
        jobs = [str(r["job"]) for r in records if r.get("kind") == "job_submitted"]
        # every robot of the pool has a row, an idle one too (it ran nothing: that is the finding)
        pool = [str(r["robot"]) for r in records if r.get("kind") in ("robot_joined", "robot_left") and r.get("robot")]
        return cls(title, boxes, marks, axis, list(dict.fromkeys(jobs + [b.job for b in boxes])),
                   _ordered(pool + [b.robot for b in boxes]))


def draw(records: Sequence[dict[str, Any]], out: str | Path, *, by: str = "both", clock: str = "auto",
         title: str = "") -> Path:
    """Draw ``records`` as Gantt charts into ``out`` (.png or .svg)."""
    return draw_runs([(title, records)], out, by=by, clock=clock)


def _draw_panel(ax: Any, run: _Run, kind: str, rows: list[str], colour: dict[str, Any], span: float,
                first: bool) -> None:
    """One panel: a row per robot (or job) of ``rows``, a box per task; ``first``: the run's top panel."""
    for y, row in enumerate(rows):
        for b in (b for b in run.boxes if (b.robot if kind == "robot" else b.job) == row):
            width = max(b.end - b.start, span * 0.002)
            ax.broken_barh([(b.start, width)], (y - 0.38, 0.76), facecolors=colour[b.job],
                           edgecolors="black", linewidth=0.6, hatch=None if b.ok else "///")
            label = b.task if kind == "robot" else f"{b.task}·{b.robot}"
            if width > span * 0.012 * len(label) / 2:
                ax.text(b.start + width / 2, y, label, ha="center", va="center", fontsize=7,
                        color="white", fontweight="bold", clip_on=True)
    for y, row in enumerate(rows):
        if kind == "robot" and not any(b.robot == row for b in run.boxes):
            ax.annotate("idle: ran no task", (0.0, y), fontsize=8, color="#555555", ha="left", va="center")
    _draw_marks(ax, run, kind, rows, first)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels(rows)
    ax.set_ylim(len(rows) - 0.5, -0.85)  # room above the first row for the edit labels
    ax.set_ylabel(kind)
    ax.grid(axis="x", linestyle=":", linewidth=0.5)
    if first:
        run_span = max(b.end for b in run.boxes)
        robots = len(run.robots)
        if run.title:
            ax.set_title(run.title, fontsize=10, loc="left", fontweight="bold")
        ax.set_title(f"{len(run.boxes)} tasks, {len(run.jobs)} jobs, {robots} robot{'s' * (robots != 1)}, "
                     f"makespan {run_span:.1f} s", fontsize=9, loc="right")


def _draw_marks(ax: Any, run: _Run, kind: str, rows: list[str], first: bool) -> None:
    """A panel's marks: failed jobs, sequence edits, robots leaving and joining."""
    for m in run.marks:
        if m.kind == "failed":
            if kind == "job" and m.job in rows:
                y = rows.index(m.job)
                ax.plot([m.at], [y], marker="X", markersize=11, color="#b00000", zorder=5)
                ax.annotate(m.text + "  ", (m.at, y), fontsize=7, ha="right", va="center", color="#b00000")
        elif m.kind == "edit":
            ax.axvline(m.at, color="#7a1fa2", linestyle="--", linewidth=0.9)
            if first:
                ax.annotate(" " + m.text, (m.at, -0.82), fontsize=7, color="#7a1fa2", ha="left", va="top")
        elif kind == "robot" and m.robot in rows:
            y = rows.index(m.robot)
            ax.plot([m.at], [y], marker="v" if m.kind == "left" else "^", markersize=10,
                    color="#b00000" if m.kind == "left" else "#007a00", zorder=5)
            ax.annotate(m.text, (m.at, y + 0.42), fontsize=7, ha="left", va="bottom",
                        color="#b00000" if m.kind == "left" else "#007a00")


def draw_runs(runs: Sequence[tuple[str, Sequence[dict[str, Any]]]], out: str | Path, *, by: str = "both",
              clock: str = "auto") -> Path:
    """One figure of the panels of several runs (e.g. Fig. 6(a)-(d): 1 to 4 robots), on one
    time scale so the makespans compare at a glance."""
    import matplotlib  # here: ~0.5 s to import, only the plots need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["svg.fonttype"] = "none"  # an SVG's labels stay text (searchable, and tests read them)
    from matplotlib.patches import Patch

    out = Path(out)
    if out.suffix.lower() not in (".png", ".svg"):
        raise ConfigError(str(out), "--out", "the figure is a .png or a .svg")
    parsed = [_Run.of(t, recs, clock) for t, recs in runs]
    jobs = list(dict.fromkeys(j for r in parsed for j in r.jobs))
    colour = dict(zip(jobs, job_colours(len(jobs))))
    ended = {m.job: m.text for run in parsed for m in run.marks if m.kind == "failed"}
    kinds = ["robot", "job"] if by == "both" else [by]
    panels = [(run, kind) for run in parsed for kind in kinds]

    def rows_of(run: _Run, kind: str) -> list[str]:
        if kind == "robot":
            return run.robots
        return [j for j in run.jobs if any(b.job == j for b in run.boxes) or j in ended]

    heights = [max(2, len(rows_of(run, kind))) for run, kind in panels]
    fig, axes = plt.subplots(len(panels), 1, figsize=(13, 1.2 + 0.55 * sum(heights) + 0.8 * len(panels)),
                             gridspec_kw={"height_ratios": heights}, squeeze=False, sharex=True,
                             layout="constrained")
    span = max(b.end for run in parsed for b in run.boxes)
    for ax, (run, kind) in zip(axes[:, 0], panels):
        _draw_panel(ax, run, kind, rows_of(run, kind), colour, span, kind == kinds[0])
    axes[-1, 0].set_xlabel(f"time, {parsed[0].axis}")
    handles = [Patch(facecolor=colour[j], edgecolor="black",
                     label=f"{j} ({ended[j].split(' ', 1)[1]})" if j in ended else j) for j in jobs]
    if any(not b.ok for run in parsed for b in run.boxes):
        handles.append(Patch(facecolor="white", edgecolor="black", hatch="///", label="failed / cut off"))
    fig.legend(handles=handles, loc="outside upper center", ncol=min(8, len(handles)), fontsize=8, frameon=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return out


def draw_log(logs: str | Path | Sequence[str | Path], out: str | Path, *, by: str = "both",
             clock: str = "auto", title: str | None = None) -> Path:
    """``teop gantt``: read one or several log files and draw them (one-line errors name the file)."""
    paths = [Path(logs)] if isinstance(logs, (str, Path)) else [Path(p) for p in logs]
    runs = []
    for log in paths:
        if not log.is_file():
            raise ConfigError(str(log), "", "no such file")
        records, problems = read_log(log)
        if not records:
            raise ConfigError(str(log), "", problems[0] if problems else "empty log: nothing to draw")
        try:
            _Run.of("", records, clock)
        except ConfigError as exc:
            raise ConfigError(str(log), exc.field, exc.reason) from None
        name = log.name if title is None or len(paths) > 1 else title
        runs.append((f"{title}: {log.name}" if title and len(paths) > 1 else name, records))
    return draw_runs(runs, out, by=by, clock=clock)


def paper_comparable(data: dict[str, Any]) -> bool:
    """The paper's speedups are for its experiment's shape only: compare like with like."""
    return (data.get("jobs"), data.get("tasks")) == PAPER_SHAPE


def plot_pipeline(data: dict[str, Any], out: str | Path) -> Path:
    """``teop bench pipeline --plot``: speedup against robots and this run's ideal bound; the
    paper's points only for a run of the paper's shape (4 jobs x 4 tasks)."""
    import matplotlib  # here: ~0.5 s to import, only the plots need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["svg.fonttype"] = "none"  # an SVG's labels stay text (searchable, and tests read them)

    out = Path(out)
    if out.suffix.lower() not in (".png", ".svg"):
        raise ConfigError(str(out), "--plot", "the figure is a .png or a .svg")
    rows = sorted(data["results"], key=lambda r: r["robots"])
    if not rows:
        raise ConfigError(str(out), "results", "no benchmark results to plot")
    k = [r["robots"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    # the ideal as a wide pale band under the measured line: both show where they coincide
    ax.plot(k, [r["ideal_speedup"] for r in rows], "-", color="#999999", linewidth=7, alpha=0.45,
            solid_capstyle="round", zorder=1, label=f"ideal pipeline ({data.get('jobs')} jobs x {data.get('tasks')} tasks)")
    ax.plot(k, [r["ideal_speedup"] for r in rows], "k--", linewidth=0.8, zorder=2)
    ax.plot(k, [r["speedup"] for r in rows], "-", marker="s", color="#1f77b4", zorder=3, label="measured (teop-hw)")
    if paper_comparable(data):
        paper = [(n, PAPER_SPEEDUP[n]) for n in k if n in PAPER_SPEEDUP]
        if paper:
            ax.plot(*zip(*paper), ":", marker="^", color="#d62728", zorder=3,
                    label="paper, NXT robots (Sec. 7.2, 4 jobs x 4 tasks)")
    else:
        fig.text(0.5, 0.005, f"the paper's points (4 jobs x 4 tasks) are not drawn: this run is "
                             f"{data.get('jobs')} jobs x {data.get('tasks')} tasks", ha="center", va="bottom",
                 fontsize=7, color="#555555")
    for r in rows:
        ax.annotate(f"{r['speedup']:.2f}", (r["robots"], r["speedup"]), textcoords="offset points",
                    xytext=(6, -12), fontsize=8, color="#1f77b4")
        ax.annotate(f"{r['ideal_speedup']:.2f}", (r["robots"], r["ideal_speedup"]), textcoords="offset points",
                    xytext=(-8, 8), fontsize=8, color="#555555", ha="right")
    ax.set_xticks(k)
    ax.set_xlabel("robots")
    ax.set_ylabel("speedup over one robot")
    ax.set_title(f"pipeline: {data.get('jobs')} jobs x {data.get('tasks')} tasks of "
                 f"{data.get('task_seconds')} s", fontsize=10)
    ax.grid(linestyle=":", linewidth=0.5)
    ax.legend(fontsize=8, loc="upper left")
    ax.margins(y=0.12)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def pipeline_plot_note(data: dict[str, Any], out: str | Path) -> str:
    """What ``--plot`` wrote, in one line."""
    rows = sorted(data["results"], key=lambda r: r["robots"])
    robots = ",".join(str(r["robots"]) for r in rows)
    paper = ("with the paper's NXT points" if paper_comparable(data) else
             "without the paper's points (they are for 4 jobs x 4 tasks)")
    return f"wrote {out}: speedup of {robots} robots against the ideal pipeline, {paper}"
