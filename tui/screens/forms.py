"""Modal forms for the operator's actions; each returns what was typed, or None if cancelled.

The forms only collect input: the site decides. A form given an ``attempt`` stays open while
the site answers; a refusal is shown beside the field it is about, with what was typed kept.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Awaitable, Callable

from textual import on, work
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen
from textual.widgets import Button, Input, Label, Select

from teop_hw.site_api import ControlError

Attempt = Callable[[dict[str, str]], Awaitable[Exception | None]]


class FieldError(ControlError):
    """A refusal that is about one field of a form (the form shows it beside that field)."""

    def __init__(self, action: str, field: str, reason: str) -> None:
        super().__init__(action, reason)
        self.field = field


@dataclass(frozen=True)
class Field:
    name: str
    label: str
    value: str = ""
    placeholder: str = ""


def blamed_field(exc: Exception, values: dict[str, str]) -> str | None:
    """The field a refusal is about: the one it names, else the one whose typed text it quotes."""
    if isinstance(exc, FieldError):
        return exc.field
    quoted = set(re.findall(r"'([^']+)'|\"([^\"]+)\"", str(exc)))
    words = {w for pair in quoted for w in pair if w}
    for name, text in values.items():
        if text and (text in words or words & set(text.replace(",", " ").replace("|", " ").split())):
            return name
    for name, text in values.items():  # a path or a name the reason repeats unquoted
        if len(text) >= 3 and text in str(exc):
            return name
    return None


class FieldsScreen(ModalScreen[dict[str, str] | None]):
    """A titled form of text fields; Enter (or OK) returns ``{name: text}``."""

    BINDINGS = [Binding("escape", "cancel", "Back")]

    def __init__(self, title: str, fields: list[Field], *, ok: str = "OK", help: str = "",
                 attempt: Attempt | None = None) -> None:
        super().__init__()
        self.title_ = title
        self.fields = fields
        self.ok = ok
        self.help = help
        self.attempt = attempt  # asks the site; None when accepted (the form closes), else the refusal

    def compose(self) -> ComposeResult:
        with Vertical(classes="dialog"):
            yield Label(self.title_, classes="dialog-title")
            if self.help:
                yield Label(self.help, classes="dialog-help")
            for f in self.fields:
                yield Label(f.label)
                yield Input(value=f.value, placeholder=f.placeholder, id=f"field-{f.name}")
                yield Label("", id=f"error-{f.name}", classes="field-error")
            yield Label("", id="error-form", classes="field-error")
            with Horizontal(classes="dialog-buttons"):
                yield Button(self.ok, variant="primary", id="ok")
                yield Button("Back (Esc)", id="cancel")  # not "Cancel": a form may be "Cancel job"

    def values(self) -> dict[str, str]:
        return {f.name: self.query_one(f"#field-{f.name}", Input).value.strip() for f in self.fields}

    def errors(self) -> dict[str, str]:
        """What each error line says now (``form``: a refusal about no one field)."""
        return {str(w.id).removeprefix("error-"): str(w.render()) for w in self.query(".field-error")
                if w.display}

    @on(Input.Submitted)
    @on(Button.Pressed, "#ok")
    def _ok(self, _event: Any) -> None:
        if self.attempt is None:
            self.dismiss(self.values())
        else:
            self._try(self.values())

    @work(exclusive=True, group="form")
    async def _try(self, values: dict[str, str]) -> None:
        assert self.attempt is not None
        self.query_one("#ok", Button).disabled = True
        try:
            refused = await self.attempt(values)
        finally:
            self.query_one("#ok", Button).disabled = False
        if refused is None:
            self.dismiss(values)
            return
        for w in self.query(".field-error"):
            w.display = False
        blamed = blamed_field(refused, values)
        reason = refused.reason if isinstance(refused, ControlError) else str(refused)
        target = self.query_one(f"#error-{blamed}" if blamed else "#error-form", Label)
        target.update(f"refused: {reason}")
        target.display = True
        if blamed:
            self.query_one(f"#field-{blamed}", Input).focus()

    @on(Button.Pressed, "#cancel")
    def action_cancel(self) -> None:
        self.dismiss(None)


class SubmitScreen(FieldsScreen):
    """A job from the form (its sequences), or every job of a jobs file."""

    def __init__(self, tasks: list[str], attempt: Attempt | None = None) -> None:
        example = " ".join(tasks[:3])
        super().__init__("Submit jobs", [
            Field("id", "Job id", placeholder="e.g. rush-1"),
            # An "e.g." placeholder: a bare task list in grey read as a value already filled in.
            Field("sequences", "Sequences (task ids; '|' between independent sequences)",
                  placeholder=f"e.g. {example}" if example else ""),
            Field("count", "How many such jobs", "1"),
            Field("file", "…or a jobs file (its [[jobs]] tables)", placeholder="e.g. jobs.toml"),
        ], ok="Submit", help=f"tasks: {' '.join(tasks)}", attempt=attempt)


class EditScreen(FieldsScreen):
    """Insert, delete, move or replace a task on the fly."""

    def __init__(self, tasks: list[str], resources: list[str] | None = None, attempt: Attempt | None = None) -> None:
        res = list(resources or [])
        after = tasks[1] if len(tasks) > 1 else tasks[0] if tasks else ""
        super().__init__("Edit the task sequence (on the fly)", [
            Field("task", "Task", placeholder=f"e.g. {after}A" if after else ""),
            Field("after", "After (insert / move)", placeholder=f"e.g. {after}" if after else ""),
            Field("program", "Program (insert / replace), a TOML array",
                  placeholder='e.g. [{op = "wait", seconds = 2}]'),
            # The example names resources this site has (a made-up one is refused on Apply).
            Field("resources", "Resources (insert / replace), comma separated",
                  placeholder=f"e.g. {res[0]}" if res else ""),
            Field("duration", "Nominal duration s (insert / replace)", placeholder="e.g. 5"),
        ], ok="Apply", help=f"tasks: {' '.join(tasks)}" + (f"\nresources: {' '.join(res)}" if res else ""),
            attempt=attempt)

    def compose(self) -> ComposeResult:
        items = super().compose()
        first = True
        for widget in items:
            yield widget
            if first:  # the kind goes right under the title
                first = False
                yield Select([(k, k) for k in ("insert", "delete", "move", "replace")], value="insert",
                             allow_blank=False, id="field-kind")

    def values(self) -> dict[str, str]:
        out = super().values()
        out["kind"] = str(self.query_one("#field-kind", Select).value)
        return out


class ConfirmScreen(ModalScreen[bool]):
    """Yes / no for anything that stops a robot or a job."""

    BINDINGS = [Binding("y", "answer(True)", "Yes"), Binding("n,escape", "answer(False)", "No")]

    def __init__(self, question: str) -> None:
        super().__init__()
        self.question = question

    def compose(self) -> ComposeResult:
        with Vertical(classes="dialog"):
            yield Label(self.question, classes="dialog-title")
            with Horizontal(classes="dialog-buttons"):
                yield Button("Yes (y)", variant="warning", id="yes")
                yield Button("No (n)", id="no")

    def action_answer(self, answer: bool) -> None:
        self.dismiss(answer)

    @on(Button.Pressed)
    def _pressed(self, event: Button.Pressed) -> None:
        self.dismiss(event.button.id == "yes")
