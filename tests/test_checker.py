"""`teop check`: a clean log passes; each planted violation is caught and exits 1."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import pytest

from teop_hw.checker import check_file
from teop_hw.runner import run_site

from .conftest import chain_site


@pytest.fixture(scope="module")
def clean_log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("log") / "clean.jsonl"
    site = chain_site(robots=2, jobs=3, tasks=3, seconds=0.05)
    res = asyncio.run(run_site(site, events_path=path))
    assert res.report.ok
    return path


def _load(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _write(path: Path, records: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def _find(records, kind, **match):
    return next(r for r in records if r["kind"] == kind and all(r.get(k) == v for k, v in match.items()))


def _cli(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teop_hw", "check", str(path)],
                          capture_output=True, text=True, timeout=60)


def test_clean_log_passes(clean_log):
    assert check_file(clean_log).ok
    out = _cli(clean_log)
    assert out.returncode == 0 and "ok (3 jobs, 9 tasks" in out.stdout


def test_planted_resource_overlap_is_caught(clean_log, tmp_path):
    recs = _load(clean_log)
    a = _find(recs, "task_start", job="J1", task="T1")
    b = _find(recs, "task_start", job="J2", task="T1")
    end_a = _find(recs, "task_end", job="J1", task="T1")
    if a["robot"] == b["robot"]:
        b["robot"] = "R9"
        _find(recs, "task_end", job="J2", task="T1")["robot"] = "R9"
    b["ts"] = end_a["ts"] - 0.01  # J2's T1 grabs psi1 while J1's T1 still holds it
    out = _cli(_write(tmp_path / "bad.jsonl", recs))
    assert out.returncode == 1
    assert "invariant 1 (mutual exclusion): psi1 held by" in out.stdout


def test_robot_running_two_tasks_at_once_is_caught(clean_log, tmp_path):
    recs = _load(clean_log)
    t2 = _find(recs, "task_start", job="J1", task="T2")
    t1_end = _find(recs, "task_end", job="J1", task="T1")
    t2["ts"] = t1_end["ts"] - 0.02
    report = check_file(_write(tmp_path / "bad.jsonl", recs))
    assert any("invariant 2" in v for v in report.violations)
    assert any("invariant 3" in v and "before T1 ended" in v for v in report.violations)


def test_sequence_on_two_robots_is_caught(clean_log, tmp_path):
    recs = _load(clean_log)
    for kind in ("task_start", "task_end"):
        _find(recs, kind, job="J1", task="T3")["robot"] = "R77"
    report = check_file(_write(tmp_path / "bad.jsonl", recs))
    assert any("invariant 3" in v and "stays on one robot" in v for v in report.violations)


def test_task_run_twice_is_caught(clean_log, tmp_path):
    recs = _load(clean_log)
    start = dict(_find(recs, "task_start", job="J3", task="T3"))
    end = dict(_find(recs, "task_end", job="J3", task="T3"))
    last = max(r["ts"] for r in recs)
    start["ts"], end["ts"] = last + 1, last + 1.05
    report = check_file(_write(tmp_path / "bad.jsonl", recs + [start, end]))
    assert any("invariant 4" in v and "ran 2 times" in v for v in report.violations)


def test_lost_job_is_caught(clean_log, tmp_path):
    recs = [r for r in _load(clean_log) if not (r["kind"] == "job_done" and r["job"] == "J2")]
    out = _cli(_write(tmp_path / "bad.jsonl", recs))
    assert out.returncode == 1
    assert "invariant 5 (nothing lost): job J2 was submitted and never ended" in out.stdout


def test_done_job_with_a_missing_task_is_caught(clean_log, tmp_path):
    recs = [r for r in _load(clean_log)
            if not (r["kind"] in ("task_start", "task_end") and r["job"] == "J1" and r["task"] == "T2")]
    report = check_file(_write(tmp_path / "bad.jsonl", recs))
    assert any("invariant 4" in v and "never ran" in v for v in report.violations)
    assert any("invariant 3" in v and "predecessor T2" in v for v in report.violations)


def test_garbled_lines_are_reported_not_crashed(clean_log, tmp_path):
    text = clean_log.read_text() + "not json\n" + json.dumps({"kind": "task_end"}) + "\n"
    path = tmp_path / "bad.jsonl"
    path.write_text(text)
    out = _cli(path)
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert "not JSON" in out.stdout and "numeric 'ts'" in out.stdout


def test_missing_log_is_one_line_exit_2(tmp_path):
    out = _cli(tmp_path / "nope.jsonl")
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "no such file" in out.stderr
