"""The operator console: a Textual app over one :class:`~teop_hw.site_api.SiteControl`.

It only talks to the facade (actions) and to the facade's event stream (what it shows), so
it works the same on a site run in this process, attached to one on other PCs, or on a
finished log (read-only)."""

from __future__ import annotations

import time
import tomllib
from collections import deque
from typing import Any, Awaitable, Callable, Iterable

from textual import events, work
from textual._time import get_time
from textual.app import App, SystemCommand
from textual.binding import Binding
from textual.css.query import NoMatches
from textual.screen import Screen
from textual.widgets import Input, TabbedContent

from teop_hw.errors import TeopError
from teop_hw.fleet import hold_text
from teop_hw.sequence import Edit
from teop_hw.site_api import ControlError, Record, SiteControl, SiteState

from .screens import ConfirmScreen, EditScreen, FieldsScreen, MainScreen, SubmitScreen
from .screens.forms import Attempt, Field, FieldError
from .screens.main import StatusLine
from .widgets import EventLogView, GanttChart, HoldsNote, JobsTable, RobotsTable
from .widgets.tables import LiveTable

REFRESH_S = 0.25
TABS = ("overview", "jobs-tab", "resources-tab", "agents-tab", "floor-tab", "events-tab")


class TeopApp(App[None]):
    CSS_PATH = "teop.tcss"
    TITLE = "teop operator console"
    ENABLE_COMMAND_PALETTE = True

    BINDINGS = [
        Binding("s", "submit", "Submit"),
        Binding("e", "edit", "Edit"),
        Binding("d", "drain", "Drain"),
        Binding("r", "resume", "Resume"),
        Binding("x", "clear_robot", "Clear", show=False),
        Binding("b", "threshold", "Battery"),
        Binding("j", "start_robot", "Join"),
        Binding("c", "cancel_job", "Cancel"),
        Binding("p", "toggle_pause", "Pause"),
        Binding("g", "gantt_rows", "Gantt rows"),
        Binding("slash", "filter", "Filter"),
        Binding("q", "quit", "Quit"),
        Binding("escape", "leave_input", "Back", show=False),
        *[Binding(str(i + 1), f"tab('{tab}')", tab.removesuffix("-tab"), show=False) for i, tab in enumerate(TABS)],
    ]

    def __init__(self, control: SiteControl, *, frozen_clock: bool | None = None) -> None:
        super().__init__()
        self.control = control
        self.site = control.site
        self.sub = control.events.subscribe()
        self.state: SiteState = self.sub.snapshot
        self.frozen_clock = control.read_only if frozen_clock is None else frozen_clock
        self._new: list[Record] = list(self.state.events)
        self._all_done_told = False
        self._ticks = 0
        self.outcomes: list[tuple[str, bool]] = []  # (message, ok) of every action, newest last
        self.key_latency_ms: deque[float] = deque(maxlen=500)
        self.sub_title = f"{self.site.name} · {control.mode}" + (
            f" · zenoh {', '.join(control.endpoints)}" if control.endpoints else "")  # for teop fleet --connect

    # -- life cycle -------------------------------------------------------------------------------------
    def on_mount(self) -> None:
        self.push_screen(MainScreen(self.site, None if self.control.read_only else self.control.clear_command))
        self._follow()
        self.set_interval(REFRESH_S, self.refresh_views)
        self.call_after_refresh(self.refresh_views)

    @work(exclusive=True, group="stream")
    async def _follow(self) -> None:
        """Fold the site's records into our copy of the state as they come."""
        async for rec in self.sub:
            self.state.apply(rec)
            self._new.append(rec)

    def on_unmount(self) -> None:
        self.sub.close()

    async def on_event(self, event: events.Event) -> None:
        if isinstance(event, events.Key) and not event.is_forwarded:
            made = event.time  # when the driver read the key
            self.call_after_refresh(lambda: self.key_latency_ms.append((get_time() - made) * 1000.0))
        await super().on_event(event)

    def latency_report(self) -> str:
        """Key read -> screen repainted, over the last keys (the "Key latency" command)."""
        lat = sorted(self.key_latency_ms)
        if not lat:
            return "no keys yet"
        return (f"{len(lat)} keys: median {lat[len(lat) // 2]:.0f} ms, p90 {lat[int(len(lat) * 0.9)]:.0f} ms, "
                f"max {lat[-1]:.0f} ms (key read to screen repainted)")

    def now(self) -> float:
        return self.state.last_ts if self.frozen_clock else time.time()

    def refresh_views(self) -> None:
        screen = self.screen if isinstance(self.screen, MainScreen) else self._main()
        if screen is None:
            return
        now, state = self.now(), self.state
        try:
            status = screen.query_one(StatusLine)
        except NoMatches:  # the screen is still being built, or already torn down
            return
        status.refresh_from(state, now, self.control.mode)
        self._ticks += 1
        for widget in screen.query("RobotsTable, AgentsTable, JobsTable, ResourcesTable, GanttChart, FloorMap, HoldsNote"):
            # Hidden tables are kept nearly current (every 2 s) so that showing a tab is only a paint.
            hidden_table = (isinstance(widget, LiveTable) and self._ticks % 8 == 0) or isinstance(widget, HoldsNote)
            if widget.parent is not None and (_shown(widget) or hidden_table):
                widget.refresh_from(state, now)  # type: ignore[attr-defined]
        if self._new:
            new, self._new = self._new, []
            screen.query_one(EventLogView).show(new, state.t0)
        jobs = state.jobs.values()
        if jobs and not self._all_done_told and all(j.status in ("done", "failed") for j in jobs):
            self._all_done_told = True
            _done, failed, total = state.job_counts()
            self.notify(f"all {total} jobs finished ({failed} failed); q quits", title="site idle")

    def _main(self) -> MainScreen | None:
        for screen in self.screen_stack:
            if isinstance(screen, MainScreen):
                return screen
        return None

    def refilter_events(self, flt: str) -> None:
        main = self._main()
        if main is not None:
            main.query_one(EventLogView).refilter(flt, list(self.state.events), self.state.t0)

    # -- what is selected --------------------------------------------------------------------------------
    def selected_robot(self) -> str:
        main = self._main()
        key = main.query_one("#robots", RobotsTable).selected_key() if main else None
        return key or (sorted(self.state.robots)[0] if self.state.robots else "")

    def selected_job(self) -> str:
        main = self._main()
        key = main.query_one("#jobs", JobsTable).selected_key() if main else None
        if key and self.state.jobs.get(key) and self.state.jobs[key].status in ("queued", "running"):
            return key
        running = [j.id for j in self.state.jobs.values() if j.status in ("queued", "running")]
        return running[0] if running else (key or next(reversed(self.state.jobs), ""))

    # -- carrying out an action ----------------------------------------------------------------------------
    def _act(self, what: str, call: Callable[[], Awaitable[str]]) -> None:
        self._run_action(what, call)

    @work(group="control")
    async def _run_action(self, what: str, call: Callable[[], Awaitable[str]]) -> None:
        try:
            message = await call()
        except ControlError as exc:
            self.outcomes.append((str(exc), False))
            self.notify(str(exc), title=f"{what} refused", severity="error", timeout=8)
            return
        except TeopError as exc:  # anything else the site said no to, still one line
            self.outcomes.append((str(exc), False))
            self.notify(str(exc), title=f"{what} failed", severity="error", timeout=8)
            return
        self.outcomes.append((message, True))
        self.notify(message, title=what)

    def _confirm(self, question: str, then: Callable[[], None]) -> None:
        self.push_screen(ConfirmScreen(question), lambda yes: then() if yes else None)

    # -- actions -------------------------------------------------------------------------------------------
    def _attempt(self, what: str, call: Callable[[dict[str, str]], Awaitable[str]]) -> Attempt:
        """A form's attempt: the outcome noted and notified; a refusal handed back to the form."""

        async def attempt(values: dict[str, str]) -> Exception | None:
            try:
                message = await call(values)
            except TeopError as exc:  # ControlError or anything else the site said no to, one line
                self.outcomes.append((str(exc), False))
                self.notify(str(exc), title=f"{what} refused", severity="error", timeout=8)
                return exc
            self.outcomes.append((message, True))
            self.notify(message, title=what)
            return None

        return attempt

    def action_submit(self) -> None:
        async def submit(values: dict[str, str]) -> str:
            if values.get("file"):
                return f"accepted: {', '.join(await self.control.submit_file(values['file']))}"
            return f"accepted: {', '.join(await self.control.submit([job_table(values)]))}"

        self.push_screen(SubmitScreen(sorted(self.site.tasks), attempt=self._attempt("submit", submit)))

    def action_edit(self) -> None:
        async def apply(values: dict[str, str]) -> str:
            edit = edit_from_form(values)
            version = await self.control.edit(edit)
            return f"{edit.describe()}: sequence version {version}"

        self.push_screen(EditScreen(sorted(self.site.tasks), sorted(self.site.resources),
                                    attempt=self._attempt("edit", apply)))

    def action_drain(self) -> None:
        robot = self.selected_robot()
        self._confirm(f"Drain {robot}? It finishes the job it is booked for, parks and leaves the pool.",
                      lambda: self._act("drain", lambda: self.control.drain(robot)))

    def action_resume(self) -> None:
        robot = self.selected_robot()
        self._act("resume", lambda: self.control.resume(robot))

    def action_clear_robot(self) -> None:
        robot = self.selected_robot()
        held = self.state.holds.get(robot) or []
        what = f" ({hold_text(robot, held[-1], hint=False)})" if held else ""
        self._confirm(f"Clear {robot}{what}? Its zone is given to the next robot: only once {robot} is out of it "
                      "and safe. It then rejoins the pool and its held task's job fails (to re-run the task "
                      f"instead: {self.control.clear_command(robot)} --then rerun or --then restart).",
                      lambda: self._act("clear", lambda: self.control.clear(robot)))

    def action_threshold(self) -> None:
        robot = self.selected_robot()
        current = self.state.robots.get(robot)
        mv = f"{current.threshold_mv:.0f}" if current and current.threshold_mv else ""

        async def apply(values: dict[str, str]) -> str:
            try:
                mv = float(values["mv"])
            except ValueError:
                raise FieldError("threshold", "mv", f"{values['mv']!r} is not a number of mV") from None
            return await self.control.set_threshold(values["robot"], mv)

        self.push_screen(FieldsScreen("Battery threshold", [Field("robot", "Robot", robot),
                                                            Field("mv", "Threshold (mV)", mv, "e.g. 7400")],
                                      ok="Set", help="below it a robot starts no new job",
                                      attempt=self._attempt("threshold", apply)))

    def action_start_robot(self) -> None:
        waiting = [r.id for r in self.state.robots.values() if not r.host_up]
        robot = waiting[0] if waiting else self.selected_robot()
        self.push_screen(FieldsScreen("Start a robot's host (a robot joining)", [Field("robot", "Robot", robot)],
                                      ok="Start", attempt=self._attempt(
                                          "start", lambda values: self.control.start_host(values["robot"]))))

    def action_cancel_job(self) -> None:
        self.push_screen(FieldsScreen("Cancel a job", [Field("job", "Job", self.selected_job())], ok="Cancel job"),
                         self._cancel_form)

    def _cancel_form(self, values: dict[str, str] | None) -> None:
        if not values:
            return
        job = values["job"]
        self._confirm(f"Cancel job {job}? Its robots stop working for it and its agents are recalled.",
                      lambda: self._act("cancel", lambda: self.control.cancel(job)))

    def action_toggle_pause(self) -> None:
        if self.state.paused:
            self._act("resume distributor", self.control.unpause)
        else:
            self._act("pause distributor", self.control.pause)

    def action_gantt_rows(self) -> None:
        main = self._main()
        for gantt in main.query(GanttChart) if main is not None else []:  # none while the screen closes
            gantt.by = "job" if gantt.by == "robot" else "robot"
            self.refresh_views()

    def action_filter(self) -> None:
        self.action_tab("events-tab")
        main = self._main()
        if main is not None:
            main.query_one("#filter", Input).focus()

    def action_leave_input(self) -> None:
        """Escape from the filter: keys are actions again (the filter stays applied)."""
        if isinstance(self.focused, Input):
            self.set_focus(None)

    def action_tab(self, tab: str) -> None:
        main = self._main()
        if main is not None:
            main.query_one(TabbedContent).active = tab
            tables = main.query_one(f"#{tab}").query(LiveTable)
            if tables and self.focused is not tables.first():  # arrow keys move in the tab's table at once
                tables.first().focus()
            self.call_after_refresh(self.refresh_views)

    def get_system_commands(self, screen: Screen) -> Iterable[SystemCommand]:
        yield from super().get_system_commands(screen)
        for name, help_, action in [
            ("Submit jobs", "a job from a form, or a jobs file (s)", self.action_submit),
            ("Edit the task sequence", "insert, delete, move or replace a task on the fly (e)", self.action_edit),
            ("Drain robot", "the selected robot leaves the pool after its job (d)", self.action_drain),
            ("Resume robot", "the selected robot comes back into the pool (r)", self.action_resume),
            ("Clear robot", "release what the selected robot holds after a failed task; it rejoins (x)",
             self.action_clear_robot),
            ("Battery threshold", "set a robot's battery threshold in mV (b)", self.action_threshold),
            ("Start robot host", "a robot joins: start its host (j)", self.action_start_robot),
            ("Cancel job", "give up on a job, its agents are recalled (c)", self.action_cancel_job),
            ("Pause / resume distributor", "stop or restart releasing agents (p)", self.action_toggle_pause),
            ("Gantt rows", "a row per robot or per job (g)", self.action_gantt_rows),
            ("Filter events", "show only matching event-log records (/)", self.action_filter),
            ("Key latency", "how fast the console answers keys", lambda: self.notify(self.latency_report())),
        ]:
            yield SystemCommand(name, help_, action)


def _shown(widget: Any) -> bool:
    """In the active tab (widgets on hidden tabs are not redrawn)."""
    node = widget
    while node is not None:
        if not getattr(node, "display", True):
            return False
        node = node.parent
    return True


def job_table(values: dict[str, str]) -> Record:
    """The ``[[jobs]]`` table the submit form describes."""
    jid = values.get("id", "").strip()
    if not jid:
        raise FieldError("submit", "id", "give the job an id")
    seqs = [s.replace(",", " ").split() for s in values.get("sequences", "").split("|")]
    seqs = [s for s in seqs if s]
    if not seqs:
        raise FieldError("submit", "sequences", "give at least one sequence of task ids")
    table: Record = {"id": jid, "sequences": seqs}
    count = values.get("count", "1").strip() or "1"
    if not count.isdigit() or int(count) < 1:
        raise FieldError("submit", "count", f"count {count!r} is not a whole number >= 1")
    if int(count) > 1:
        table["count"] = int(count)
    return table


def edit_from_form(values: dict[str, str]) -> Edit:
    """The :class:`Edit` the edit form describes (malformed fields are one-line refusals)."""
    kind, task = values.get("kind", ""), values.get("task", "").strip()
    if not task:
        raise FieldError(kind or "edit", "task", "name the task")
    program = None
    if values.get("program"):
        try:
            program = tuple(tomllib.loads(f"program = {values['program']}")["program"])
        except tomllib.TOMLDecodeError as exc:
            raise FieldError(f"{kind} {task}", "program", f"program: not a TOML array: {exc}") from None
    resources = tuple(r.strip() for r in values.get("resources", "").split(",") if r.strip()) or None
    duration = None
    if values.get("duration"):
        try:
            duration = float(values["duration"])
        except ValueError:
            raise FieldError(f"{kind} {task}", "duration", f"duration {values['duration']!r} is not a number") from None
    return Edit(kind, task, values.get("after") or None, program, resources, duration)
