"""The main console: the floor, robots, Gantt chart and agents at a glance; jobs, resources
and the event log on their own tabs. Narrow terminals get the same tabs, fewer panes."""

from __future__ import annotations

from typing import Any, Callable

from textual import on
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.content import Content
from textual.screen import Screen
from textual.widget import Widget
from textual.widgets import Footer, Header, Input, Label, TabbedContent, TabPane

from teop_hw.model import Site
from teop_hw.site_api import SiteState

from ..widgets import AgentsTable, EventLogView, FloorMap, GanttChart, HoldsNote, JobsTable, ResourcesTable, RobotsTable


class StatusLine(Widget):
    """One line: mode, site time, jobs, hops, paused, last edit."""

    DEFAULT_CSS = """
    StatusLine { height: 1; }
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._text = Content("")

    def render(self) -> Content:
        return self._text

    def refresh_from(self, state: SiteState, now: float, mode: str) -> None:
        done, failed, total = state.job_counts()
        t = now - state.t0 if state.t0 else 0.0
        parts = [f"[b]{state.name}[/b] ({mode})", f"t {t:6.1f}s"]
        if state.sim_time_s is not None:
            parts.append(f"sim {state.sim_time_s:6.1f}s")
        parts += [f"jobs {done}/{total} done" + (f", [red]{failed} failed[/red]" if failed else ""),
                  f"agents {len(state.agents)} out, {state.agents_returned} back", f"hops {state.hops}",
                  f"stdb v{state.stdb_version}"]
        if state.items_packed is not None:
            parts.append(f"packed {state.items_packed}")
        if state.paused:
            parts.append("[b yellow]PAUSED[/b yellow]")
        if state.edits:
            parts.append(f"last edit {state.edits[-1]}")
        text = Content.from_markup(" · ".join(parts))
        if text.plain != self._text.plain:
            self._text = text
            self.refresh()  # one line, fixed height: a repaint, never a new layout


FLOOR_LEGEND = ("· line   ▒ marker (its colour)   █ wall   R1↑ robot, heading   * carrying an item   "
                "tinted: a zone held (its job's colour)")
STATE_LEGEND = "state: S1* free, waiting for an agent · S^T2 serving task T2 (its agent is on board)"


class MainScreen(Screen):
    HORIZONTAL_BREAKPOINTS = [(0, "-narrow"), (120, "-wide")]
    AUTO_FOCUS = "#robots"  # arrow keys pick a robot from the first key, no Tab needed first

    def __init__(self, site: Site, clear_command: Callable[[str], str] | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.site = site
        self.clear_command = clear_command  # robot -> the shell command that clears it (live sites)

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        yield StatusLine(id="status")
        with TabbedContent(id="tabs", initial="overview"):
            with TabPane("Overview", id="overview"):
                with Horizontal(id="top"):
                    with Vertical(id="floor-pane", classes="pane"):
                        yield Label("Floor", classes="pane-title")
                        yield FloorMap(self.site, id="floor")
                        if self.site.world is not None:
                            yield Label(FLOOR_LEGEND, classes="legend", id="floor-legend")
                    with Vertical(id="robots-pane", classes="pane"):
                        yield Label("Robots", classes="pane-title")
                        yield RobotsTable(id="robots")
                        yield Label(STATE_LEGEND, classes="legend", id="state-legend")
                        yield HoldsNote(self.clear_command, id="holds")
                        yield Label("Agents", classes="pane-title", id="agents-title")
                        yield AgentsTable(id="agents")
                with VerticalScroll(id="gantt-pane", classes="pane"):
                    yield Label("Gantt", classes="pane-title")
                    yield GanttChart(id="gantt")
            with TabPane("Jobs", id="jobs-tab"):
                yield JobsTable(id="jobs")
            with TabPane("Resources", id="resources-tab"):
                yield ResourcesTable(list(self.site.resources), id="resources")
                yield HoldsNote(self.clear_command, id="holds-full")
            with TabPane("Agents", id="agents-tab"):
                yield AgentsTable(id="agents-full")
            with TabPane("Floor", id="floor-tab"):
                yield FloorMap(self.site, id="floor-full")
                if self.site.world is not None:
                    yield Label(FLOOR_LEGEND, classes="legend")
            with TabPane("Events", id="events-tab"):
                yield Input(placeholder="filter: words, or kind:task_start robot:R2 job:order-1 (hops hidden "
                                        "unless asked: kind:agent_hop)", id="filter")
                yield EventLogView(id="events")
        yield Footer()

    @on(Input.Changed, "#filter")
    def _filter(self, event: Input.Changed) -> None:
        self.app.refilter_events(event.value)  # type: ignore[attr-defined]
