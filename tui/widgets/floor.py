"""The warehouse floor: zones, walls, lines, markers and robots with heading and battery
(from the site's layout and the robots' telemetry), or the node graph for hardware sites."""

from __future__ import annotations

from typing import Any

from rich.style import Style
from rich.text import Text
from textual.widget import Widget

from teop_hw.model import NodeKind, Site
from teop_hw.site_api import SiteState

from .colours import job_colour, robot_colour

_FLOOR = {"black": ("·", "#606060"), "red": ("▒", "#d72828"), "green": ("▒", "#28aa3c"),
          "blue": ("▒", "#285ad7"), "yellow": ("▒", "#ebc81e"), "white": (" ", "")}
_ARROWS = "→↗↑↖←↙↓↘"


def heading_arrow(deg: float) -> str:
    return _ARROWS[int(((deg % 360) + 22.5) // 45) % 8]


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
            from sim_backend.layout import LAYOUTS

            self.layout_ = LAYOUTS[site.world.layout]()
        self._state: SiteState | None = None
        self._cache: dict[tuple[int, int], tuple[list[list[tuple[str, str]]], float]] = {}

    def refresh_from(self, state: SiteState, now: float) -> None:
        self._state = state
        self.refresh()

    def _background(self, cols: int, rows: int) -> tuple[list[list[tuple[str, str]]], float]:
        if (cols, rows) in self._cache:
            return self._cache[(cols, rows)]
        from sim_backend.layout import dist_to_segment, floor_colour

        L = self.layout_
        assert L is not None
        cell = max(L.width_cm / cols, L.height_cm / (rows * 2))
        grid: list[list[tuple[str, str]]] = []
        for r in range(rows):
            y = L.height_cm - (r + 0.5) * cell * 2
            line = []
            for c in range(cols):
                x = (c + 0.5) * cell
                if x > L.width_cm or y < 0:
                    line.append((" ", ""))
                    continue
                if any(dist_to_segment((x, y), a, b) < cell * 0.8 for a, b in L.walls):
                    line.append(("█", "#9a9a9a"))
                    continue
                line.append(_FLOOR.get(floor_colour(L, x, y).value, (" ", "")))
            grid.append(line)
        self._cache[(cols, rows)] = (grid, cell)
        return grid, cell

    def render(self) -> Text:
        if self.layout_ is None:
            return self._graph()
        cols, rows = max(10, self.size.width), max(4, self.size.height)
        grid, cell = self._background(cols, rows)
        state = self._state
        L = self.layout_
        bg: dict[tuple[int, int], str] = {}
        labels: dict[tuple[int, int], tuple[str, str]] = {}
        if state is not None:
            jobs = list(state.jobs)
            for res, holder in state.held.items():
                zone = L.zones.get(res)
                agent = state.agents.get(holder)
                if zone is None or agent is None:
                    continue
                colour = job_colour(jobs, agent.job)
                for r in range(int((L.height_cm - zone[3]) / (cell * 2)), int((L.height_cm - zone[1]) / (cell * 2))):
                    for c in range(int(zone[0] / cell), min(cols, int(zone[2] / cell))):
                        bg[(r, c)] = colour
            robots = sorted(state.robots)
            for rid, robot in state.robots.items():
                if robot.pose is None:
                    continue
                x, y, h = robot.pose
                c, r = int(x / cell), int((L.height_cm - y) / (cell * 2))
                colour = robot_colour(robots, rid)
                text = f"{rid}{heading_arrow(h)}" + ("*" if robot.carrying else "")
                for i, ch in enumerate(text):
                    labels[(r, c + i)] = (ch, f"bold white on {colour}")
        out = Text(no_wrap=True, overflow="crop")
        for r, line in enumerate(grid):
            for c, (ch, colour) in enumerate(line):
                if (r, c) in labels:
                    glyph, label_style = labels[(r, c)]
                    out.append(glyph, Style.parse(label_style))
                    continue
                out.append(ch, Style(color=colour or None, bgcolor=_dim(bg[(r, c)]) if (r, c) in bg else None))
            if r + 1 < len(grid):
                out.append("\n")
        return out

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


def _dim(colour: str) -> str:
    """A dark shade of a job colour, so a held zone is tinted but the floor stays readable."""
    r, g, b = (int(colour[i:i + 2], 16) for i in (1, 3, 5))
    return f"#{r // 3:02x}{g // 3:02x}{b // 3:02x}"
