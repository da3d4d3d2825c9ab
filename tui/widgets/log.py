"""The event log with a filter (a word, or ``kind:task_start``, ``robot:R2``, ``job:order-1``)."""

from __future__ import annotations

from typing import Any, Iterable

from rich.text import Text
from textual.widgets import RichLog

from teop_hw import event_catalogue as ev
from teop_hw.site_api import LIVE_KINDS, Record

_SKIP = ("ts", "kind", "_line")
_KIND_STYLE = {ev.TASK_START: "cyan", ev.TASK_END: "green", ev.JOB_DONE: "bold green", ev.JOB_FAILED: "bold red",
               ev.ROBOT_LEFT: "yellow", ev.ROBOT_JOINED: "green", ev.SEQUENCE_EDIT: "magenta",
               ev.AGENT_REJECTED: "red", ev.HOST_ERROR: "bold red", ev.SCRIPT_ERROR: "red"}


def matches(rec: Record, flt: str) -> bool:
    flt = flt.strip()
    if not flt:
        return rec.get("kind") != ev.AGENT_HOP  # hops drown everything else unless asked for
    for term in flt.split():
        key, sep, value = term.partition(":")
        if sep:
            if str(rec.get(key, "")) != value:
                return False
        elif term.lower() not in " ".join(f"{k}={v}" for k, v in rec.items()).lower():
            return False
    return True


def format_record(rec: Record, t0: float | None) -> Text:
    ts = float(rec.get("ts", 0.0) or 0.0)
    kind = str(rec.get("kind", ""))
    line = Text(no_wrap=True, overflow="ellipsis")
    line.append(f"{ts - (t0 or ts):8.2f}s ", "dim")
    line.append(f"{kind:<17} ", _KIND_STYLE.get(kind, ""))  # a space even after the longest kinds
    line.append(" ".join(f"{k}={_short(v)}" for k, v in rec.items() if k not in _SKIP))
    return line


def _short(value: Any) -> str:
    if isinstance(value, list):
        return ",".join(map(str, value))
    return str(value)


class EventLogView(RichLog):
    DEFAULT_CSS = """
    EventLogView { height: 1fr; }
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(max_lines=1000, wrap=False, markup=False, auto_scroll=True, **kwargs)
        self.filter = ""
        self.shown = 0

    def show(self, records: Iterable[Record], t0: float | None) -> None:
        for rec in records:
            if rec.get("kind") in LIVE_KINDS or not matches(rec, self.filter):
                continue
            self.write(format_record(rec, t0))
            self.shown += 1

    def refilter(self, flt: str, records: Iterable[Record], t0: float | None) -> None:
        self.filter = flt
        self.clear()
        self.shown = 0
        self.show(records, t0)
