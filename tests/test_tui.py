"""The operator console driven with Textual's Pilot on a real embedded site: every action
changes the site as it should, and a refused one shows its reason and changes nothing."""

from __future__ import annotations

import time
from typing import Callable

from textual.widgets import Input, Select

from teop_hw.site_api import open_embedded
from tests.conftest import chain_site, kinds
from tui.app import TeopApp
from tui.screens import ConfirmScreen, EditScreen, FieldsScreen, SubmitScreen
from tui.widgets import HoldsNote, ResourcesTable, RobotsTable

SIZE = (140, 44)


async def until(pilot, cond: Callable[[], bool], timeout: float = 15.0) -> bool:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            return False
        await pilot.pause(0.05)
    return True


def _site(**kw):
    return chain_site(robots=3, jobs=2, tasks=3, seconds=0.05, **kw)


async def test_a_job_submitted_from_the_form_runs(tmp_path) -> None:
    async with open_embedded(_site(), events_path=tmp_path / "e.jsonl") as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.press("s")
            assert await until(pilot, lambda: isinstance(app.screen, SubmitScreen))
            await pilot.press(*"rush")
            app.screen.query_one("#field-sequences", Input).value = "T1 T2 T3"
            await pilot.press("enter")
            assert await until(pilot, lambda: app.outcomes != [])
            assert app.outcomes[-1] == ("accepted: rush", True)
            assert await until(pilot, lambda: app.state.jobs.get("rush") is not None
                               and app.state.jobs["rush"].status == "done")
            assert app.state.jobs["rush"].progress == 1.0
            await pilot.press("2")  # the jobs tab lists it
            assert "rush" in [str(r.value) for r in app.screen.query_one("#jobs").rows]
    assert "rush" in {r["job"] for r in kinds(run.log.records, "job_done")}


async def test_a_drained_robot_leaves_after_confirming_and_rejoins(tmp_path) -> None:
    async with open_embedded(_site(), events_path=tmp_path / "e.jsonl") as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            table = app.screen.query_one("#robots", RobotsTable)
            assert await until(pilot, lambda: table.row_count == 3)
            table.focus()
            await pilot.press("down")  # R2
            assert app.selected_robot() == "R2"
            await pilot.press("d")
            assert await until(pilot, lambda: isinstance(app.screen, ConfirmScreen))
            await pilot.press("n")  # a robot is stopped only on a yes
            await pilot.pause(0.3)
            assert app.state.robots["R2"].in_pool and not app.outcomes
            await pilot.press("d")
            assert await until(pilot, lambda: isinstance(app.screen, ConfirmScreen))
            await pilot.press("y")
            assert await until(pilot, lambda: not app.state.robots["R2"].in_pool)
            assert app.outcomes[-1][1]
            await pilot.press("r")
            assert await until(pilot, lambda: app.state.robots["R2"].in_pool)
    assert [r["robot"] for r in kinds(run.log.records, "robot_left")] == ["R2"]


async def test_an_edit_reaches_every_robot_and_a_bad_one_shows_its_reason(tmp_path) -> None:
    async with open_embedded(_site(), events_path=tmp_path / "e.jsonl") as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.press("e")
            assert await until(pilot, lambda: isinstance(app.screen, EditScreen))
            app.screen.query_one("#field-kind", Select).value = "delete"
            app.screen.query_one("#field-task", Input).focus()
            await pilot.press(*"nope", "enter")
            assert await until(pilot, lambda: app.outcomes != [])
            message, ok = app.outcomes[-1]
            assert not ok and "unknown task 'nope'" in message
            assert app.state.stdb_version == 0  # nothing changed
            assert any("nope" in n.message for n in app._notifications)
            assert isinstance(app.screen, EditScreen) and "nope" in app.screen.errors()["task"]  # kept open
            await pilot.press("escape")
            await pilot.press("e")
            assert await until(pilot, lambda: isinstance(app.screen, EditScreen))
            app.screen.query_one("#field-kind", Select).value = "move"
            app.screen.query_one("#field-task", Input).value = "T3"
            app.screen.query_one("#field-after", Input).value = "T1"
            app.screen.query_one("#field-after", Input).focus()
            await pilot.press("enter")
            assert await until(pilot, lambda: len(app.outcomes) == 2)
            assert app.outcomes[-1] == ("move T3 after T1: sequence version 1", True)
            assert await until(pilot, lambda: all(r.stdb_version == 1 for r in app.state.robots.values()))


async def test_threshold_for_an_unknown_robot_is_refused_and_pause_resumes(tmp_path) -> None:
    async with open_embedded(_site(), events_path=tmp_path / "e.jsonl") as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.press("b")
            assert await until(pilot, lambda: isinstance(app.screen, FieldsScreen))
            app.screen.query_one("#field-robot", Input).value = "R9"
            app.screen.query_one("#field-mv", Input).value = "7400"
            app.screen.query_one("#field-mv", Input).focus()
            await pilot.press("enter")
            assert await until(pilot, lambda: app.outcomes != [])
            assert app.outcomes[-1] == ("threshold: unknown robot 'R9' (robots: R1, R2, R3)", False)
            assert await until(pilot, lambda: "R9" in app.screen.errors().get("robot", ""))  # type: ignore[attr-defined]
            await pilot.press("escape")
            await pilot.press("b")
            assert await until(pilot, lambda: isinstance(app.screen, FieldsScreen))
            app.screen.query_one("#field-mv", Input).value = "7400"
            app.screen.query_one("#field-mv", Input).focus()
            await pilot.press("enter")
            assert await until(pilot, lambda: len(app.outcomes) == 2)
            assert app.outcomes[-1][1], app.outcomes[-1]
            await pilot.press("p")
            assert await until(pilot, lambda: app.state.paused)
            await pilot.press("p")
            assert await until(pilot, lambda: not app.state.paused)
    assert kinds(run.log.records, "distributor_paused") and kinds(run.log.records, "distributor_resumed")


async def test_every_action_is_in_the_command_palette(tmp_path) -> None:
    async with open_embedded(_site(), events_path=tmp_path / "e.jsonl") as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE):
            titles = {c.title for c in app.get_system_commands(app.screen)}
        keys = {b.key for b in app.BINDINGS if b.show}
    assert {"Submit jobs", "Edit the task sequence", "Drain robot", "Resume robot", "Clear robot",
            "Battery threshold", "Start robot host", "Cancel job", "Pause / resume distributor"} <= titles
    assert {"s", "e", "d", "r", "b", "j", "c", "p", "q"} <= keys


async def test_a_job_cancelled_after_confirming_fails_with_the_reason(tmp_path) -> None:
    site = chain_site(robots=2, jobs=1, tasks=3, seconds=4.0)  # still running when the loaded console confirms
    async with open_embedded(site, events_path=tmp_path / "e.jsonl") as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            assert await until(pilot, lambda: app.state.jobs.get("J1") is not None)
            await pilot.press("c")
            assert await until(pilot, lambda: isinstance(app.screen, FieldsScreen))
            assert app.screen.query_one("#field-job", Input).value == "J1"
            await pilot.press("enter")
            assert await until(pilot, lambda: isinstance(app.screen, ConfirmScreen))
            await pilot.press("y")
            assert await until(pilot, lambda: app.state.jobs["J1"].status == "failed")
            assert app.state.jobs["J1"].reason == "cancelled by the operator"
            await pilot.press("c", "enter")
            assert await until(pilot, lambda: isinstance(app.screen, ConfirmScreen))
            await pilot.press("y")
            assert await until(pilot, lambda: len(app.outcomes) == 2)
            assert not app.outcomes[-1][1] and "J1" in app.outcomes[-1][0]  # already ended: refused


async def test_starting_a_robots_host_makes_it_join(tmp_path) -> None:
    site = chain_site(robots=3, jobs=1, tasks=3, seconds=0.05,
                      extra={"script": [{"at_s": 1000.0, "start": "R3"}]})
    async with open_embedded(site, events_path=tmp_path / "e.jsonl") as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            assert not app.state.robots["R3"].in_pool
            await pilot.press("j")
            assert await until(pilot, lambda: isinstance(app.screen, FieldsScreen))
            assert app.screen.query_one("#field-robot", Input).value == "R3"
            await pilot.press("enter")
            assert await until(pilot, lambda: app.state.robots["R3"].in_pool)
            assert app.outcomes[-1] == ("host of R3 started", True)
            await pilot.press("j", "enter")  # once more: its host already runs
            assert await until(pilot, lambda: len(app.outcomes) == 2)
            assert not app.outcomes[-1][1] and "already running" in app.outcomes[-1][0]
            assert "already running" in app.screen.errors()["robot"]  # type: ignore[attr-defined]


async def test_the_event_filter_and_escape_back_to_keys(tmp_path) -> None:
    async with open_embedded(_site(), events_path=tmp_path / "e.jsonl") as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            assert await until(pilot, lambda: {j.status for j in app.state.jobs.values()} == {"done"})
            await pilot.press("slash")
            assert isinstance(app.focused, Input)
            await pilot.press(*"kind:job_done")
            await pilot.pause(0.3)
            log = app.screen.query_one("#events")
            assert log.shown == 2  # J1 and J2
            await pilot.press("escape", "1")
            assert app.focused is None or not isinstance(app.focused, Input)
            assert app.screen.query_one("#tabs").active == "overview"


async def test_a_jobs_file_is_submitted_and_a_bad_one_names_file_and_field(tmp_path) -> None:
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text('[[jobs]]\nid = "filed"\ncount = 2\nsequences = [["T1", "T3"]]\n')
    bad.write_text('[[jobs]]\nid = "oops"\nsequences = [["T1", "T9"]]\n')
    async with open_embedded(_site(), events_path=tmp_path / "e.jsonl") as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            for n, path in enumerate((bad, good), 1):
                await pilot.press("s")
                assert await until(pilot, lambda: isinstance(app.screen, SubmitScreen))
                app.screen.query_one("#field-file", Input).value = str(path)
                app.screen.query_one("#field-file", Input).focus()
                await pilot.press("enter")
                assert await until(pilot, lambda n=n: len(app.outcomes) == n), app.outcomes
                if not app.outcomes[-1][1]:  # a refused file stays in the form, beside its field
                    assert "T9" in app.screen.errors()["file"]  # type: ignore[attr-defined]
                    await pilot.press("escape")
            (first, ok1), (second, ok2) = app.outcomes
            assert not ok1 and str(bad) in first and "sequences[0][1]" in first and "T9" in first
            assert ok2 and second == "accepted: filed-1, filed-2"
            assert await until(pilot, lambda: all(app.state.jobs[j].status == "done" for j in ("filed-1", "filed-2")))
    assert "oops" not in {r.get("job") for r in run.log.records}


async def test_an_inserted_task_with_its_own_program_runs_on_the_robots(tmp_path) -> None:
    site = chain_site(robots=2, jobs=1, tasks=3, seconds=0.3)
    async with open_embedded(site, events_path=tmp_path / "e.jsonl", submit_site_jobs=False) as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.press("e")
            assert await until(pilot, lambda: isinstance(app.screen, EditScreen))
            form = app.screen
            form.query_one("#field-kind", Select).value = "insert"
            for name, value in (("task", "T2A"), ("after", "T2"), ("program", '[{op = "sort"}]'),
                                ("resources", "psi2"), ("duration", "0.1")):
                form.query_one(f"#field-{name}", Input).value = value
            form.query_one("#field-duration", Input).focus()
            await pilot.press("enter")
            assert await until(pilot, lambda: bool(app.outcomes))
            assert app.outcomes[-1] == ("insert T2A after T2: sequence version 1", True)
            await control.submit([{"id": "after-edit", "sequences": [["T1", "T2", "T3"]]}])
            assert await until(pilot, lambda: app.state.jobs.get("after-edit") is not None
                               and app.state.jobs["after-edit"].status == "done")
            assert [b.task for b in app.state.bars if b.job == "after-edit"] == ["T1", "T2", "T2A", "T3"]


async def test_keys_are_answered_fast_while_4_robots_run_20_jobs(tmp_path) -> None:
    """Key read -> screen repainted, measured by the console itself (its "Key latency")."""
    import asyncio

    from textual import events

    from teop_hw.config import load_site
    from tests.conftest import CONFIGS

    text = (CONFIGS / "demo.toml").read_text().replace("count = 3\n", "count = 18\n")
    (tmp_path / "demo20.toml").write_text(text)
    site = load_site(tmp_path / "demo20.toml")
    assert len(site.jobs) == 20 and len(site.robot_nodes) == 4
    async with open_embedded(site, events_path=None, time_scale=site.time_scale) as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=(160, 48)) as pilot:
            assert await until(pilot, lambda: sum(r.busy for r in app.state.robots.values()) >= 2)
            app.key_latency_ms.clear()
            for i in range(24):
                key = "21g"[i % 3]  # jobs tab, overview, Gantt rows
                app.post_message(events.Key(key, key))
                await asyncio.sleep(0.25)  # the behaviour under test: an operator's pace, four keys a second
            assert await until(pilot, lambda: len(app.key_latency_ms) >= 24)  # the last ones answered too
            lat = sorted(app.key_latency_ms)
            print(app.latency_report())
    assert len(lat) == 24
    assert lat[len(lat) // 2] < 100.0, app.latency_report()


async def test_a_robot_held_after_a_failed_task_is_cleared_from_the_console(tmp_path) -> None:
    from teop_hw.config import load_site
    from teop_hw.model import Job
    from tests.test_hold import BAD, _site_file

    site = load_site(_site_file(tmp_path))
    async with open_embedded(site, events_path=tmp_path / "e.jsonl") as (control, run):
        app = TeopApp(control)
        async with app.run_test(size=SIZE) as pilot:
            run.distributor.submit([BAD])
            assert await until(pilot, lambda: bool(kinds(run.log.records, "resources_held")))
            robot = kinds(run.log.records, "resources_held")[0]["robot"]
            run.distributor.submit([Job("next", (("T4",),))])  # T4 needs the held zone: it waits
            table = app.screen.query_one("#robots", RobotsTable)
            assert await until(pilot, lambda: robot in [str(r.value) for r in table.rows])
            # the header shows the endpoint; the robots pane says who holds what and how to clear it
            assert f"zenoh {run.endpoint}" in app.sub_title
            note = app.screen.query_one("#holds", HoldsNote)
            command = f"teop fleet clear {robot} --site {site.path} --connect {run.endpoint}"
            assert await until(pilot, lambda: note.display and command in str(note.render()))
            assert f"{robot} holds b since task T2 of bad failed" in str(note.render())
            assert await until(pilot, lambda: str(table.get_cell(robot, "pool")).startswith("held"))
            await pilot.press("3")  # the resources tab: b held by the agent, the robot out of service there
            resources = app.screen.query_one("#resources", ResourcesTable)
            assert await until(pilot, lambda: str(resources.get_cell("b", "robot")).startswith(f"{robot} (failed"))
            await pilot.press("1")
            table.move_cursor(row=[str(r.value) for r in table.rows].index(robot))
            assert app.selected_robot() == robot
            await pilot.press("x")
            assert await until(pilot, lambda: isinstance(app.screen, ConfirmScreen))
            await pilot.press("y")
            assert await until(pilot, lambda: app.outcomes != [])
            assert app.outcomes[-1][1], app.outcomes[-1]
            assert await until(pilot, lambda: "next" in run.log.finished)
            assert await until(pilot, lambda: not note.display)  # nothing held any more
            assert await until(pilot, lambda: str(table.get_cell(robot, "pool")) == "in")
    (cleared,) = kinds(run.log.records, "resources_cleared")
    assert cleared["robot"] == robot and cleared["by"].endswith("(console)")
    assert run.log.finished["next"]["kind"] == "job_done"
