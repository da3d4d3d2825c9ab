"""Tables: robots (state, task, battery, pool), agents, jobs and resources."""

from __future__ import annotations

from typing import Any, Callable, Sequence

from rich.cells import cell_len
from rich.text import Text
from textual.widgets import DataTable, Static
from textual.widgets.data_table import ColumnKey

from teop_hw.fleet import hold_text
from teop_hw.site_api import RobotView, SiteState

from .colours import bar, job_colour

Row = tuple[str, Sequence[Any]]


def _width(value: Any) -> int:
    return value.cell_len if isinstance(value, Text) else cell_len("" if value is None else str(value))


class LiveTable(DataTable):
    """A DataTable refreshed from the state: rows are replaced in place, the cursor stays."""

    COLUMNS: tuple[str, ...] = ()

    def on_mount(self) -> None:
        self.cursor_type = "row"
        self.zebra_stripes = True
        for col in self.COLUMNS:
            self.add_column(col, key=col)

    def set_rows(self, rows: list[Row]) -> None:
        if len(self.ordered_columns) < len(self.COLUMNS):
            return  # not mounted yet (a refresh on a busy machine can come first): the next one fills it
        keys = [k for k, _ in rows]
        current = [str(r.value) for r in self.rows]
        if keys == current:
            resize = self._resized(rows)
            for key, cells in rows:
                for col, value in zip(self.COLUMNS, cells):
                    if self.get_cell(key, col) != value:
                        self.update_cell(key, col, value, update_width=col in resize)
            return
        selected = self.selected_key()
        self.clear()
        for key, cells in rows:
            self.add_row(*cells, key=key)
        if selected in keys:
            self.move_cursor(row=keys.index(selected), animate=False)

    def _resized(self, rows: list[Row]) -> set[str]:
        """The columns whose width these rows change (10/10 grows one, a job ending shrinks
        one): only their cells update the width, because a width update that may shrink
        re-measures every cell of the column, and tables refresh many times a second."""
        out = set()
        for i, col in enumerate(self.COLUMNS):
            column = self.columns.get(ColumnKey(col))
            need = max([cell_len(col), *(_width(cells[i]) for _, cells in rows if i < len(cells))])
            if column is None or need != column.content_width:
                out.add(col)
        return out

    def selected_key(self) -> str | None:
        if not self.row_count:
            return None
        try:
            return str(self.coordinate_to_cell_key(self.cursor_coordinate).row_key.value)
        except Exception:  # the cursor sits outside a table being rebuilt
            return None

    def refresh_from(self, state: SiteState, now: float) -> None:
        raise NotImplementedError


class RobotsTable(LiveTable):
    COLUMNS = ("robot", "state", "job", "task", "progress", "battery", "mV", "threshold", "driver", "link",
               "pool")

    def refresh_from(self, state: SiteState, now: float) -> None:
        jobs = list(state.jobs)
        rows: list[Row] = []
        for rid, r in sorted(state.robots.items()):
            progress = state.task_progress(r, now)
            prog = Text(bar(progress, 8) + f" {progress * 100:3.0f}%") if progress is not None else Text("")
            batt_frac = None
            if r.battery_mv is not None:
                lo = r.threshold_mv or 7000.0
                batt_frac = (r.battery_mv - lo * 0.9) / max(1.0, 8400.0 - lo * 0.9)
            low = r.battery_mv is not None and r.threshold_mv is not None and r.battery_mv < r.threshold_mv
            batt = Text(bar(batt_frac, 8), style="red" if low else "green") if batt_frac is not None else Text("—")
            pool = pool_text(r, state.holds.get(rid) or [])
            task = Text(r.task or "", style=job_colour(jobs, r.task_job or "") if r.task else "")
            rows.append((rid, (
                Text(rid, style="bold"), r.state, r.job or "", task, prog, batt,
                f"{r.battery_mv:.0f}" if r.battery_mv is not None else "—",
                f"{r.threshold_mv:.0f}" if r.threshold_mv else "—",
                r.driver, Text(r.link or ("up" if r.host_up else "—"), style="red" if r.link == "lost" else ""),
                Text(pool, style="green" if pool == "in" else "red" if pool.startswith("held") else "yellow"))))
        self.set_rows(rows)


def pool_text(r: RobotView, holds: Sequence[dict[str, Any]]) -> str:
    """In the pool, or out and why: held (lost during / failed a task), lost, drained, battery."""
    if holds:
        h = holds[-1]
        task = f" {h['task']}" if h.get("task") else ""
        return f"held: lost during{task or ' a task'}" if h.get("cause") == "lost" else f"held: failed{task or ' task'}"
    if r.lost:
        return "out: lost"
    if r.in_pool:
        return "in"
    if r.left_reason:
        return f"out ({r.left_reason})"
    return "not started" if not r.host_up and r.deferred else "down" if not r.host_up else "out"


class AgentsTable(LiveTable):
    COLUMNS = ("agent", "kind", "at", "where", "carries", "resources", "hops", "epoch")

    def refresh_from(self, state: SiteState, now: float) -> None:
        rows: list[Row] = []
        for aid, a in state.agents.items():
            where = "resident" if a.resident else "home" if a.at == "jdist" and a.hops else "roaming"
            rows.append((aid, (aid, a.kind, a.at, where, " ".join(a.tasks), " ".join(a.resources),
                               str(a.hops), str(a.epoch))))
        self.set_rows(rows)


class JobsTable(LiveTable):
    COLUMNS = ("job", "status", "progress", "done", "running", "sequences", "reason")

    def refresh_from(self, state: SiteState, now: float) -> None:
        jobs = list(state.jobs)
        rows: list[Row] = []
        styles = {"done": "green", "failed": "red", "running": "yellow", "queued": "dim"}
        for jid, j in state.jobs.items():
            rows.append((jid, (
                Text(jid, style=job_colour(jobs, jid)), Text(j.status, style=styles.get(j.status, "")),
                Text(bar(j.progress, 10) + f" {j.progress * 100:3.0f}%"),
                f"{len(j.done)}/{len(set(j.tasks) - set(j.skipped))}", " ".join(j.running),
                " | ".join(" ".join(s) for s in j.sequences), j.reason)))
        self.set_rows(rows)


class ResourcesTable(LiveTable):
    COLUMNS = ("resource", "held by", "job", "robot")

    def __init__(self, resources: Sequence[str], **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.resources = list(resources)

    def refresh_from(self, state: SiteState, now: float) -> None:
        rows: list[Row] = []
        held_by = {str(z): (robot, h) for robot, hs in state.holds.items() for h in hs for z in h.get("resources") or []}
        for res in sorted(set(self.resources) | set(state.held)):
            holder = state.held.get(res)
            agent = state.agents.get(holder or "")
            robot: str | Text = agent.at if agent is not None and agent.resident else ""
            job = agent.job if agent else ""
            if res in held_by:  # out of service there: who, and why
                rid, h = held_by[res]
                robot = Text(f"{rid} ({pool_text(state.robot(rid), [h]).removeprefix('held: ')})", style="bold red")
                job = str(h.get("job") or job)
            rows.append((res, (res, holder or Text("free", style="green"), job, robot)))
        self.set_rows(rows)


class HoldsNote(Static):
    """Each robot held out of service: what it holds, where it was, since when, and the
    complete command that clears it (hidden while nothing is held)."""

    def __init__(self, command: Callable[[str], str] | None = None, **kwargs: Any) -> None:
        super().__init__("", **kwargs)
        self.command = command
        self._shown = ""
        self.display = False

    def refresh_from(self, state: SiteState, now: float) -> None:
        lines = [hold_text(robot, h, self.command, now=now) + ("; or select it and press x" if self.command else "")
                 for robot, hs in sorted(state.holds.items()) for h in hs]
        text = "\n".join(lines)
        if text != self._shown:
            self._shown = text
            self.update(Text(text, style="bold red"))
            self.display = bool(text)
