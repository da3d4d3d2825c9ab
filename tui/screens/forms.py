"""Modal forms for the operator's actions; each returns what was typed, or None if cancelled.

The forms only collect input: the site decides, and a refusal comes back as a notification.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from textual import on
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen
from textual.widgets import Button, Input, Label, Select


@dataclass(frozen=True)
class Field:
    name: str
    label: str
    value: str = ""
    placeholder: str = ""


class FieldsScreen(ModalScreen[dict[str, str] | None]):
    """A titled form of text fields; Enter (or OK) returns ``{name: text}``."""

    BINDINGS = [Binding("escape", "cancel", "Cancel")]

    def __init__(self, title: str, fields: list[Field], *, ok: str = "OK", help: str = "") -> None:
        super().__init__()
        self.title_ = title
        self.fields = fields
        self.ok = ok
        self.help = help

    def compose(self) -> ComposeResult:
        with Vertical(classes="dialog"):
            yield Label(self.title_, classes="dialog-title")
            if self.help:
                yield Label(self.help, classes="dialog-help")
            for f in self.fields:
                yield Label(f.label)
                yield Input(value=f.value, placeholder=f.placeholder, id=f"field-{f.name}")
            with Horizontal(classes="dialog-buttons"):
                yield Button(self.ok, variant="primary", id="ok")
                yield Button("Cancel", id="cancel")

    def values(self) -> dict[str, str]:
        return {f.name: self.query_one(f"#field-{f.name}", Input).value.strip() for f in self.fields}

    @on(Input.Submitted)
    @on(Button.Pressed, "#ok")
    def _ok(self, _event: Any) -> None:
        self.dismiss(self.values())

    @on(Button.Pressed, "#cancel")
    def action_cancel(self) -> None:
        self.dismiss(None)


class SubmitScreen(FieldsScreen):
    """A job from the form (its sequences), or every job of a jobs file."""

    def __init__(self, tasks: list[str]) -> None:
        super().__init__("Submit jobs", [
            Field("id", "Job id", placeholder="e.g. rush-1"),
            Field("sequences", "Sequences (task ids; '|' between independent sequences)",
                  placeholder="T1 T2 T3 T4 T5"),
            Field("count", "How many such jobs", "1"),
            Field("file", "…or a jobs file (its [[jobs]] tables)", placeholder="jobs.toml"),
        ], ok="Submit", help=f"tasks: {' '.join(tasks)}")


class EditScreen(FieldsScreen):
    """Insert, delete, move or replace a task on the fly."""

    def __init__(self, tasks: list[str]) -> None:
        super().__init__("Edit the task sequence (on the fly)", [
            Field("task", "Task", placeholder="T2A"),
            Field("after", "After (insert / move)", placeholder="T2"),
            Field("program", "Program (insert / replace), a TOML array", placeholder='[{op = "wait", seconds = 2}]'),
            Field("resources", "Resources (insert / replace), comma separated", placeholder="detour"),
            Field("duration", "Nominal duration s (insert / replace)", placeholder="5"),
        ], ok="Apply", help=f"tasks: {' '.join(tasks)}")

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
