"""A live Gantt chart like the paper's Fig. 6-8: a row per robot (or per job), a box per task
coloured by job and labelled with the task, idle periods left blank."""

from __future__ import annotations

from typing import Any

from rich.style import Style
from rich.text import Text
from textual.reactive import reactive
from textual.widget import Widget

from teop_hw.site_api import Bar, SiteState

from .colours import job_colour, robot_colour

LABEL_W = 10


class GanttChart(Widget):
    DEFAULT_CSS = """
    GanttChart { height: auto; min-height: 4; }
    """

    by: reactive[str] = reactive("robot")

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._state: SiteState | None = None
        self._now = 0.0

    def refresh_from(self, state: SiteState, now: float) -> None:
        self._state, self._now = state, now
        self.refresh(layout=True)

    def _rows(self) -> list[str]:
        s = self._state
        if s is None:
            return []
        if self.by == "job":
            return list(s.jobs)
        return sorted(set(s.robots) | {b.robot for b in s.bars})

    def get_content_height(self, container: Any, viewport: Any, width: int) -> int:
        return len(self._rows()) + 2

    def render(self) -> Text:
        s = self._state
        out = Text(no_wrap=True, overflow="crop")
        if s is None or s.t0 is None:
            out.append("no tasks yet", Style(dim=True))
            return out
        width = max(10, self.size.width - LABEL_W - 1)
        t0 = s.t0
        span = max(1.0, max(self._now, s.last_ts) - t0)
        per_cell = span / width
        jobs = list(s.jobs)
        robots = sorted(s.robots)
        rows = self._rows()
        for row in rows:
            bars = [b for b in s.bars if (b.job if self.by == "job" else b.robot) == row]
            label_style = Style(bold=True, color=robot_colour(robots, row) if self.by == "robot"
                                else job_colour(jobs, row))
            out.append(f"{row[:LABEL_W - 1]:<{LABEL_W}}", label_style)
            cells: list[tuple[str, Style]] = [("·", Style(color="#444444"))] * width
            for b in bars:
                self._draw(cells, b, t0, per_cell, width, jobs, robots)
            for ch, st in cells:
                out.append(ch, st)
            out.append("\n")
        out.append(" " * LABEL_W)
        axis = [" "] * width
        step = max(1, int(width / 8))
        for c in range(0, width, step):
            mark = f"|{c * per_cell:.0f}s" if step * per_cell >= 5 else f"|{c * per_cell:.1f}s"
            for i, ch in enumerate(mark):
                if c + i < width:
                    axis[c + i] = ch
        out.append("".join(axis), Style(dim=True))
        out.append("\n")
        out.append(f"{'':<{LABEL_W}}rows per {self.by} (g toggles) · a box per task, coloured by job · "
                   "blank = idle", Style(dim=True, italic=True))
        return out

    def _draw(self, cells: list[tuple[str, Style]], b: Bar, t0: float, per_cell: float, width: int,
              jobs: list[str], robots: list[str]) -> None:
        end = b.end if b.end is not None else self._now
        c0 = int((b.start - t0) / per_cell)
        c1 = max(c0 + 1, int((end - t0) / per_cell))
        colour = job_colour(jobs, b.job) if self.by == "robot" else robot_colour(robots, b.robot)
        style = Style(color="black", bgcolor=colour, bold=True)
        if b.ok is False:
            style = Style(color="white", bgcolor="#aa0000", bold=True)
        label = b.task
        for c in range(max(0, c0), min(width, c1)):
            i = c - c0
            ch = label[i] if i < len(label) and c1 - c0 > len(label) else " "
            if b.end is None and c == min(width, c1) - 1:
                ch = "▶"
            cells[c] = (ch, style)
