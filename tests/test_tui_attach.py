"""Attach mode: the console follows a site run by other processes (``teop jdist`` and
``teop host``) from its events and liveliness, and shows what an embedded console shows."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from teop_hw.config import load_site
from teop_hw.runner import free_port
from teop_hw.site_api import SiteState, open_embedded, open_remote
from tests import waits
from tests.conftest import chain_site
from tests.waits import listening
from tui.app import TeopApp

SITE = """
[site]
name = "attach"

[distributor]
neighbours = ["X1"]

[[resources]]
id = "psi1"
[[resources]]
id = "psi2"
[[resources]]
id = "psi3"

[[tasks]]
id = "T1"
resources = ["psi1"]
duration_s = 0.1
program = [{ op = "sort" }]
[[tasks]]
id = "T2"
resources = ["psi2"]
duration_s = 0.1
program = [{ op = "sort" }]
[[tasks]]
id = "T3"
resources = ["psi3"]
duration_s = 0.1
program = [{ op = "sort" }]

[[nodes]]
id = "R1"
kind = "robot"
driver = "timed"
neighbours = ["R2"]
[[nodes]]
id = "R2"
kind = "robot"
driver = "timed"
neighbours = ["X1"]
[[nodes]]
id = "X1"
kind = "relay"
neighbours = ["R1"]
"""


async def until(cond, timeout: float = 20.0, pilot=None) -> bool:
    """``waits.until`` as a bool; with a pilot, the app's own pause (it repaints meanwhile)."""
    if pilot is None:
        try:
            return bool(await waits.until(cond, timeout, every=0.05))
        except AssertionError:
            return False
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            return False
        await pilot.pause(0.05)
    return True


def view(state: SiteState) -> dict:
    """What an operator reads off the console (not timings)."""
    return {
        "robots": {r.id: (r.in_pool, r.host_up, r.state, r.task, r.tasks_done) for r in state.robots.values()},
        "jobs": {j.id: (j.status, sorted(j.done)) for j in state.jobs.values()},
        "held": dict(state.held),
        "bars": sorted((b.robot, b.job, b.task) for b in state.bars),
    }


async def test_console_attached_to_separate_jdist_and_host_processes(tmp_path: Path) -> None:
    path = tmp_path / "attach.toml"
    path.write_text(SITE)
    site = load_site(path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs = (tmp_path / "jdist.err").open("w"), (tmp_path / "hosts.err").open("w")
    with waits.daemons() as procs:
        procs.append(waits.teop("jdist", str(path), "--listen", endpoint, "--events", str(tmp_path / "e.jsonl"),
                                stdout=subprocess.DEVNULL, stderr=logs[0]))
        await waits.until(lambda: listening(endpoint), 60.0, "teop jdist listening", every=0.1)
        procs.append(waits.teop("host", str(path), "--node", "R1", "--node", "R2", "--node", "X1",
                                "--connect", endpoint, stdout=subprocess.DEVNULL, stderr=logs[1]))
        async with open_remote(site, [endpoint]) as control:
            app = TeopApp(control)
            async with app.run_test(size=(120, 40)) as pilot:
                assert await until(lambda: all(r.in_pool and r.host_up for r in app.state.robots.values()),
                                   pilot=pilot), view(app.state)
                await pilot.press("s")
                await pilot.pause(0.2)
                await pilot.press(*"J9")
                app.screen.query_one("#field-sequences").value = "T1 T2 T3"  # type: ignore[attr-defined]
                app.screen.query_one("#field-count").value = "2"  # type: ignore[attr-defined]
                await pilot.press("enter")
                assert await until(lambda: bool(app.outcomes), pilot=pilot)
                assert app.outcomes[-1] == ("accepted: J9-1, J9-2", True)
                assert await until(lambda: {j.status for j in app.state.jobs.values()} == {"done"}, pilot=pilot), \
                    (view(app.state), (tmp_path / "jdist.err").read_text()[-2000:],
                     (tmp_path / "hosts.err").read_text()[-2000:])
                assert len(app.state.bars) == 6 and app.state.held == {}
                await pilot.press("d", "y")  # drain R1 over the network
                assert await until(lambda: not app.state.robots["R1"].in_pool, pilot=pilot)
                status = await control.status()
                assert status["robots"] == ["R2"]
                assert status["jobs"] == {"J9-1": "done", "J9-2": "done"}
            # A console attached later catches up from status and beacons.
            async with open_remote(site, [endpoint]) as late:
                state = late.events.state
                assert await until(lambda: state.jobs.keys() == {"J9-1", "J9-2"})
                assert {j.status for j in state.jobs.values()} == {"done"}
                assert not state.robots["R1"].in_pool and state.robots["R2"].in_pool


async def test_attached_console_shows_the_same_state_as_the_embedded_one(tmp_path: Path) -> None:
    site = chain_site(robots=3, jobs=3, tasks=3, seconds=0.05)
    async with open_embedded(site, events_path=tmp_path / "e.jsonl") as (embedded, run):
        async with open_remote(site, [run.endpoint]) as attached:
            assert await until(lambda: {j.status for j in embedded.events.state.jobs.values()} == {"done"}
                               and len(embedded.events.state.jobs) == 3)
            await embedded.submit([{"id": "late", "sequences": [["T1", "T2", "T3"]]}])
            assert await until(lambda: attached.events.state.jobs.get("late") is not None
                               and attached.events.state.jobs["late"].status == "done")
            def beacons_agree() -> bool:  # the last beacons have reached both consoles
                a, e = view(attached.events.state), view(embedded.events.state)
                return {r: v[:3] for r, v in a["robots"].items()} == {r: v[:3] for r, v in e["robots"].items()}

            assert await until(beacons_agree), (view(attached.events.state), view(embedded.events.state))
            a, e = view(attached.events.state), view(embedded.events.state)
            # The attached console joined after the site's own jobs ran: it knows their end
            # state (status), and everything from then on record by record.
            assert a["jobs"]["late"] == e["jobs"]["late"]
            assert {j: s[0] for j, s in a["jobs"].items()} == {j: s[0] for j, s in e["jobs"].items()}
            assert {r: v[:3] for r, v in a["robots"].items()} == {r: v[:3] for r, v in e["robots"].items()}
            assert a["held"] == e["held"] == {}
            assert [b for b in a["bars"] if b[1] == "late"] == [b for b in e["bars"] if b[1] == "late"]
