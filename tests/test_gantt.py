"""``teop gantt`` and ``bench pipeline --plot``: figures drawn from logs, errors in one line."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from teop_hw.cli import main
from teop_hw.errors import ConfigError
from teop_hw.gantt import PAPER_SPEEDUP, boxes_and_marks, draw, job_colours, plot_pipeline
from tests.test_tui_snapshots import demo_log


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def _fig8_like() -> list[dict]:
    """Robot clock on every task record; R2 leaves on a low battery after its job."""
    recs, t = [], 100.0
    for i, (robot, job, task, start, end) in enumerate([
            ("R1", "J1", "T1", 0.0, 5.0), ("R1", "J1", "T2", 5.0, 9.0), ("R2", "J2", "T1", 5.5, 10.0),
            ("R2", "J2", "T2", 10.0, 14.0), ("R3", "J3", "T1", 10.5, 15.0)]):
        recs.append({"ts": t + start / 10, "kind": "task_start", "robot": robot, "job": job, "task": task,
                     "robot_time_s": start})
        recs.append({"ts": t + end / 10, "kind": "task_end", "robot": robot, "job": job, "task": task, "ok": i != 4,
                     "robot_time_s": end})
    recs.append({"ts": t + 1.45, "kind": "robot_left", "robot": "R2", "reason": "battery"})
    recs.append({"ts": t + 0.6, "kind": "sequence_edit", "version": 1, "text": "insert T2A after T2"})
    return sorted(recs, key=lambda r: r["ts"])


def test_boxes_use_the_robot_clock_and_place_marks_between_task_records() -> None:
    boxes, marks, axis = boxes_and_marks(_fig8_like())
    assert axis.startswith("robot clock")
    assert [(b.robot, b.task, b.start, b.end, b.ok) for b in boxes][:2] == [("R1", "T1", 0.0, 5.0, True),
                                                                           ("R1", "T2", 5.0, 9.0, True)]
    assert not boxes[-1].ok
    left = next(m for m in marks if m.kind == "left")
    assert left.robot == "R2" and 14.0 <= left.at <= 15.0
    edit = next(m for m in marks if m.kind == "edit")
    assert 5.0 <= edit.at <= 6.5
    wall_boxes, _, wall_axis = boxes_and_marks(_fig8_like(), clock="wall")
    assert wall_axis.startswith("wall") and wall_boxes[0].end == pytest.approx(0.5)


def test_a_log_without_a_robot_clock_is_drawn_on_wall_time(tmp_path: Path) -> None:
    recs = [r for r in demo_log()]
    boxes, _, axis = boxes_and_marks(recs)
    assert axis.startswith("wall") and boxes[0].start == 0.0
    out = draw(recs, tmp_path / "g.svg", by="robot")
    assert out.read_text().lstrip().startswith(("<?xml", "<svg"))


def test_teop_gantt_writes_png_rows_for_robots_and_jobs(tmp_path: Path, capsys) -> None:
    log = tmp_path / "run.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in _fig8_like()))
    assert main(["gantt", str(log), "--out", str(tmp_path / "both.png")]) == 0
    assert main(["gantt", str(log), "--out", str(tmp_path / "robot.png"), "--by", "robot"]) == 0
    w_both, h_both = _png_size(tmp_path / "both.png")
    w_robot, h_robot = _png_size(tmp_path / "robot.png")
    assert w_both > 800 and h_both > h_robot  # the job panel adds rows
    assert "Gantt chart" in capsys.readouterr().out


def test_bad_logs_and_outputs_are_one_line_errors(tmp_path: Path, capsys) -> None:
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    assert main(["gantt", str(empty), "--out", str(tmp_path / "x.png")]) == 2
    assert main(["gantt", str(tmp_path / "none.jsonl"), "--out", str(tmp_path / "x.png")]) == 2
    log = tmp_path / "nothing.jsonl"
    log.write_text(json.dumps({"ts": 1.0, "kind": "job_submitted", "job": "J1"}) + "\n")
    assert main(["gantt", str(log), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("teop: error: ") for line in err)
    assert "no task_start/task_end records" in err[-1] and str(log) in err[-1]
    with pytest.raises(ConfigError, match=r"\.png or a \.svg"):
        draw(_fig8_like(), tmp_path / "x.jpg")


def test_pipeline_plot_has_measured_ideal_and_paper_points(tmp_path: Path) -> None:
    data = {"jobs": 4, "tasks": 4, "task_seconds": 0.5, "results": [
        {"robots": k, "speedup": s, "ideal_speedup": i} for k, s, i in
        [(1, 1.0, 1.0), (2, 1.7, 1.6), (3, 2.1, 2.29), (4, 2.5, 2.29)]]}
    out = plot_pipeline(data, tmp_path / "p.png")
    assert _png_size(out)[0] > 500
    assert PAPER_SPEEDUP[4] == 2.21
    with pytest.raises(ConfigError):
        plot_pipeline({"results": []}, tmp_path / "q.png")


def test_several_logs_make_one_figure_with_a_panel_each(tmp_path: Path) -> None:
    logs = []
    for k in (1, 2):
        recs = [r for r in _fig8_like() if k == 2 or r.get("robot") in (None, "R1")]
        log = tmp_path / f"robots-{k}.jsonl"
        log.write_text("".join(json.dumps(r) + "\n" for r in recs))
        logs.append(str(log))
    assert main(["gantt", *logs, "--out", str(tmp_path / "one.png"), "--by", "robot"]) == 0
    assert main(["gantt", logs[1], "--out", str(tmp_path / "two.png"), "--by", "robot"]) == 0
    assert _png_size(tmp_path / "one.png")[1] > _png_size(tmp_path / "two.png")[1]


def test_every_job_has_its_own_colour_a_cancelled_job_is_marked_and_an_idle_robot_has_a_row(tmp_path: Path) -> None:
    recs: list[dict] = [{"ts": 99.0, "kind": "robot_joined", "robot": r, "reason": "started"} for r in ("R1", "R2")]
    for i in range(1, 13):  # twelve jobs on R1, R2 never runs a task
        recs.append({"ts": 99.5, "kind": "job_submitted", "job": f"J{i}", "tasks": ["T1"]})
        recs.append({"ts": 100.0 + i, "kind": "task_start", "robot": "R1", "job": f"J{i}", "task": "T1"})
        recs.append({"ts": 100.5 + i, "kind": "task_end", "robot": "R1", "job": f"J{i}", "task": "T1", "ok": True})
    recs.append({"ts": 113.0, "kind": "job_submitted", "job": "J13", "tasks": ["T1"]})
    recs.append({"ts": 113.2, "kind": "job_failed", "job": "J13", "reason": "cancelled by the operator"})
    svg = draw(recs, tmp_path / "g.svg").read_text()
    colours = job_colours(13)
    assert len(set(colours)) == 13
    assert all(c in svg for c in colours[:12])  # each job's boxes in a colour of its own
    assert "idle: ran no task" in svg and ">R2<" in svg.replace(" ", "")
    assert "J13 cancelled" in svg and "J13 (cancelled)" in svg  # on its row and in the legend
    boxes, marks, _ = boxes_and_marks(recs)
    assert [m.job for m in marks if m.kind == "failed"] == ["J13"]


def test_pipeline_plot_compares_like_with_like(tmp_path: Path) -> None:
    rows = [{"robots": 1, "speedup": 1.0, "ideal_speedup": 1.0}, {"robots": 2, "speedup": 1.5, "ideal_speedup": 1.5}]
    other = plot_pipeline({"jobs": 2, "tasks": 3, "task_seconds": 0.5, "results": rows}, tmp_path / "a.svg").read_text()
    assert "paper, NXT" not in other and "are not drawn" in other
    assert "ideal pipeline (2 jobs x 3 tasks)" in other and other.count("1.50") >= 2  # the ideal shows under the measured
    paper = plot_pipeline({"jobs": 4, "tasks": 4, "task_seconds": 0.5, "results": rows}, tmp_path / "b.svg").read_text()
    assert "paper, NXT robots" in paper


def test_bench_pipeline_says_what_it_wrote(tmp_path: Path, capsys) -> None:
    plot, data = tmp_path / "speedup.png", tmp_path / "p.json"
    assert main(["bench", "pipeline", "--robots", "1,2", "--jobs", "2", "--tasks", "3", "--task-seconds", "0.05",
                 "--plot", str(plot), "--json", str(data)]) == 0
    out = capsys.readouterr().out
    assert f"wrote {plot}: speedup of 1,2 robots" in out and "without the paper's points" in out
    assert f"wrote {data}" in out and _png_size(plot)[0] > 500
