"""The console's papercuts a new operator found (issue 22, item 5), each driven with Pilot on a
real embedded site: what the operator types stays, refusals point at the right field, and what
the screen shows is whole (read back from the widgets' rendered lines)."""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Callable

from textual.geometry import Region
from textual.widget import Widget
from textual.widgets import Button, Header, Input, Label

from teop_hw.config import load_site
from teop_hw.site_api import open_embedded
from tests.conftest import chain_site
from tui.app import TeopApp
from tui.screens import ConfirmScreen, EditScreen, FieldsScreen, SubmitScreen
from tui.widgets import JobsTable
from tui.widgets.log import format_record

ROOT = Path(__file__).resolve().parent.parent
SIZE = (140, 44)


async def until(pilot, cond: Callable[[], bool], timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            return False
        await pilot.pause(0.05)
    return True


def shown(widget: Widget) -> str:
    """The text a widget draws on the screen now (its rendered lines)."""
    w, h = widget.size
    return "\n".join(strip.text for strip in widget.render_lines(Region(0, 0, w, h)))


def flat(text: str) -> str:
    return re.sub(r"\s+", " ", text).strip()


async def test_a_refused_submit_keeps_the_form_with_the_reason_beside_the_field(tmp_path) -> None:
    site = chain_site(robots=2, jobs=0, tasks=3, seconds=0.05)
    async with open_embedded(site, events_path=tmp_path / "e.jsonl") as (control, _run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.press("s")
            assert await until(pilot, lambda: isinstance(app.screen, SubmitScreen))
            form = app.screen
            assert isinstance(form, SubmitScreen)
            # A placeholder that reads as an example, not as a value already filled in.
            assert form.query_one("#field-sequences", Input).placeholder.startswith("e.g. ")
            await pilot.press(*"rush", "tab", *"T1 T9")  # T9 is no task of this site
            await pilot.press("enter")
            assert await until(pilot, lambda: len(app.outcomes) == 1)
            assert not app.outcomes[-1][1]
            await pilot.pause(0.1)
            assert app.screen is form, "the refused form closed"
            assert form.values()["id"] == "rush" and form.values()["sequences"] == "T1 T9"
            errors = form.errors()
            assert list(errors) == ["sequences"] and "T9" in errors["sequences"], errors
            assert shown(form.query_one("#error-sequences", Label)).strip().startswith("refused:")
            # Mended in place, the same form is accepted and closes.
            form.query_one("#field-sequences", Input).value = "T1 T2"
            await pilot.press("enter")
            assert await until(pilot, lambda: len(app.outcomes) == 2)
            assert app.outcomes[-1] == ("accepted: rush", True)
            assert await until(pilot, lambda: not isinstance(app.screen, SubmitScreen))
            # A form-side refusal names its own field: an empty id is the id's fault.
            await pilot.press("s")
            assert await until(pilot, lambda: isinstance(app.screen, SubmitScreen))
            app.screen.query_one("#field-sequences", Input).value = "T1"
            await pilot.press("enter")
            assert await until(pilot, lambda: len(app.outcomes) == 3)
            await pilot.pause(0.1)
            assert list(app.screen.errors()) == ["id"]  # type: ignore[attr-defined]


async def test_fast_typing_across_fields_loses_no_key(tmp_path) -> None:
    site = chain_site(robots=2, jobs=0, tasks=3, seconds=0.05)
    async with open_embedded(site, events_path=tmp_path / "e.jsonl") as (control, _run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            # No pause at all: the dialog opens while the keys are already coming.
            await pilot.press("s", *"fast-1", "tab", *"T1 T2 T3", "tab", "backspace", "2", "enter")
            assert await until(pilot, lambda: app.outcomes != [])
            assert app.outcomes[-1] == ("accepted: fast-1-1, fast-1-2", True), app.outcomes
            assert await until(pilot, lambda: "fast-1-2" in app.state.jobs)
            assert app.state.jobs["fast-1-2"].sequences == [["T1", "T2", "T3"]]


async def test_the_screen_shows_whole_words_legends_and_where_to_connect(tmp_path) -> None:
    site = chain_site(robots=3, jobs=1, tasks=10, seconds=0.02)
    async with open_embedded(site, events_path=tmp_path / "e.jsonl") as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            # Arrow keys move in the robots table from the first key, no Tab first.
            await pilot.pause(0.3)
            await pilot.press("down")
            assert app.selected_robot() == "R2"
            # Where `teop fleet --connect` attaches: the run's endpoint in the header.
            assert run.endpoint in app.sub_title
            assert run.endpoint in shown(app.screen.query_one(Header).query_one("HeaderTitle"))
            # The robot states are explained beside the table.
            assert "S1* free" in shown(app.screen.query_one("#state-legend", Label))
            assert "S^T2 serving task T2" in shown(app.screen.query_one("#state-legend", Label))
            # A job of 10 tasks reads 10/10 when done, not "10/1".
            assert await until(pilot, lambda: app.state.jobs.get("J1") is not None
                               and app.state.jobs["J1"].status == "done", timeout=60)
            await pilot.press("2")
            await pilot.pause(0.6)
            assert "10/10" in shown(app.screen.query_one("#jobs", JobsTable))
            await pilot.press("1")
            assert app.focused is app.screen.query_one("#robots")  # back on the overview: arrows pick a robot
            await pilot.press("up")
            assert app.selected_robot() == "R1"
            # A confirmation is shown whole, however long.
            await pilot.press("d")
            assert await until(pilot, lambda: isinstance(app.screen, ConfirmScreen))
            question = app.screen.query_one(".dialog-title", Label)
            await pilot.pause(0.1)
            assert flat(app.screen.question) in flat(shown(question)), shown(question)  # type: ignore[attr-defined]
            await pilot.press("n")
            # Cancel job: the form's own buttons do not both say "Cancel".
            await pilot.press("c")
            assert await until(pilot, lambda: isinstance(app.screen, FieldsScreen))
            labels = [str(b.label) for b in app.screen.query(Button)]
            assert labels == ["Cancel job", "Back (Esc)"], labels
            await pilot.press("escape")
    # Event fields never run into the kind, even the longest kinds.
    line = format_record({"ts": 1.0, "kind": "resource_released", "agent": "a1", "resource": "psi1"}, 0.0).plain
    assert "resource_released agent=a1 resource=psi1" in line, line


async def test_the_floor_has_a_legend_and_the_edit_example_is_a_real_resource(tmp_path) -> None:
    site = load_site(ROOT / "configs" / "demo.toml")
    form = EditScreen(sorted(site.tasks), sorted(site.resources))
    resources = next(f for f in form.fields if f.name == "resources")
    assert resources.placeholder.removeprefix("e.g. ") in site.resources, resources.placeholder
    async with open_embedded(site, events_path=tmp_path / "e.jsonl", submit_site_jobs=False) as (control, _run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            assert await until(pilot, lambda: bool(app.screen.query("#floor-legend")))
            legend = flat(shown(app.screen.query_one("#floor-legend", Label)))
            for words in ("· line", "█ wall", "R1↑ robot, heading", "* carrying an item", "zone held"):
                assert words in legend, legend
            await pilot.press("e")
            assert await until(pilot, lambda: isinstance(app.screen, EditScreen))
            placeholder = app.screen.query_one("#field-resources", Input).placeholder
            assert placeholder.removeprefix("e.g. ") in site.resources
