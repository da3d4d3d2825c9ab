"""A live Gantt chart like the paper's Fig. 6-8: a row per robot (or per job), a box per task
coloured by job and labelled with the task, idle periods left blank.

Drawn with Textual's line API, one strip per row, rebuilt only when that row changed."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from rich.segment import Segment
from rich.style import Style
from textual.geometry import Size
from textual.reactive import reactive
from textual.strip import Strip
from textual.widget import Widget

from teop_hw.site_api import Bar, SiteState

from .colours import job_colour, robot_colour

LABEL_W = 10
IDLE = ("·", "#444444", "")


@lru_cache(maxsize=256)
def _style(fg: str, bg: str, bold: bool = False, dim: bool = False, italic: bool = False) -> Style:
    return Style(color=fg or None, bgcolor=bg or None, bold=bold, dim=dim, italic=italic)


class GanttChart(Widget):
    DEFAULT_CSS = """
    GanttChart { height: auto; min-height: 4; }
    """

    by: reactive[str] = reactive("robot")

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._state: SiteState | None = None
        self._now = 0.0
        self._n_rows = -1
        self._cache: dict[int, tuple[Any, Strip]] = {}

    def refresh_from(self, state: SiteState, now: float) -> None:
        self._state, self._now = state, now
        rows = len(self._rows())
        self.refresh(layout=rows != self._n_rows)  # a new row changes our height; else repaint only
        self._n_rows = rows

    def watch_by(self, _old: str, _new: str) -> None:
        self._n_rows = -1
        self._cache.clear()
        self.refresh(layout=True)

    def _rows(self) -> list[str]:
        s = self._state
        if s is None:
            return []
        if self.by == "job":
            return list(s.jobs)
        return sorted(set(s.robots) | {b.robot for b in s.bars})

    def get_content_height(self, container: Size, viewport: Size, width: int) -> int:
        return len(self._rows()) + 2

    def _scale(self) -> tuple[float, float, int]:
        s = self._state
        assert s is not None and s.t0 is not None
        width = max(10, self.size.width - LABEL_W - 1)
        span = max(1.0, max(self._now, s.last_ts) - s.t0)
        return s.t0, span / width, width

    def render_line(self, y: int) -> Strip:
        s = self._state
        full = self.size.width
        if s is None or s.t0 is None:
            return Strip([Segment("no tasks yet", _style("", "", dim=True))]).crop_extend(0, full, None) \
                if y == 0 else Strip.blank(full)
        t0, per_cell, width = self._scale()
        rows = self._rows()
        if y < len(rows):
            return self._row(y, rows[y], t0, per_cell, width, full)
        if y == len(rows):
            axis = [" "] * width
            step = max(1, width // 8)
            for c in range(0, width, step):
                mark = f"|{c * per_cell:.0f}s" if step * per_cell >= 5 else f"|{c * per_cell:.1f}s"
                for i, ch in enumerate(mark):
                    if c + i < width:
                        axis[c + i] = ch
            return Strip([Segment(" " * LABEL_W), Segment("".join(axis), _style("", "", dim=True))]
                         ).crop_extend(0, full, None)
        if y == len(rows) + 1:
            text = (f"{'':<{LABEL_W}}rows per {self.by} (g toggles) · a box per task, coloured by "
                    f"{'job' if self.by == 'robot' else 'robot'} · "
                    "blank = idle")
            return Strip([Segment(text, _style("", "", dim=True, italic=True))]).crop_extend(0, full, None)
        return Strip.blank(full)

    def _row(self, y: int, row: str, t0: float, per_cell: float, width: int, full: int) -> Strip:
        s = self._state
        assert s is not None
        bars = [b for b in s.bars if (b.job if self.by == "job" else b.robot) == row]
        key = (row, width, round(per_cell, 6), tuple((b.start, b.end, b.ok) for b in bars),
               int((self._now - t0) / per_cell) if any(b.end is None for b in bars) else None)
        cached = self._cache.get(y)
        if cached is not None and cached[0] == key:
            return cached[1]
        jobs, robots = list(s.jobs), sorted(s.robots)
        cells: list[tuple[str, str, str]] = [IDLE] * width
        for b in bars:
            self._draw(cells, b, t0, per_cell, width, jobs, robots)
        label = robot_colour(robots, row) if self.by == "robot" else job_colour(jobs, row)
        segments = [Segment(f"{row[:LABEL_W - 1]:<{LABEL_W}}", _style(label, "", True))]
        run: list[str] = []
        run_key: tuple[str, str] | None = None
        for ch, fg, bg in cells:
            if (fg, bg) != run_key:
                if run and run_key is not None:
                    segments.append(Segment("".join(run), _style(run_key[0], run_key[1], bool(run_key[1]))))
                run, run_key = [], (fg, bg)
            run.append(ch)
        if run and run_key is not None:
            segments.append(Segment("".join(run), _style(run_key[0], run_key[1], bool(run_key[1]))))
        strip = Strip(segments).crop_extend(0, full, None)
        self._cache[y] = (key, strip)
        return strip

    def _draw(self, cells: list[tuple[str, str, str]], b: Bar, t0: float, per_cell: float, width: int,
              jobs: list[str], robots: list[str]) -> None:
        end = b.end if b.end is not None else self._now
        c0 = int((b.start - t0) / per_cell)
        c1 = max(c0 + 1, int((end - t0) / per_cell))
        colour = job_colour(jobs, b.job) if self.by == "robot" else robot_colour(robots, b.robot)
        fg, bg = ("#ffffff", "#aa0000") if b.ok is False else ("#000000", colour)
        for c in range(max(0, c0), min(width, c1)):
            i = c - c0
            ch = b.task[i] if i < len(b.task) and c1 - c0 > len(b.task) else " "
            if b.end is None and c == min(width, c1) - 1:
                ch = "▶"
            cells[c] = (ch, fg, bg)
