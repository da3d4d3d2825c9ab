"""``teop bench drills``: faults drilled in the physics world, each host in its own process.

A small subset of the bench's matrix on the paper warehouse (the full matrix is the bench):
a 2-second freeze of the host of the robot starting T1, a ``kill -9`` of the one starting T2,
and the device link of the one starting T1 pulled for 6 s (the operator carries and clears it). Real
``teop jdist``, ``teop world``, one ``teop host --world`` per node, ``teop submit``, the
bench's operator and ``teop check``, run through the CLI as a user runs it.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import pytest

from teop_hw.config import load_site

from .harness import CONFIGS, ROOT, read_jsonl, teop_argv

SITE = CONFIGS / "paper-warehouse.toml"
JOBS = 3


# The kill at T2 lands before or after T2 releases spot_line as it happens: after it, the
# robot stands where the layout's release mark put it, clear of the next robot's T1 end.
RUNS = (("pause:2", "T1"), ("kill", "T2"), ("device", "T1"))


@pytest.fixture(scope="module")
def drills(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    keep = tmp_path_factory.mktemp("drills")
    out: dict[str, Any] = {"rows": {}, "stderr": "", "stdout": "", "keep": keep}
    for fault, stage in RUNS:
        rows = keep / f"{fault.replace(':', '-')}.jsonl"
        run = subprocess.run(teop_argv("bench", "drills", str(SITE), "--faults", fault, "--stages", stage,
                                       "--jobs", str(JOBS), "--keep", str(keep), "--json", str(rows)),
                             capture_output=True, text=True, timeout=600, cwd=ROOT)
        out["rows"].update({r["fault"]: r for r in read_jsonl(rows)})
        out["stderr"] += run.stderr
        out["stdout"] += run.stdout
    return out


def _row(drills: dict[str, Any], fault: str) -> dict[str, Any]:
    assert fault in drills["rows"], f"no row for {fault}:\n{drills['stderr'][-3000:]}"
    row = drills["rows"][fault]
    assert not row.get("error"), row["error"]
    return row


def _consistent(row: dict[str, Any]) -> list[dict[str, Any]]:
    """The row says what its kept log says."""
    records = read_jsonl(Path(row["log"]))
    assert records, f"no log at {row['log']}"
    kinds = [r["kind"] for r in records]
    assert row["collisions"] == kinds.count("collision")
    assert row["zone_shared"] == kinds.count("zone_shared")
    assert row["jobs_done"] == kinds.count("job_done") and row["jobs_failed"] == kinds.count("job_failed")
    assert "world_summary" in kinds and "world_poses" in kinds, "the world server's records are missing"
    assert {"fault", "stage", "collisions", "zone_shared", "jobs_done", "jobs_failed", "decision_s", "check_ok",
            "log"} <= set(row)
    return records


def _fault_at_stage(row: dict[str, Any], records: list[dict[str, Any]]) -> float:
    """The fault hit the drill's robot as it started the stage's task; returns its time."""
    actions = read_jsonl(Path(row["log"]).with_name("drill.jsonl"))
    fault = next(a for a in actions if a["what"].startswith("fault "))
    assert fault["robot"] == row["robot"]
    start = next(r for r in records if r["kind"] == "task_start" and r["robot"] == row["robot"]
                 and r["task"] == row["stage"] and r["job"] == "drill-2")
    assert 0 <= fault["ts"] - start["ts"] < 2.0, "the fault did not come when the robot started the stage"
    return float(fault["ts"])


def test_progress_lines_and_rows(drills: dict[str, Any]) -> None:
    assert "[drill 1/1] pause:2 at T1" in drills["stderr"]
    assert "[drill 1/1] kill at T2" in drills["stderr"]
    assert "[drill 1/1] device at T1" in drills["stderr"]
    printed = [json.loads(line) for line in drills["stdout"].splitlines() if line.startswith("{")]
    assert [r["fault"] for r in printed] == ["pause:2", "kill", "device"]
    assert "Traceback" not in drills["stderr"]


def test_a_two_second_freeze_mid_task_is_physically_safe_and_fails_no_job(drills: dict[str, Any]) -> None:
    row = _row(drills, "pause:2")
    records = _consistent(row)
    t_fault = _fault_at_stage(row, records)
    assert row["collisions"] == 0 and row["zone_shared"] == 0
    assert row["jobs_done"] == JOBS and row["jobs_failed"] == 0
    assert row["check_ok"] is True
    assert row["decision_s"] is None, "a freeze shorter than the lease needs no decision"
    robot = row["robot"]
    thawed = next(a for a in read_jsonl(Path(row["log"]).with_name("drill.jsonl")) if a["what"] == "fault over")
    assert thawed["ts"] - t_fault == pytest.approx(2.0, abs=0.5)
    # the robot stood still while frozen (its deadman) and carried on: its task ended ok
    end = next(r for r in records if r["kind"] == "task_end" and r["robot"] == robot and r["task"] == row["stage"]
               and r["job"] == "drill-2")
    assert end["ok"] is True
    assert row["moved_s"] is not None and row["moved_s"] < 3.0, "the robot did not move again soon after waking"


def test_a_killed_host_is_decided_on_within_the_lease_and_every_job_ends(drills: dict[str, Any]) -> None:
    row = _row(drills, "kill")
    records = _consistent(row)
    _fault_at_stage(row, records)
    m = load_site(SITE).migration
    assert row["decision"] == "robot_lost"
    assert row["decision_s"] is not None and row["decision_s"] <= m.lease_s + m.safety_delay_s + 2.0
    assert row["jobs_done"] + row["jobs_failed"] == JOBS, "a job did not end"
    assert any(r["kind"] == "world_link" and r["robot"] == row["robot"] and r["state"] == "detached"
               for r in records), "the world did not see the killed host's link go"


def test_a_pulled_device_fails_the_task_and_the_operator_carries_and_clears_the_robot(drills: dict[str, Any]) -> None:
    row = _row(drills, "device")
    records = _consistent(row)
    _fault_at_stage(row, records)
    robot = row["robot"]
    assert row["collisions"] == 0 and row["zone_shared"] == 0 and row["check_ok"] is True
    assert row["decision"] == "resources_held"  # the task failed when the link was not back within 3 s
    assert row["decision_s"] is not None and 2.5 <= row["decision_s"] <= 3.0 + 2.0
    assert row["operator"] == ["carried", "teop fleet clear"]
    kinds = [(r["kind"], r.get("robot")) for r in records]
    assert ("device_unplugged", robot) in kinds and ("device_plugged", robot) in kinds
    carried = kinds.index(("robot_carried", robot))
    assert carried < kinds.index(("resources_cleared", robot)), "cleared before the robot was carried away"
    carry = records[carried]
    assert carry["slot"] == int(load_site(SITE).nodes[robot].robot.options["slot"])  # type: ignore[union-attr]
    assert row["jobs_done"] == JOBS - 1 and row["jobs_failed"] == 1


def test_a_killed_hosts_robot_holds_its_ground_until_the_operator_clears_it(drills: dict[str, Any]) -> None:
    row = _row(drills, "kill")
    assert row["collisions"] == 0 and row["zone_shared"] == 0, row
    assert row["operator"] == ["carried", "teop fleet clear"], "the operator did not carry and clear the robot"
    assert row["check_ok"] is True


@pytest.mark.parametrize(("args", "rc", "words"), [
    (["--faults", "bogus"], 2, "unknown fault 'bogus'"),
    (["--faults", "pause"], 2, "pause needs its seconds"),
    (["--stages", "T9"], 2, "--stages: no task 'T9'"),
    (["--jobs", "0"], 2, "--jobs: must be 1..1000"),
])
def test_bad_drill_arguments_are_one_line(args: list[str], rc: int, words: str) -> None:
    out = subprocess.run(teop_argv("bench", "drills", str(SITE), *args), capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert out.returncode == rc and words in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_a_site_without_a_world_cannot_be_drilled() -> None:
    out = subprocess.run(teop_argv("bench", "drills", str(CONFIGS / "paper-warehouse-timed.toml")),
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and "world: drills run in the physics world" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
