"""The warehouse floor: zones, walls, lines, markers and robots with heading and battery
(from the site's layout and the robots' telemetry), or the node graph for hardware sites.

Drawn with Textual's line API: the floor of each row is built once per size, and a row is
rebuilt only when a robot on it moved or a zone on it changed hands."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from rich.segment import Segment
from rich.style import Style
from rich.text import Text
from textual.strip import Strip
from textual.widget import Widget

from sim_backend.layout import LAYOUTS, dist_to_segment, floor_colour
from teop_hw.model import NodeKind, Site
from teop_hw.site_api import SiteState

from .colours import job_colour, robot_colour

_FLOOR = {"black": ("·", "#606060"), "red": ("▒", "#d72828"), "green": ("▒", "#28aa3c"),
          "blue": ("▒", "#285ad7"), "yellow": ("▒", "#ebc81e"), "white": (" ", "")}
_WALL = ("█", "#9a9a9a")
_ARROWS = "→↗↑↖←↙↓↘"

Cell = tuple[str, str]  # character, colour ("" for the default)


def heading_arrow(deg: float) -> str:
    return _ARROWS[int(((deg % 360) + 22.5) // 45) % 8]


@lru_cache(maxsize=512)
def _style(fg: str, bg: str, bold: bool = False) -> Style:
    return Style(color=fg or None, bgcolor=bg or None, bold=bold)


def _dim(colour: str) -> str:
    """A dark shade of a job colour, so a held zone is tinted but the floor stays readable."""
    r, g, b = (int(colour[i:i + 2], 16) for i in (1, 3, 5))
    return f"#{r // 3:02x}{g // 3:02x}{b // 3:02x}"


class FloorMap(Widget):
    """The floor of a simulated site, north up; a held zone is tinted with its job's colour."""

    DEFAULT_CSS = """
    FloorMap { height: 1fr; min-height: 8; }
    """

    def __init__(self, site: Site, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.site = site
        self.layout_ = None
        if site.world is not None:
            self.layout_ = LAYOUTS[site.world.layout]()
        self._state: SiteState | None = None
        self._grids: dict[tuple[int, int], tuple[list[list[Cell]], float]] = {}
        self._rows: dict[int, tuple[Any, Strip]] = {}  # y -> (what it showed, its strip)
        self._graph_lines: list[Strip] = []
        self._tick = 0
        self._overlay_key: tuple[int, float] = (-1, 0.0)
        self._overlay_now: tuple[dict[int, dict[int, str]], dict[int, dict[int, tuple[str, str]]]] = ({}, {})

    def refresh_from(self, state: SiteState, now: float) -> None:
        self._state = state
        self._tick += 1
        if self.layout_ is None:
            self._graph_lines = list(Strip.from_lines(self.app.console.render_lines(
                self._graph(), self.app.console.options.update_width(max(1, self.size.width)), pad=False)))
        self.refresh()

    def _grid(self, cols: int, rows: int) -> tuple[list[list[Cell]], float]:
        if (cols, rows) in self._grids:
            return self._grids[(cols, rows)]

        L = self.layout_
        assert L is not None
        cell = max(L.width_cm / cols, L.height_cm / (rows * 2))
        grid: list[list[Cell]] = []
        for r in range(rows):
            y = L.height_cm - (r + 0.5) * cell * 2
            line: list[Cell] = []
            for c in range(cols):
                x = (c + 0.5) * cell
                if x > L.width_cm or y < 0:
                    line.append((" ", ""))
                elif any(dist_to_segment((x, y), a, b) < cell * 0.8 for a, b in L.walls):
                    line.append(_WALL)
                else:
                    line.append(_FLOOR.get(floor_colour(L, x, y).value, (" ", "")))
            grid.append(line)
        self._grids = {(cols, rows): (grid, cell)}
        self._rows.clear()
        return grid, cell

    def _overlay(self, cell: float) -> tuple[dict[int, dict[int, str]], dict[int, dict[int, tuple[str, str]]]]:
        """Per row: tinted columns (held zones) and robot labels."""
        tint: dict[int, dict[int, str]] = {}
        labels: dict[int, dict[int, tuple[str, str]]] = {}
        state, L = self._state, self.layout_
        if state is None or L is None:
            return tint, labels
        jobs = list(state.jobs)
        for res, holder in state.held.items():
            zone = L.zones.get(res)
            agent = state.agents.get(holder)
            if zone is None or agent is None:
                continue
            bg = _dim(job_colour(jobs, agent.job))
            for r in range(int((L.height_cm - zone[3]) / (cell * 2)), int((L.height_cm - zone[1]) / (cell * 2))):
                row = tint.setdefault(r, {})
                for c in range(int(zone[0] / cell), int(zone[2] / cell)):
                    row[c] = bg
        robots = sorted(state.robots)
        for rid, robot in state.robots.items():
            if robot.pose is None:
                continue
            x, y, h = robot.pose
            c, r = int(x / cell), int((L.height_cm - y) / (cell * 2))
            colour = robot_colour(robots, rid)
            for i, ch in enumerate(f"{rid}{heading_arrow(h)}" + ("*" if robot.carrying else "")):
                labels.setdefault(r, {})[c + i] = (ch, colour)
        return tint, labels

    def render_line(self, y: int) -> Strip:
        width = self.size.width
        if self.layout_ is None:
            return self._graph_lines[y].crop_extend(0, width, None) if y < len(self._graph_lines) \
                else Strip.blank(width)
        grid, cell = self._grid(max(10, width), max(4, self.size.height))
        if y >= len(grid):
            return Strip.blank(width)
        if self._overlay_key != (self._tick, cell):  # one overlay per state refresh, shared by every row
            self._overlay_now = self._overlay(cell)
            self._overlay_key = (self._tick, cell)
        tint, labels = self._overlay_now
        key = (tuple(sorted(tint.get(y, {}).items())), tuple(sorted(labels.get(y, {}).items())))
        cached = self._rows.get(y)
        if cached is not None and cached[0] == key:
            return cached[1]
        row_tint, row_labels = tint.get(y, {}), labels.get(y, {})
        segments: list[Segment] = []
        run: list[str] = []
        run_style: Style | None = None
        for c, (ch, fg) in enumerate(grid[y]):
            if c in row_labels:
                ch, colour = row_labels[c]
                style = _style("#ffffff", colour, True)
            else:
                style = _style(fg, row_tint.get(c, ""))
            if style is not run_style:
                if run:
                    segments.append(Segment("".join(run), run_style))
                run, run_style = [], style
            run.append(ch)
        if run:
            segments.append(Segment("".join(run), run_style))
        strip = Strip(segments).crop_extend(0, width, None)
        self._rows[y] = (key, strip)
        return strip

    def _graph(self) -> Text:
        """Hardware site: every node, its neighbours, and the agents on it."""
        state = self._state
        out = Text(no_wrap=True, overflow="ellipsis")
        here: dict[str, list[str]] = {}
        if state is not None:
            for a in state.agents.values():
                here.setdefault(a.at, []).append(a.id + ("*" if a.resident else ""))
        for node in self.site.nodes.values():
            up = state is not None and node.id in state.nodes_up
            mark = {NodeKind.ROBOT: "R", NodeKind.RESOURCE: "Φ"}.get(node.kind, "Σ")
            out.append(f"{mark} {node.id:<12}", Style(bold=True, color="green" if up else "red"))
            out.append(f" ─ {' '.join(node.neighbours):<24}", Style(dim=True))
            agents = here.get(node.id, [])
            if agents:
                out.append(" " + " ".join(agents[:4]) + (" …" if len(agents) > 4 else ""), Style(color="cyan"))
            out.append("\n")
        agents = here.get("jdist", [])
        out.append(f"J jdist{'':<8}", Style(bold=True))
        out.append(" " + " ".join(agents[:6]), Style(color="cyan"))
        return out
