"""A corpus of bad inputs: each is refused with exit status 2 and exactly one line on stderr
naming the file (or flag) and the field, quickly, through the real entry point.

Site files are mutations of the shipped ``configs/readme-example.toml`` (so every case
differs from a valid, tested site in one place); jobs files, command-line flags, ``teop
edit`` argument sets, fleet commands and edits as they arrive on the wire (JSON) follow.
A hypothesis fuzz at the end mutates the valid site at random: every outcome is a Site or
a one-line ConfigError, never another exception.
"""

from __future__ import annotations

import os
import random
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teop_hw.cli import main
from teop_hw.config import load_site
from teop_hw.errors import ConfigError
from teop_hw.model import LIMITS, MAX_FILE_BYTES, Site
from teop_hw.sequence import Edit, MalformedEdit, parse_edit

ROOT = Path(__file__).resolve().parent.parent
BASE_PATH = ROOT / "configs" / "readme-example.toml"
BASE = BASE_PATH.read_text(encoding="utf-8")
TIMED = ROOT / "configs" / "paper-warehouse-timed.toml"
PYTHON = str(ROOT / ".venv" / "bin" / "python")
if not Path(PYTHON).exists():  # pragma: no cover - fall back to whatever runs the tests
    PYTHON = sys.executable

pytestmark = pytest.mark.timeout(30)


def cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Run ``teop ARGV`` in this process; (exit status, stdout, stderr)."""
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse exits on a bad flag
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def refused(argv: list[str], capsys: pytest.CaptureFixture[str], *words: str) -> str:
    """``teop ARGV`` must exit 2 with one stderr line containing every one of ``words``."""
    code, out, err = cli(argv, capsys)
    lines = err.splitlines()
    assert code == 2, (code, err)
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert "\x1b" not in err  # nothing the user typed reaches the terminal unescaped
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def mutate(old: str, new: str, text: str = BASE) -> str:
    assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times in the base site"
    return text.replace(old, new)


def test_the_base_site_is_valid(tmp_path, capsys):
    code, out, err = cli(["validate", str(BASE_PATH)], capsys)
    assert (code, err) == (0, "")
    assert "ok (4 nodes, 2 robots, 4 tasks, 5 jobs)" in out


# -- site files: one mutation of the valid site each -----------------------------------------

T1_DURATION = "duration_s = 4.0 "
T1_PROGRAM = 'program = [{ op = "sort" }]          # the step language, below'
T4_PROGRAM = 'program = [{ op = "sub", value = 1 }, { op = "wait", seconds = 0.5 }]'
NAME = 'name = "lab-a"  '
SCALE = "time_scale = 1.0  "
SCRIPT_DRAIN = 'drain = "R2"              # R2 leaves'
WHEN = 'when = { kind = "job_done", job = "order-1" }'
APPEND = object()  # the case appends its text to the site

SITE_CASES: dict[str, tuple[str, str, str]] = {
    # name: (old, new, the field the one line must name); old=APPEND appends new
    "duration_1e308": (T1_DURATION, "duration_s = 1e308 ", "tasks.T1.duration_s"),
    "duration_nan": (T1_DURATION, "duration_s = nan ", "tasks.T1.duration_s"),
    "duration_-inf": (T1_DURATION, "duration_s = -inf ", "tasks.T1.duration_s"),
    "duration_zero": (T1_DURATION, "duration_s = 0 ", "tasks.T1.duration_s"),
    "duration_string": (T1_DURATION, 'duration_s = "4" ', "tasks.T1.duration_s"),
    "time_scale_1e308": (SCALE, "time_scale = 1e308  ", "site.time_scale"),
    "time_scale_zero": (SCALE, "time_scale = 0.0  ", "site.time_scale"),
    "ack_timeout_1e308": ("ack_timeout_s = 2.0", "ack_timeout_s = 1e308", "migration.ack_timeout_s"),
    "backoff_max_below_base": ("backoff_max_s = 1.0", "backoff_max_s = 0.01", "migration.backoff_max_s"),
    "backoff_base_negative": ("backoff_base_s = 0.02", "backoff_base_s = -1", "migration.backoff_base_s"),
    "wait_1e308": (T4_PROGRAM, T4_PROGRAM.replace("0.5", "1e308"), "tasks.T4.program[1].seconds"),
    "add_value_1e308": ('{ op = "add", value = 3 }', '{ op = "add", value = 1e308 }',
                        "tasks.T3.program[0].value"),
    "speed_over_100": (T1_PROGRAM, 'program = [{ op = "wait", seconds = 1 }, '
                                   '{ op = "follow_line", until = "red", speed_pct = 1e9 }]',
                       "tasks.T1.program[1].speed_pct"),
    "battery_threshold_9000000": ("battery_threshold_mv = 6500", "battery_threshold_mv = 9000000",
                                  "nodes.R1.battery_threshold_mv"),
    "rejoin_below_threshold": ("rejoin_mv = 7200", "rejoin_mv = 6000", "nodes.R1.rejoin_mv"),
    "rejoin_negative": ("rejoin_mv = 7200", "rejoin_mv = -1", "nodes.R1.rejoin_mv"),
    "threshold_above_fixed_battery": ("options = { seed = 1 }", "options = { seed = 1, battery_mv = 6000 }",
                                      "nodes.R1.battery_threshold_mv"),
    "count_zero": ("count = 4 ", "count = 0 ", "jobs.order.count"),
    "count_huge": ("count = 4 ", "count = 1000000000 ", "jobs.order.count"),
    "count_fraction": ("count = 4 ", "count = 2.5 ", "jobs.order.count"),
    "name_not_an_id": (NAME, 'name = "x y;"  ', "site.name"),
    "name_too_long": (NAME, f'name = "{"n" * 65}"  ', "site.name"),
    "name_with_newline": (NAME, 'name = "lab\\n"  ', "site.name"),
    "name_with_terminal_escape": (NAME, 'name = "\\u001b[31mred"  ', "site.name"),
    "name_is_a_number": (NAME, "name = 5  ", "site.name"),
    "prefix_wildcard": (NAME, 'name = "lab-a"\nprefix = "teop/*"  ', "site.prefix"),
    "unknown_site_key": (NAME, 'name = "lab-a"\nnmae = "x"  ', "site.nmae"),
    "unknown_top_level_table": (APPEND, "\n[robots]\nR1 = 1\n", "robots"),
    "description_too_long": (NAME, f'name = "lab-a"\ndescription = "{"d" * 5000}"  ', "site.description"),
    "task_unknown_resource": ('resources = ["bay_exit"]', 'resources = ["psi9"]', "tasks.T1.resources[0]"),
    "task_resource_twice": ('resources = ["bay_exit"]', 'resources = ["bay_exit", "bay_exit"]',
                            "tasks.T1.resources"),
    "task_unknown_key": (T1_DURATION, "duraton_s = 4.0 ", "tasks.T1.duraton_s"),
    "program_unknown_op": (T1_PROGRAM, 'program = [{ op = "fly" }]', "tasks.T1.program[0].op"),
    "program_drive_on_timed_robots": (T1_PROGRAM, 'program = [{ op = "drive", until = "line" }]',
                                      "tasks.T1.program[0]"),
    "program_claw_on_timed_robots": (T1_PROGRAM, 'program = [{ op = "claw", open = true }]',
                                     "tasks.T1.program[0]"),
    "program_release_not_held": (T4_PROGRAM, 'program = [{ op = "release", resources = ["rack"] }]',
                                 "tasks.T4.program[0].resources[0]"),
    "program_div_by_zero": ('{ op = "add", value = 3 }', '{ op = "div", value = 0 }', "tasks.T3.program[0].value"),
    "program_count_option_bad": (T1_PROGRAM, 'program = [{ op = "follow_line", until = "red", count = "$" }]',
                                 "tasks.T1.program[0].count"),
    "program_too_long": (T1_PROGRAM, "program = [" + ", ".join(['"sort"'] * 1001) + "]", "tasks.T1.program"),
    "node_unknown_neighbour": ('neighbours = ["gateway", "rack_node"]', 'neighbours = ["gateway", "X9"]',
                               "nodes.R2.neighbours[1]"),
    "node_unknown_kind": ('kind = "relay"', 'kind = "router"', "nodes.gateway.kind"),
    "node_unknown_driver": ('driver = "timed"          # robot nodes only', 'driver = "warp"',
                            "nodes.R1.driver"),
    "node_options_not_a_table": ("options = { seed = 1 }", 'options = "fast"', "nodes.R1.options"),
    "relay_with_battery": ('kind = "relay"', 'kind = "relay"\nbattery_threshold_mv = 10',
                           "nodes.gateway.battery_threshold_mv"),
    "distributor_unknown_neighbour": ('neighbours = ["gateway"]  # nodes J_Dist', 'neighbours = ["G9"]  # x',
                                      "distributor.neighbours[0]"),
    "node_unreachable": (APPEND, '\n[[nodes]]\nid = "island"\nkind = "relay"\nneighbours = ["island2"]\n\n'
                                 '[[nodes]]\nid = "island2"\nkind = "relay"\nneighbours = ["island"]\n',
                         "nodes.island"),
    "job_unknown_task": ('sequences = [["T1", "T2", "T3", "T4"]]', 'sequences = [["T1", "T9"]]',
                         "jobs.order.sequences[0][1]"),
    "job_sequence_item_not_an_id": ('sequences = [["T1", "T2", "T3", "T4"]]', "sequences = [[1]]",
                                    "jobs.order.sequences[0][0]"),
    "job_cycle": ('after = { T2 = ["T1"], T3 = ["T2"] }', 'after = { T2 = ["T1"], T3 = ["T2"], T1 = ["T3"] }',
                  "jobs.audit"),
    "job_repeat_in_sequence": ('sequences = [["T1", "T2", "T3", "T4"]]', 'sequences = [["T1", "T2", "T1"]]',
                               "jobs.order.sequences[0][2]"),
    "script_at_s_1e308": (APPEND, '\n[[script]]\nat_s = 1e308\ndrain = "R1"\n', "script[2].at_s"),
    "script_delay_1e308": (WHEN, WHEN + "\ndelay_s = 1e308", "script[0].delay_s"),
    "script_when_unknown_job": (WHEN, 'when = { kind = "job_done", job = "order-9" }', "script[0].when.job"),
    "script_when_field_the_kind_lacks": (WHEN, 'when = { kind = "job_done", task = "T2" }',
                                         "script[0].when.task"),
    "script_when_unknown_kind": (WHEN, 'when = { kind = "job_finished", job = "order-1" }',
                                 "script[0].when.kind"),
    "script_when_task_not_in_job": (WHEN, 'when = { kind = "task_start", job = "audit", task = "T4" }',
                                    "script[0].when.task"),
    "script_when_unknown_robot": (WHEN, 'when = { kind = "task_start", robot = "R9" }', "script[0].when.robot"),
    "script_drain_unknown_robot": (SCRIPT_DRAIN, 'drain = "R9"  #', "script[0].drain"),
    "script_when_and_at_s": (WHEN, WHEN + "\nat_s = 3", "script[0]"),
    "script_edit_unknown_kind": (SCRIPT_DRAIN, 'edit = { kind = "swap", task = "T1" }  #', "script[0].edit.kind"),
    "script_edit_bad_task_id": (SCRIPT_DRAIN, 'edit = { kind = "delete", task = "T 1" }  #', "script[0].edit.task"),
    "script_edit_program_bad": (SCRIPT_DRAIN, 'edit = { kind = "insert", task = "T5", after = "T4", '
                                              'program = [{ op = "wait", seconds = -1 }] }  #',
                                "script[0].edit.program[0].seconds"),
    "world_noise_1e308": (APPEND, "\n[world]\nnoise = 1e308\n", "world.noise"),
    "world_physics_hz_low": (APPEND, "\n[world]\nphysics_hz = 5\n", "world.physics_hz"),
    "world_seed_negative": (APPEND, "\n[world]\nseed = -1\n", "world.seed"),
    "world_seed_fraction": (APPEND, "\n[world]\nseed = 2.5\n", "world.seed"),
    "world_unknown_layout": (APPEND, '\n[world]\nlayout = "moon"\n', "world.layout"),
    "toml_duplicate_key": (NAME, 'name = "lab-a"\nname = "b"  ', "not valid TOML"),
    "toml_huge_integer": (SCALE, "time_scale = " + "9" * 5000 + "  ", "not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(SITE_CASES))
def test_bad_site_file(case, tmp_path, capsys):
    old, new, field = SITE_CASES[case]
    text = BASE + new if old is APPEND else mutate(old, new)
    path = tmp_path / f"{case}.toml"
    path.write_text(text, encoding="utf-8")
    line = refused(["validate", str(path)], capsys, f"{path}: ", field)
    assert line.startswith(f"teop: error: {path}: ")
    assert len(line) - len(str(path)) < 400, line  # ids and values are cut short, never echoed whole


# -- site files that are not site files -----------------------------------------------------


def _fifo(tmp: Path) -> Path:
    path = tmp / "fifo.toml"
    os.mkfifo(path)
    return path


def _sparse(tmp: Path) -> Path:
    path = tmp / "huge.toml"
    with open(path, "wb") as fh:
        fh.truncate(MAX_FILE_BYTES + 1)
    return path


def _write(name: str, data: bytes):
    def make(tmp: Path) -> Path:
        path = tmp / name
        path.write_bytes(data)
        return path
    return make


FILE_CASES = {
    "empty": (_write("empty.toml", b""), "empty"),
    "whitespace": (_write("ws.toml", b"  \n\t\n"), "empty"),
    "dev_zero": (lambda tmp: Path("/dev/zero"), "not a regular file"),
    "fifo": (_fifo, "FIFO"),
    "directory": (lambda tmp: tmp, "directory"),
    "missing": (lambda tmp: tmp / "missing.toml", "no such file"),
    "too_large": (_sparse, "larger than"),
    "binary_garbage": (_write("bin.toml", random.Random(7).randbytes(4096)), "UTF-8"),
    "utf16_bom": (_write("utf16.toml", BASE.encode("utf-16")), "UTF-16"),
    "latin1": (_write("latin1.toml", b'[site]\nname = "caf\xe9"\n'), "UTF-8"),
    "deep_arrays": (_write("deep1.toml", b"a = " + b"[\n" * 3000 + b"]\n" * 3000), "nested deeper"),
    "deep_inline_tables": (_write("deep2.toml", b"a = " + b"{ b = " * 3000 + b"1" + b" }" * 3000),
                           "nested deeper"),
    "deep_table_headers": (_write("deep3.toml", "".join(
        "[" + ".".join(["x"] * k) + "]\n" for k in range(1, 200)).encode()), "nested deeper"),
    "bom_then_garbage": (_write("bomg.toml", b"\xef\xbb\xbf[site\n"), "not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_bad_site_file_kind(case, tmp_path, capsys):
    make, words = FILE_CASES[case]
    path = make(tmp_path)
    refused(["validate", str(path)], capsys, f"{path}: ", words)


def test_a_utf8_byte_order_mark_is_dropped(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + BASE.encode())
    assert load_site(path).name == "lab-a"


@pytest.mark.parametrize("argv", [
    ["validate", "/dev/zero"],
    ["run", "DEEP", "--headless"],
    ["host", str(TIMED), "--node", "R1", "--connect", "garbage"],
])
def test_bad_inputs_in_a_real_process(argv, tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 3000 + "]" * 3000)
    argv = [str(deep) if a == "DEEP" else a for a in argv]
    proc = subprocess.run([PYTHON, "-m", "teop_hw", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=25)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.splitlines()) == 1, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


# -- jobs files -----------------------------------------------------------------------------

JOBS_CASES = {
    "site_table_in_jobs_file": ('[site]\nname = "x"\n', "site"),
    "no_jobs": ("# nothing\nx = 1\n", "x"),
    "jobs_empty": ("jobs = []\n", "jobs"),
    "unknown_task": ('[[jobs]]\nid = "j"\nsequences = [["T1", "T9"]]\n', "jobs.j.sequences[0][1]"),
    "count_1e308": ('[[jobs]]\nid = "j"\ncount = 1e308\nsequences = [["T1"]]\n', "jobs.j.count"),
    "count_over_limit": ('[[jobs]]\nid = "j"\ncount = 10001\nsequences = [["T1"]]\n', "jobs.j.count"),
    "too_many_jobs_in_all": ('[[jobs]]\nid = "a"\ncount = 6000\nsequences = [["T1"]]\n'
                             '[[jobs]]\nid = "b"\ncount = 6000\nsequences = [["T1"]]\n', "jobs.b.count"),
    "duplicate_ids": ('[[jobs]]\nid = "j"\nsequences = [["T1"]]\n' * 2, "jobs.j.id"),
    "bad_id": ('[[jobs]]\nid = "j\\u0007"\nsequences = [["T1"]]\n', "jobs[0].id"),
    "sequences_and_tasks": ('[[jobs]]\nid = "j"\nsequences = [["T1"]]\ntasks = ["T1"]\n', "jobs.j"),
    "after_unknown_task": ('[[jobs]]\nid = "j"\ntasks = ["T1"]\nafter = { T1 = ["T7"] }\n', "jobs.j.after.T1[0]"),
    "deep": ("a = " + "[" * 100 + "]" * 100 + "\n", "nested deeper"),
}


@pytest.mark.parametrize("case", sorted(JOBS_CASES))
def test_bad_jobs_file(case, tmp_path, capsys):
    text, field = JOBS_CASES[case]
    path = tmp_path / f"{case}.toml"
    path.write_text(text, encoding="utf-8")
    refused(["validate", str(BASE_PATH), str(path)], capsys, f"{path}: ", field)


def test_bad_jobs_file_that_is_a_device(capsys):
    refused(["validate", str(BASE_PATH), "/dev/zero"], capsys, "/dev/zero: ", "not a regular file")


# -- command-line flags ---------------------------------------------------------------------

SITE = str(BASE_PATH)
FLAG_CASES = {
    "run_time_scale_1e308": (["run", SITE, "--headless", "--time-scale", "1e308"], "--time-scale"),
    "robot_check_slot_word": (["robot", "check", "--driver", "sim", "--option", "slot=abc"], "--option slot"),
    "run_time_scale_zero": (["run", SITE, "--headless", "--time-scale", "0"], "--time-scale"),
    "run_time_scale_nan": (["run", SITE, "--headless", "--time-scale", "nan"], "--time-scale"),
    "run_time_scale_word": (["run", SITE, "--headless", "--time-scale", "fast"], "--time-scale"),
    "run_timeout_inf": (["run", SITE, "--headless", "--timeout", "inf"], "--timeout"),
    "run_port_zero": (["run", SITE, "--headless", "--port", "0"], "--port"),
    "run_port_too_big": (["run", SITE, "--headless", "--port", "70000"], "--port"),
    "run_processes_1000": (["run", SITE, "--headless", "--processes", "1000"], "--processes"),
    "run_robots_zero": (["run", SITE, "--headless", "--robots", "0"], "--robots"),
    "run_robots_more_than_the_site_has": (["run", SITE, "--headless", "--robots", "3"], "--robots 3"),
    "run_snapshot_at_negative": (["run", SITE, "--headless", "--snapshot-at", "-1"], "--snapshot-at"),
    "run_snapshot_without_world": (["run", SITE, "--headless", "--snapshot", "x.png"], "world"),
    "check_tolerance_negative": (["check", SITE, "--tolerance", "-1"], "--tolerance"),
    "host_connect_garbage": (["host", SITE, "--node", "R1", "--connect", "garbage"], "--connect"),
    "host_connect_bad_port": (["host", SITE, "--node", "R1", "--connect", "tcp/127.0.0.1:99999"], "--connect"),
    "host_connect_unknown_protocol": (["host", SITE, "--node", "R1", "--connect", "foo/127.0.0.1:7447"],
                                      "--connect"),
    "host_connect_no_port": (["host", SITE, "--node", "R1", "--connect", "tcp/127.0.0.1"], "--connect"),
    "host_connect_bad_ipv6": (["host", SITE, "--node", "R1", "--connect", "tcp/[::1:7447"], "--connect"),
    "host_unknown_node": (["host", SITE, "--node", "R9", "--connect", "tcp/127.0.0.1:7447"], "R9"),
    "host_no_connect": (["host", SITE, "--node", "R1"], "--connect"),
    "jdist_listen_word_port": (["jdist", SITE, "--listen", "tcp/0.0.0.0:http"], "--listen"),
    "jdist_listen_bad_host": (["jdist", SITE, "--listen", "tcp/exa mple:7447"], "--listen"),
    "submit_connect_ipv4_out_of_range": (["submit", "x.toml", "--site", SITE, "--connect", "tcp/300.1.1.1:7447"],
                                         "--connect"),
    "bench_pipeline_robots_zero": (["bench", "pipeline", "--robots", "0,1"], "--robots"),
    "bench_pipeline_task_seconds_1e308": (["bench", "pipeline", "--task-seconds", "1e308"], "--task-seconds"),
    "bench_idle_relays_negative": (["bench", "idle", "--relays", "-1"], "--relays"),
    "validate_without_arguments": (["validate"], "usage: teop validate"),
    "unknown_command": (["frobnicate"], "invalid choice"),
}


@pytest.mark.parametrize("case", sorted(FLAG_CASES))
def test_bad_flag(case, capsys):
    argv, word = FLAG_CASES[case]
    refused(argv, capsys, word)


def test_validate_without_arguments_names_only_the_site_as_required(capsys):
    line = refused(["validate"], capsys, "SITE.toml")
    assert "required: SITE.toml (" in line  # JOBS.toml is optional, and the usage says so
    assert "[JOBS.toml ...]" in line


# -- teop edit argument sets ---------------------------------------------------------------

EDIT = ["--site", SITE, "--connect", "tcp/127.0.0.1:7447"]
EDIT_CASES = {
    "task_not_an_id": (["insert", "x y;", "--after", "T1"], "TASK"),
    "task_terminal_escape": (["delete", "\x1b[2J"], "TASK"),
    "task_too_long": (["delete", "T" * 500], "TASK"),
    "after_not_an_id": (["move", "T1", "--after", "T 2"], "--after"),
    "insert_without_after": (["insert", "T1"], "--after"),
    "delete_with_after": (["delete", "T1", "--after", "T2"], "--after"),
    "move_after_itself": (["move", "T1", "--after", "T1"], "--after"),
    "move_with_program": (["move", "T1", "--after", "T2", "--program", '[{op = "sort"}]'], "--program"),
    "program_not_toml": (["replace", "T1", "--program", "[{op = sort"], "--program"),
    "program_deep": (["replace", "T1", "--program", "[" * 3000 + "]" * 3000], "--program"),
    "program_unknown_op": (["replace", "T1", "--program", '[{op = "fly"}]'], "--program[0].op"),
    "program_wait_1e308": (["replace", "T1", "--program", '[{op = "wait", seconds = 1e308}]'],
                           "--program[0].seconds"),
    "resources_empty_item": (["replace", "T1", "--resources", "rack,,packing"], "--resources[1]"),
    "resources_twice": (["replace", "T1", "--resources", "rack,rack"], "--resources"),
    "duration_zero": (["replace", "T1", "--duration", "0"], "--duration"),
    "duration_1e308": (["replace", "T1", "--duration", "1e308"], "--duration"),
    "kind_unknown": (["swap", "T1"], "invalid choice"),
}


@pytest.mark.parametrize("case", sorted(EDIT_CASES))
def test_bad_edit_command(case, capsys):
    args, word = EDIT_CASES[case]
    line = refused(["edit", *args, *EDIT], capsys, word)
    assert len(line) < 400


# -- fleet commands -------------------------------------------------------------------------

FLEET = ["--site", SITE, "--connect", "tcp/127.0.0.1:7447"]
FLEET_CASES = {
    "unknown_robot": (["drain", "R9"], "no robot node 'R9'"),
    "not_a_robot": (["drain", "gateway"], "no robot node 'gateway'"),
    "robot_id_with_control_characters": (["resume", "R1\x1b[0m\n"], "no robot node"),
    "unknown_action": (["evict", "R1"], "invalid choice"),
    "bad_endpoint": (["drain", "R1", "--site", SITE, "--connect", "tcp/:7447"], "--connect"),
}


@pytest.mark.parametrize("case", sorted(FLEET_CASES))
def test_bad_fleet_command(case, capsys):
    args, word = FLEET_CASES[case]
    refused(["fleet", *args, *(FLEET if "--site" not in args else [])], capsys, word)


# -- edits as they arrive on the wire (J_Dist's jdist/edit queryable) -------------------------

WIRE_CASES = {
    "not_json": (b"{kind: insert", ""),
    "not_utf8": (b"\xff\xfe{}", ""),
    "deep": (b"[" * 100_000 + b"]" * 100_000, ""),
    "too_large": (b'{"kind": "delete", "task": "' + b"T" * 2_000_000 + b'"}', ""),
    "a_list": (b'["delete", "T1"]', ""),
    "missing_kind": (b'{"task": "T1"}', "kind"),
    "unknown_kind": (b'{"kind": "swap", "task": "T1"}', "kind"),
    "unknown_field": (b'{"kind": "delete", "task": "T1", "force": true}', "force"),
    "task_a_number": (b'{"kind": "delete", "task": 7}', "task"),
    "task_not_an_id": (b'{"kind": "delete", "task": "x y;"}', "task"),
    "duration_a_string": (b'{"kind": "replace", "task": "T1", "duration_s": "5"}', "duration_s"),
    "duration_huge": (b'{"kind": "replace", "task": "T1", "duration_s": 1e308}', "duration_s"),
    "resources_not_a_list": (b'{"kind": "replace", "task": "T1", "resources": "rack"}', "resources"),
    "program_bad_op": (b'{"kind": "replace", "task": "T1", "program": [{"op": "rm -rf"}]}', "program[0].op"),
    "insert_without_after": (b'{"kind": "insert", "task": "T5", "program": ["sort"]}', "after"),
}


@pytest.mark.parametrize("case", sorted(WIRE_CASES))
def test_bad_edit_message(case):
    payload, field = WIRE_CASES[case]
    with pytest.raises(MalformedEdit) as info:
        parse_edit(payload)
    exc = info.value
    assert isinstance(exc, ValueError)  # J_Dist's handler refuses malformed payloads by that
    assert exc.exit_code == 2
    message = str(exc)
    assert "\n" not in message and len(message) < 400, message
    if field:
        assert exc.field.startswith(field), (exc.field, message)


def test_a_good_edit_message_round_trips():
    edit = Edit("insert", "T5", after="T4", program=({"op": "sort"},), resources=("packing",), duration_s=2.0)
    assert parse_edit(str(edit.to_json()).replace("'", '"')) == edit


# -- the corpus as a whole ------------------------------------------------------------------


def test_the_corpus_has_at_least_80_bad_inputs():
    count = (len(SITE_CASES) + len(FILE_CASES) + len(JOBS_CASES) + 1 + len(FLAG_CASES) + len(EDIT_CASES)
             + len(FLEET_CASES) + len(WIRE_CASES))
    assert count >= 80, count


def test_every_limit_refuses_its_bounds_and_non_finite_numbers():
    for name, limit in LIMITS.items():
        above = limit.hi + 1
        assert limit.check(above), name
        assert limit.check(limit.lo - 1), name
        if limit.open_lo:
            assert limit.check(limit.lo), name
        if not limit.integer:
            assert limit.check(float("nan")) and limit.check(float("inf")), name
        assert limit.check(True), name  # a boolean is never a number
        assert limit.check(limit.hi) is None, name


# -- fuzz: random mutations of the valid site -----------------------------------------------

_VALUES = ["1e308", "-1e308", "nan", "-inf", "0", "-1", "1", "2.5", "10001", "9" * 40, '"x y;"', '""',
           '"\\u0000"', "true", "[]", "{}", "[[]]", '["T1", "T1"]', "{ a = 1 }", '"' + "z" * 100 + '"',
           "[" * 40 + "]" * 40, '"T1"', '"gateway"', '"R2"', "1979-05-27T07:32:00Z"]


@st.composite
def _mutated(draw) -> str:
    lines = BASE.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["value"] * 6 + ["drop", "dup", "junk", "swap", "cut"]))
        if op == "value" and "=" in lines[i]:
            key = lines[i].split("=", 1)[0]
            lines[i] = f"{key}= {draw(st.sampled_from(_VALUES))}"
        elif op == "drop":
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "junk":
            pos = draw(st.integers(0, len(lines[i])))
            junk = draw(st.text(alphabet="[]{}=,\"'#.\\ \tabc01\x00\ufeff", max_size=6))
            lines[i] = lines[i][:pos] + junk + lines[i][pos:]
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        else:
            lines = lines[:max(i, len(lines) // 2)]
        if not lines:
            lines = [""]
    return "\n".join(lines) + "\n"


_FUZZ_DIR = Path(tempfile.mkdtemp(prefix="teop-fuzz-"))


@settings(max_examples=600, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(_mutated())
def test_fuzzed_site_is_a_site_or_one_config_error(text):
    path = _FUZZ_DIR / "fuzz.toml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        site = load_site(path)
    except ConfigError as exc:
        message = str(exc)
        assert message.startswith(str(path)), message
        assert "\n" not in message and "\r" not in message, repr(message)
        assert exc.exit_code == 2
    else:
        assert isinstance(site, Site) and site.robot_nodes


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8)
    | st.sampled_from(["insert", "delete", "move", "replace", "T1", "T2", "rack", "sort", "wait"]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["kind", "task", "after", "program", "resources", "duration_s", "op", "seconds", "x"]),
        inner, max_size=5),
    max_leaves=20)


@settings(max_examples=400, deadline=None, derandomize=True, database=None)
@given(_JSON)
def test_fuzzed_edit_is_an_edit_or_one_malformed_edit(data):
    try:
        edit = Edit.from_json(data)
    except MalformedEdit as exc:
        assert "\n" not in str(exc) and isinstance(exc, ValueError)
    else:
        assert Edit.from_json(edit.to_json()) == edit  # what is accepted survives the wire


_SITE = load_site(BASE_PATH)
_JOB_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6)
    | st.sampled_from(["T1", "T2", "T3", "T4", "j1", "order-1"]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["jobs", "id", "count", "sequences", "tasks", "after", "T2", "x"]), inner, max_size=4),
    max_leaves=24)


@settings(max_examples=400, deadline=None, derandomize=True, database=None)
@given(_JOB_JSON)
def test_fuzzed_submission_is_jobs_or_one_config_error(data):
    from teop_hw.config import jobs_from_json

    try:
        jobs = jobs_from_json(data, "<submit>", _SITE, taken=[j.id for j in _SITE.jobs])
    except ConfigError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("<submit>")
    else:
        assert all(set(j.tasks) <= set(_SITE.tasks) for j in jobs)
