"""A full disk under ``teop jdist --events --state`` while jobs are submitted and run.

The disk is real: a small tmpfs mounted for the test (root only; skipped elsewhere), holding
J_Dist's event log and state file, filled to the last byte by a filler file while a batch
of jobs runs, then given room again. What the submitter is told must match what the site
did (a batch refused while the disk is full never runs; a batch accepted all ends), the
log must be whole once there is room (``teop check`` clean, no torn line, every host's
records in it), and J_Dist says once that the disk is full and once that it has room,
without a traceback.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path
from typing import Iterator

import pytest

from teop_hw.events import read_log_lines

from .. import waits
from ..test_full_disk import fill, mount_tmpfs
from .harness import CONFIGS, ROOT, EventTail, FaultSite, Nemesis, judge, teop_argv


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 2 MB tmpfs for the site's files; skipped where mounts are refused (not root)."""
    where = tmp_path / "disk"
    why = mount_tmpfs(where, "2m")
    if why:
        pytest.skip(f"cannot mount a small tmpfs here: {why}")
    try:
        yield where
    finally:  # lazily: a process of the site may still have a file open there
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=10)


def _on_disk(fs: FaultSite, disk: Path) -> FaultSite:
    """The site's event log and state file on ``disk`` (the processes' own logs stay off it)."""
    fs.events = disk / "events.jsonl"
    fs.state_file = disk / "jdist.state"
    fs.tail = EventTail([fs.watch_file, fs.events])
    return fs


def test_full_disk_refuses_what_it_cannot_save_and_loses_no_record(make_site, small_disk):
    fs = _on_disk(make_site(CONFIGS / "fault-chain4.toml", state=True), small_disk).start(own=["X1"])
    a_jobs = [f"A-{i}" for i in range(1, 21)]
    a = fs.submit(fs.jobs_file(len(a_jobs), name="A"), timeout_s=120)
    fs.wait_event(lambda r: r.get("kind") == "task_end", 30, what="the first task_end")
    filled = fill(small_disk / "filler")
    t_full = time.time()

    # A batch submitted while the disk is full: refused in one line, nothing of it runs.
    b = subprocess.run(teop_argv("submit", str(fs.jobs_file(3, name="B")), "--site", str(fs.site_file),
                                 "--connect", fs.endpoint), capture_output=True, text=True, timeout=60, cwd=ROOT)
    told = (b.stdout + b.stderr).strip()
    print(f"\nfilled {filled} bytes; teop submit of B while full: exit {b.returncode}: {told}")
    assert b.returncode != 0, f"teop submit while the disk is full exited 0: {told}"
    assert "no space left on " + str(small_disk) in told and "nothing accepted" in told, told
    assert "internal error" not in told and "Traceback" not in told and len(told.splitlines()) == 1, told

    time.sleep(3.0)  # the behaviour under test: the site stands still meanwhile: nothing it could not save goes out
    (small_disk / "filler").unlink()
    t_room = time.time()
    res = fs.submit_result(a, 120)
    print(f"disk full for {t_room - t_full:.1f} s; teop submit --wait of A: exit {res.rc} after "
          f"{res.seconds:.1f} s: {res.stdout.strip().splitlines()[-1] if res.stdout.strip() else ''}")
    v = judge(fs, a_jobs, res)  # every accepted job ended, teop check clean

    records, problems = read_log_lines(fs.events)
    assert not problems, f"the log has bad lines: {problems[:5]}"
    assert not [r for r in records if str(r.get("job", "")).startswith("B-")], \
        "a job refused while the disk was full is in the log"
    assert sorted(v.done) == sorted(a_jobs), f"accepted jobs not done: {sorted(set(a_jobs) - set(v.done))}"
    kinds = [r["kind"] for r in records]
    assert kinds.count("disk_full") == 1 and kinds.count("disk_ok") == 1, \
        [r for r in records if r["kind"] in ("disk_full", "disk_ok")]
    assert "records_dropped" not in kinds
    # Every host's records reached the log: each task that started ended, in the file.
    starts = {(r["job"], r["task"]) for r in records if r["kind"] == "task_start"}
    ends = {(r["job"], r["task"]) for r in records if r["kind"] == "task_end"}
    assert starts == ends and len(starts) == 3 * len(a_jobs), (len(starts), len(ends))
    err = fs.procs["jdist"].stderr
    print("jdist said:\n" + "\n".join(line for line in err.splitlines() if "jdist:" in line))
    assert "Traceback" not in err, err[-3000:]
    assert err.count("no space left on") == 1 and err.count("takes writes again") == 1, err[-3000:]
    for name, proc in fs.procs.items():
        assert "Traceback" not in proc.stderr, f"{name} printed a traceback:\n{proc.stderr[-3000:]}"


def test_distributor_killed_while_the_disk_is_full_restarts_from_what_it_saved(make_site, small_disk):
    """Nothing J_Dist could not save left it, so a ``kill -9`` while the disk is full and a
    restart (with room) from the same state file carries on: every accepted job done once."""
    fs = _on_disk(make_site(CONFIGS / "fault-chain4.toml", state=True), small_disk).start(own=["X1"])
    nem = Nemesis(fs)
    jd = fs.procs["jdist"]
    jobs = [f"A-{i}" for i in range(1, 13)]
    a = fs.submit(fs.jobs_file(len(jobs), name="A"), timeout_s=120)
    fs.wait_event(lambda r: r.get("kind") == "task_end", 30, what="the first task_end")
    fill(small_disk / "filler")
    waits.until_sync(lambda: "no space left on" in jd.stderr, 20.0,  # J_Dist has hit the full disk
                     f"J_Dist meeting the full disk\n{jd.diagnostics()}")
    time.sleep(1.0)  # the fault's length: J_Dist runs on the full disk for a second
    nem.kill9(jd)
    (small_disk / "filler").unlink()
    nem.restart(jd)
    res = fs.submit_result(a, 120)
    v = judge(fs, jobs, res)
    assert sorted(v.done) == sorted(jobs), f"accepted jobs not done after the restart: {v.failed}"
    records, problems = read_log_lines(fs.events)
    assert not problems, problems[:5]
    for job in jobs:
        for task in ("T1", "T2", "T3"):
            runs = [r for r in records if r["kind"] == "task_start" and r["job"] == job and r["task"] == task]
            assert len(runs) == 1 or all(r.get("rerun") for r in runs[1:]), f"{task} of {job} ran {len(runs)} times"
    for name, proc in fs.procs.items():
        assert "Traceback" not in proc.stderr, f"{name} printed a traceback:\n{proc.stderr[-3000:]}"
