"""Site-file validation: every bad input is one ConfigError naming file, field and reason.

Only public interfaces are used: ``teop_hw.config.load_site`` and ``python -m teop_hw
validate``. Sites are written as hand-made TOML text: a minimal valid site is split into
sections, and each test replaces (or drops) the sections it needs to break.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from teop_hw.config import load_site
from teop_hw.errors import ConfigError
from teop_hw.model import NodeKind

ROOT = Path(__file__).resolve().parent.parent
PYTHON = str(ROOT / ".venv" / "bin" / "python")
if not Path(PYTHON).exists():  # pragma: no cover - fall back to whatever runs the tests
    PYTHON = sys.executable

# -- the minimal valid site, section by section ------------------------------------------

SITE = """\
[site]
name = "t"
"""

DISTRIBUTOR = """\
[distributor]
neighbours = ["R1"]
"""

RESOURCES = """\
[[resources]]
id = "psi1"
"""

TASKS = """\
[[tasks]]
id = "T1"
resources = ["psi1"]
duration_s = 1.0
program = [{ op = "sort" }]
"""

NODES = """\
[[nodes]]
id = "R1"
kind = "robot"
driver = "timed"
neighbours = ["X1"]

[[nodes]]
id = "X1"
kind = "relay"
neighbours = ["R1"]
"""

JOBS = """\
[[jobs]]
id = "J1"
sequences = [["T1"]]
"""

SECTIONS = ("site", "distributor", "resources", "tasks", "nodes", "jobs")
BASE = dict(zip(SECTIONS, (SITE, DISTRIBUTOR, RESOURCES, TASKS, NODES, JOBS)))


def site_text(*, extra: str = "", **sections: str | None) -> str:
    """The minimal site with some sections replaced (a string) or dropped (None)."""
    unknown = set(sections) - set(SECTIONS)
    assert not unknown, f"no such section {unknown}"
    parts = []
    for name in SECTIONS:
        text = sections.get(name, BASE[name])
        if text is not None:
            parts.append(text)
    if extra:
        parts.append(extra)
    return "\n".join(parts)


def task(tid: str, resources: str = '["psi1"]', duration: str = "1.0",
         program: str = '[{ op = "sort" }]', extra: str = "") -> str:
    """One [[tasks]] table as TOML text."""
    return (f'[[tasks]]\nid = "{tid}"\nresources = {resources}\nduration_s = {duration}\n'
            f"program = {program}\n{extra}\n")


def tasks(*ids: str) -> str:
    return "".join(task(t) for t in ids)


def with_program(program: str) -> str:
    return task("T1", program=program)


def node(nid: str, kind: str, neighbours: str, extra: str = "") -> str:
    """One [[nodes]] table; robot nodes get driver = "timed" unless ``extra`` says otherwise."""
    driver = 'driver = "timed"\n' if kind == "robot" and "driver" not in extra else ""
    return f'[[nodes]]\nid = "{nid}"\nkind = "{kind}"\n{driver}neighbours = {neighbours}\n{extra}\n'


def job(body: str, jid: str = "J1") -> str:
    return f'[[jobs]]\nid = "{jid}"\n{body}\n'


@pytest.fixture
def write(tmp_path: Path):
    """write(text=None, **sections) -> path of a site file in tmp_path."""
    counter = iter(range(10_000))

    def _write(text: str | None = None, *, name: str | None = None, **sections) -> Path:
        path = tmp_path / (name or f"site{next(counter)}.toml")
        path.write_text(site_text(**sections) if text is None else text, encoding="utf-8")
        return path

    return _write


def expect_error(path: Path, field: str, *words: str) -> ConfigError:
    """load_site(path) must raise a one-line ConfigError on ``field`` mentioning ``words``."""
    with pytest.raises(ConfigError) as info:
        load_site(path)
    exc = info.value
    message = str(exc)
    assert exc.file == str(path), message
    assert exc.field == field, message
    assert "\n" not in message and "\r" not in message, repr(message)
    assert message.startswith(str(path)), message
    if field:
        assert field in message, message
    for word in words:
        assert word.lower() in message.lower(), message
    return exc


# -- the file itself ------------------------------------------------------------------------


def test_empty_file(write):
    expect_error(write(""), "", "empty")


def test_whitespace_only_file(write):
    expect_error(write("  \n\t\n   \n"), "", "empty")


def test_not_toml(write):
    expect_error(write("[site\nname = 't'\n"), "", "TOML")


def test_not_toml_garbage(write):
    expect_error(write("this is : not toml {{{\n"), "", "TOML")


def test_duplicate_toml_key_is_a_syntax_error(write):
    expect_error(write(site_text(site='[site]\nname = "t"\nname = "u"\n')), "", "TOML")


def test_not_utf8(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'[site]\nname = "caf\xe9"\n\xff\xfe\n')
    expect_error(path, "", "UTF-8")


def test_directory_instead_of_file(tmp_path):
    path = tmp_path / "adir.toml"
    path.mkdir()
    expect_error(path, "", "directory")


def test_missing_file(tmp_path):
    expect_error(tmp_path / "nope.toml", "", "no such file")


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root can read any file")
def test_unreadable_file(write):
    path = write()
    path.chmod(0)
    try:
        expect_error(path, "")
    finally:
        path.chmod(0o644)


def test_load_site_accepts_str_path(write):
    path = write("")
    with pytest.raises(ConfigError) as info:
        load_site(str(path))
    assert info.value.file == str(path)


# -- [site] and the top level ---------------------------------------------------------------


def test_missing_site_table(write):
    expect_error(write(site=None), "site", "missing")


def test_site_not_a_table(write):
    expect_error(write(site='site = "t"\n'), "site", "table")


def test_site_name_missing(write):
    expect_error(write(site='[site]\nprefix = "teop/t"\n'), "site.name", "missing")


def test_site_name_wrong_type(write):
    expect_error(write(site="[site]\nname = 5\n"), "site.name", "integer")


def test_site_name_not_an_id(write):
    expect_error(write(site='[site]\nname = "has space"\n'), "site.name", "not a valid id")


@pytest.mark.parametrize("prefix", ["teop//t", "/teop/t", "teop/t/", "teop/*", "teop t", ""])
def test_bad_prefix(write, prefix):
    expect_error(write(site=f'[site]\nname = "t"\nprefix = "{prefix}"\n'), "site.prefix",
                 "prefix")


def test_prefix_wrong_type(write):
    expect_error(write(site='[site]\nname = "t"\nprefix = 3\n'), "site.prefix", "string")


@pytest.mark.parametrize("value, words", [
    ("0", ["> 0"]),
    ("0.0", ["> 0"]),
    ("-1", ["> 0"]),
    ("-0.5", ["> 0"]),
    ('"fast"', ["number", "string"]),
    ("true", ["number", "boolean"]),
    ("false", ["number", "boolean"]),
    ("[1]", ["number", "list"]),
])
def test_bad_time_scale(write, value, words):
    expect_error(write(site=f'[site]\nname = "t"\ntime_scale = {value}\n'), "site.time_scale",
                 *words)


def test_time_scale_nan(write):
    expect_error(write(site='[site]\nname = "t"\ntime_scale = nan\n'), "site.time_scale")


def test_unknown_key_in_site(write):
    expect_error(write(site='[site]\nname = "t"\nnmae = "u"\n'), "site.nmae", "unknown key")


def test_unknown_top_level_key(write):
    expect_error(write(extra="[robots]\nR1 = 1\n"), "robots", "unknown key")


def test_unknown_top_level_key_typo(write):
    expect_error(write(jobs=None, extra='[[job]]\nid = "J1"\nsequences = [["T1"]]\n'), "job",
                 "unknown key", "jobs")


def test_unknown_key_with_newline_stays_one_line(write):
    path = write(site='[site]\nname = "t"\n"bad\\nkey" = 1\n')  # the TOML key is "bad<LF>key"
    with pytest.raises(ConfigError) as info:
        load_site(path)
    assert "unknown key" in str(info.value)
    assert info.value.field.startswith("site.")
    assert "\n" not in str(info.value), repr(str(info.value))


def test_id_with_trailing_newline_rejected(write):
    expect_error(write(site='[site]\nname = "t\\n"\n'), "site.name", "not a valid id")


def test_migration_unknown_key(write):
    expect_error(write(extra="[migration]\nack_timeout = 1.0\n"), "migration.ack_timeout",
                 "unknown key")


def test_migration_negative(write):
    expect_error(write(extra="[migration]\nack_timeout_s = -1\n"), "migration.ack_timeout_s",
                 "> 0")


def test_migration_max_below_base(write):
    expect_error(write(extra="[migration]\nbackoff_base_s = 2.0\nbackoff_max_s = 1.0\n"),
                 "migration.backoff_max_s", "backoff_base_s")


# -- resources ------------------------------------------------------------------------------


def test_duplicate_resource_id(write):
    expect_error(write(resources=RESOURCES + RESOURCES), "resources[1].id", "duplicate", "psi1")


def test_resource_without_id(write):
    expect_error(write(resources='[[resources]]\ndescription = "x"\n'), "resources[0].id",
                 "missing")


def test_resource_unknown_key(write):
    expect_error(write(resources='[[resources]]\nid = "psi1"\nkind = "rack"\n'),
                 "resources.psi1.kind", "unknown key")


def test_resources_not_array_of_tables(write):
    # top-level keys must come before the first [table]
    expect_error(write('resources = ["psi1"]\n' + site_text(resources=None)), "resources[0]",
                 "table")


def test_resources_not_a_list(write):
    expect_error(write('resources = "psi1"\n' + site_text(resources=None)), "resources",
                 "array of tables")


# -- tasks ----------------------------------------------------------------------------------


def test_unknown_key_in_task(write):
    text = ('[[tasks]]\nid = "T1"\nresources = ["psi1"]\nduraton_s = 1.0\n'
            'program = [{ op = "sort" }]\n')
    exc = expect_error(write(tasks=text), "tasks.T1.duraton_s", "unknown key")
    assert "duration_s" in str(exc)  # the allowed keys are listed


def test_duplicate_task_id(write):
    expect_error(write(tasks=TASKS + TASKS), "tasks[1].id", "duplicate", "T1")


def test_task_without_id(write):
    expect_error(write(tasks='[[tasks]]\nresources = ["psi1"]\nduration_s = 1\n'
                             'program = ["sort"]\n'), "tasks[0].id", "missing")


def test_task_with_empty_resources(write):
    expect_error(write(tasks=task("T1", resources="[]")), "tasks.T1.resources", "at least one")


def test_task_with_resources_missing(write):
    expect_error(write(tasks='[[tasks]]\nid = "T1"\nduration_s = 1\nprogram = ["sort"]\n'),
                 "tasks.T1.resources", "missing")


def test_task_names_unknown_resource(write):
    expect_error(write(tasks=task("T1", resources='["psi1", "psi9"]')), "tasks.T1.resources[1]",
                 "unknown resource", "psi9")


def test_task_first_resource_unknown(write):
    expect_error(write(tasks=task("T3", resources='["nope"]'),
                       jobs=job('sequences = [["T3"]]')),
                 "tasks.T3.resources[0]", "unknown resource")


def test_task_resource_listed_twice(write):
    expect_error(write(tasks=task("T1", resources='["psi1", "psi1"]')), "tasks.T1.resources",
                 "twice")


def test_task_resource_not_a_string(write):
    expect_error(write(tasks=task("T1", resources="[1]")), "tasks.T1.resources[0]",
                 "not a valid id")


@pytest.mark.parametrize("value", ["0", "0.0", "-1", "-2.5"])
def test_task_duration_not_positive(write, value):
    expect_error(write(tasks=task("T1", duration=value)), "tasks.T1.duration_s", "> 0")


@pytest.mark.parametrize("value, word", [('"1"', "string"), ("true", "boolean")])
def test_task_duration_wrong_type(write, value, word):
    expect_error(write(tasks=task("T1", duration=value)), "tasks.T1.duration_s", word)


def test_task_duration_nan(write):
    expect_error(write(tasks=task("T1", duration="nan")), "tasks.T1.duration_s")


def test_task_duration_missing(write):
    expect_error(write(tasks='[[tasks]]\nid = "T1"\nresources = ["psi1"]\nprogram = ["sort"]\n'),
                 "tasks.T1.duration_s", "missing")


# -- programs -------------------------------------------------------------------------------


def test_program_empty(write):
    expect_error(write(tasks=with_program("[]")), "tasks.T1.program", "non-empty")


def test_program_missing(write):
    expect_error(write(tasks='[[tasks]]\nid = "T1"\nresources = ["psi1"]\nduration_s = 1\n'),
                 "tasks.T1.program", "missing")


def test_program_not_a_list(write):
    expect_error(write(tasks=with_program('"sort"')), "tasks.T1.program", "list")


def test_program_unknown_op(write):
    expect_error(write(tasks=with_program('[{ op = "sort" }, { op = "fly" }]')),
                 "tasks.T1.program[1].op", "unknown op", "fly")


def test_program_unknown_op_as_string_step(write):
    expect_error(write(tasks=with_program('["explode"]')), "tasks.T1.program[0].op",
                 "unknown op")


def test_program_step_without_op(write):
    expect_error(write(tasks=with_program("[{ value = 1 }]")), "tasks.T1.program[0].op",
                 "missing")


def test_program_step_not_a_table(write):
    expect_error(write(tasks=with_program("[3]")), "tasks.T1.program[0]", "table")


def test_program_step_unknown_argument(write):
    expect_error(write(tasks=with_program('[{ op = "add", vaule = 2 }]')),
                 "tasks.T1.program[0].vaule", "unknown argument")


def test_program_step_argument_of_argless_op(write):
    expect_error(write(tasks=with_program('[{ op = "sort", value = 2 }]')),
                 "tasks.T1.program[0].value", "unknown argument")


def test_wait_without_seconds(write):
    expect_error(write(tasks=with_program('[{ op = "wait" }]')), "tasks.T1.program[0].seconds",
                 "required")


def test_wait_negative_seconds(write):
    expect_error(write(tasks=with_program('[{ op = "wait", seconds = -1 }]')),
                 "tasks.T1.program[0].seconds", ">= 0")


@pytest.mark.parametrize("value", ["0", "0.0"])
def test_div_by_zero(write, value):
    expect_error(write(tasks=with_program(f'[{{ op = "div", value = {value} }}]')),
                 "tasks.T1.program[0].value", "not be 0")


@pytest.mark.parametrize("step", [
    '{ op = "add", value = "3" }',
    '{ op = "wait", seconds = "1" }',
    '{ op = "sub", value = true }',
    '{ op = "div", value = [2] }',
])
def test_program_argument_wrong_type(write, step):
    expect_error(write(tasks=with_program(f'[{{ op = "sort" }}, {step}]')),
                 f"tasks.T1.program[1].{'seconds' if 'wait' in step else 'value'}", "wrong type")


def test_program_error_in_second_task_names_that_task(write):
    expect_error(write(tasks=TASKS + task("T2", program='[{ op = "nop" }]')),
                 "tasks.T2.program[0].op", "unknown op")


# -- nodes ----------------------------------------------------------------------------------


def test_duplicate_node_id(write):
    nodes = NODES + node("R1", "relay", '["X1"]')
    expect_error(write(nodes=nodes), "nodes[2].id", "duplicate", "R1")


def test_node_id_jdist_reserved(write):
    nodes = NODES + node("jdist", "relay", '["R1"]')
    expect_error(write(nodes=nodes), "nodes[2].id", "reserved")


def test_node_without_id(write):
    expect_error(write(nodes=NODES + '[[nodes]]\nkind = "relay"\nneighbours = ["R1"]\n'),
                 "nodes[2].id", "missing")


def test_node_unknown_key(write):
    nodes = node("R1", "robot", '["X1"]', extra="neighbors = []") + node("X1", "relay", '["R1"]')
    expect_error(write(nodes=nodes), "nodes.R1.neighbors", "unknown key")


def test_node_unknown_kind(write):
    nodes = node("R1", "robot", '["X1"]') + node("X1", "router", '["R1"]')
    expect_error(write(nodes=nodes), "nodes.X1.kind", "unknown kind", "router")


def test_node_kind_missing(write):
    nodes = node("R1", "robot", '["X1"]') + '[[nodes]]\nid = "X1"\nneighbours = ["R1"]\n'
    expect_error(write(nodes=nodes), "nodes.X1.kind", "missing")


def test_node_neighbour_unknown(write):
    nodes = node("R1", "robot", '["X9"]') + node("X1", "relay", '["R1"]')
    expect_error(write(nodes=nodes), "nodes.R1.neighbours[0]", "unknown node", "X9")


def test_node_second_neighbour_unknown(write):
    nodes = node("R1", "robot", '["X1", "X9"]') + node("X1", "relay", '["R1"]')
    expect_error(write(nodes=nodes), "nodes.R1.neighbours[1]", "unknown node", "X9")


def test_node_its_own_neighbour(write):
    nodes = node("R1", "robot", '["X1"]') + node("X1", "relay", '["R1", "X1"]')
    expect_error(write(nodes=nodes), "nodes.X1.neighbours[1]", "own neighbour")


def test_node_with_no_neighbours(write):
    nodes = node("R1", "robot", '["X1"]') + node("X1", "relay", "[]")
    expect_error(write(nodes=nodes), "nodes.X1.neighbours", "empty")


def test_node_with_neighbours_missing(write):
    nodes = node("R1", "robot", '["X1"]') + '[[nodes]]\nid = "X1"\nkind = "relay"\n'
    expect_error(write(nodes=nodes), "nodes.X1.neighbours", "missing")


def test_node_neighbour_listed_twice(write):
    nodes = node("R1", "robot", '["X1", "X1"]') + node("X1", "relay", '["R1"]')
    expect_error(write(nodes=nodes), "nodes.R1.neighbours", "twice")


def test_robot_node_without_driver(write):
    nodes = ('[[nodes]]\nid = "R1"\nkind = "robot"\nneighbours = ["X1"]\n'
             + node("X1", "relay", '["R1"]'))
    expect_error(write(nodes=nodes), "nodes.R1.driver", "missing")


def test_robot_node_unknown_driver(write):
    nodes = node("R1", "robot", '["X1"]', extra='driver = "warp"') + node("X1", "relay", '["R1"]')
    exc = expect_error(write(nodes=nodes), "nodes.R1.driver", "unknown driver", "warp")
    assert "timed" in str(exc)  # the known drivers are listed


def test_robot_node_driver_wrong_type(write):
    nodes = node("R1", "robot", '["X1"]', extra="driver = 1") + node("X1", "relay", '["R1"]')
    expect_error(write(nodes=nodes), "nodes.R1.driver", "string")


def test_robot_options_not_a_table(write):
    nodes = node("R1", "robot", '["X1"]', extra='options = "fast"') + node("X1", "relay", '["R1"]')
    expect_error(write(nodes=nodes), "nodes.R1.options", "table")


def test_relay_node_with_driver(write):
    nodes = node("R1", "robot", '["X1"]') + node("X1", "relay", '["R1"]', extra='driver = "timed"')
    expect_error(write(nodes=nodes), "nodes.X1.driver", "only robot nodes")


def test_relay_node_with_options(write):
    nodes = node("R1", "robot", '["X1"]') + node("X1", "relay", '["R1"]', extra="options = {}")
    expect_error(write(nodes=nodes), "nodes.X1.options", "only robot nodes")


def test_resource_node_with_driver(write):
    nodes = node("R1", "robot", '["P1"]') + node("P1", "resource", '["R1"]',
                                                 extra='driver = "timed"')
    expect_error(write(nodes=nodes), "nodes.P1.driver", "only robot nodes")


def test_resource_node_unknown_resource(write):
    nodes = node("R1", "robot", '["P1"]') + node("P1", "resource", '["R1"]',
                                                 extra='resource = "psi9"')
    expect_error(write(nodes=nodes), "nodes.P1.resource", "unknown resource", "psi9")


def test_relay_node_with_resource(write):
    nodes = node("R1", "robot", '["X1"]') + node("X1", "relay", '["R1"]', extra='resource = "psi1"')
    expect_error(write(nodes=nodes), "nodes.X1.resource", "only resource nodes")


def test_no_nodes_at_all(write):
    expect_error(write(nodes=None), "nodes", "at least one node")


def test_node_unreachable_from_distributor(write):
    nodes = (NODES + node("Y1", "relay", '["Y2"]') + node("Y2", "robot", '["Y1"]'))
    expect_error(write(nodes=nodes), "nodes.Y1", "unreachable")


def test_node_reachable_only_through_second_entry_is_fine(write):
    nodes = NODES + node("Y1", "relay", '["Y2"]') + node("Y2", "robot", '["Y1"]')
    site = load_site(write(nodes=nodes, distributor='[distributor]\nneighbours = ["R1", "Y2"]\n'))
    assert set(site.nodes) == {"R1", "X1", "Y1", "Y2"}
    assert site.distributor_neighbours == ("R1", "Y2")


# -- distributor ----------------------------------------------------------------------------


def test_distributor_missing(write):
    expect_error(write(distributor=None), "distributor", "missing")


def test_distributor_neighbour_unknown(write):
    expect_error(write(distributor='[distributor]\nneighbours = ["R1", "Q7"]\n'),
                 "distributor.neighbours[1]", "unknown node", "Q7")


def test_distributor_neighbours_empty(write):
    expect_error(write(distributor="[distributor]\nneighbours = []\n"), "distributor.neighbours",
                 "empty")


def test_distributor_unknown_key(write):
    expect_error(write(distributor='[distributor]\nneighbours = ["R1"]\nlisten = "tcp"\n'),
                 "distributor.listen", "unknown key")


def test_site_without_robot_node(write):
    nodes = node("X1", "relay", '["X2"]') + node("X2", "relay", '["X1"]')
    expect_error(write(nodes=nodes, distributor='[distributor]\nneighbours = ["X1"]\n'), "nodes",
                 "no robot")


# -- jobs -----------------------------------------------------------------------------------


def test_job_with_unknown_task_in_sequences(write):
    expect_error(write(jobs=job('sequences = [["T1", "T7"]]')), "jobs.J1.sequences[0][1]",
                 "unknown task", "T7")


def test_job_with_unknown_task_in_tasks(write):
    expect_error(write(jobs=job('tasks = ["T7"]')), "jobs.J1.tasks[0]", "unknown task", "T7")


def test_job_with_both_sequences_and_tasks(write):
    expect_error(write(jobs=job('sequences = [["T1"]]\ntasks = ["T1"]')), "jobs.J1",
                 "either", "sequences", "tasks")


def test_job_with_neither_sequences_nor_tasks(write):
    expect_error(write(jobs=job('description = "nothing to do"')), "jobs.J1", "either")


def test_job_with_sequences_and_after(write):
    expect_error(write(tasks=tasks("T1", "T2"),
                       jobs=job('sequences = [["T1", "T2"]]\nafter = { T2 = ["T1"] }')),
                 "jobs.J1.after", "after")


def test_job_without_id(write):
    expect_error(write(jobs='[[jobs]]\nsequences = [["T1"]]\n'), "jobs[0].id", "missing")


def test_job_unknown_key(write):
    expect_error(write(jobs=job('sequences = [["T1"]]\nrepeat = 2')), "jobs.J1.repeat",
                 "unknown key")


def test_cyclic_job_via_after(write):
    exc = expect_error(write(tasks=tasks("T1", "T2"),
                             jobs=job('tasks = ["T1", "T2"]\nafter = { T1 = ["T2"], T2 = ["T1"] }')),
                       "jobs.J1", "cyclic")
    assert "T1" in str(exc) and "T2" in str(exc)


def test_cyclic_job_three_tasks(write):
    expect_error(write(tasks=tasks("T1", "T2", "T3"),
                       jobs=job('tasks = ["T1", "T2", "T3"]\n'
                                'after = { T2 = ["T1"], T3 = ["T2"], T1 = ["T3"] }')),
                 "jobs.J1", "cyclic")


def test_task_after_itself(write):
    expect_error(write(jobs=job('tasks = ["T1"]\nafter = { T1 = ["T1"] }')), "jobs.J1", "cyclic")


def test_task_repeated_in_one_sequence(write):
    expect_error(write(tasks=tasks("T1", "T2"), jobs=job('sequences = [["T1", "T2", "T1"]]')),
                 "jobs.J1.sequences[0][2]", "already step 0 of this sequence")


def test_task_repeated_back_to_back(write):
    expect_error(write(jobs=job('sequences = [["T1", "T1"]]')), "jobs.J1.sequences[0][1]", "already step 0")


def test_task_template_in_two_sequences(write):
    """A task is a template: two sequences of one job may each run an instance of it."""
    site = load_site(write(tasks=tasks("T1", "T2"), jobs=job('sequences = [["T1", "T2"], ["T1", "T2"]]')))
    assert site.jobs[0].sequences == (("T1", "T2"), ("T1", "T2"))


def test_task_with_two_predecessors_merge(write):
    exc = expect_error(write(tasks=tasks("T1", "T2", "T3"),
                             jobs=job('tasks = ["T1", "T2", "T3"]\nafter = { T3 = ["T1", "T2"] }')),
                       "jobs.J1", "T3", "waits for 2")
    assert "T1" in str(exc) and "T2" in str(exc)


def test_task_with_two_successors_fork(write):
    expect_error(write(tasks=tasks("T1", "T2", "T3"),
                       jobs=job('tasks = ["T1", "T2", "T3"]\nafter = { T2 = ["T1"], T3 = ["T1"] }')),
                 "jobs.J1", "T1", "followed by 2")


def test_sequences_share_templates_not_steps(write):
    """Explicit sequences are independent: a shared task id is two instances, not a fork or merge."""
    site = load_site(write(tasks=tasks("T1", "T2", "T3"), jobs=job('sequences = [["T1", "T2"], ["T1", "T3"]]')))
    assert site.jobs[0].sequences == (("T1", "T2"), ("T1", "T3"))
    site = load_site(write(tasks=tasks("T1", "T2", "T3"), jobs=job('sequences = [["T1", "T3"], ["T2", "T3"]]')))
    assert site.jobs[0].sequences == (("T1", "T3"), ("T2", "T3"))


def test_duplicate_job_ids(write):
    expect_error(write(jobs=JOBS + JOBS), "jobs.J1.id", "duplicate job id", "J1")


def test_duplicate_job_id_from_count_expansion(write):
    jobs = job('count = 2\nsequences = [["T1"]]', jid="X") + job('sequences = [["T1"]]', jid="X-2")
    expect_error(write(jobs=jobs), "jobs.X-2.id", "duplicate job id")


@pytest.mark.parametrize("value", ["0", "-3"])
def test_count_not_positive(write, value):
    expect_error(write(jobs=job(f'count = {value}\nsequences = [["T1"]]')), "jobs.J1.count", "1 to")


@pytest.mark.parametrize("value, word", [("2.5", "integer"), ('"2"', "string"),
                                         ("true", "boolean")])
def test_count_wrong_type(write, value, word):
    expect_error(write(jobs=job(f'count = {value}\nsequences = [["T1"]]')), "jobs.J1.count", word)


def test_after_names_task_not_in_job(write):
    expect_error(write(tasks=tasks("T1", "T2"),
                       jobs=job('tasks = ["T1"]\nafter = { T1 = ["T2"] }')),
                 "jobs.J1.after.T1[0]", "not one of the job's tasks", "T2")


def test_after_key_not_in_job(write):
    expect_error(write(tasks=tasks("T1", "T2"),
                       jobs=job('tasks = ["T1"]\nafter = { T2 = ["T1"] }')),
                 "jobs.J1.after.T2", "not one of the job's tasks")


def test_after_not_a_table(write):
    expect_error(write(jobs=job('tasks = ["T1"]\nafter = ["T1"]')), "jobs.J1.after", "table")


def test_after_value_not_a_list(write):
    expect_error(write(tasks=tasks("T1", "T2"),
                       jobs=job('tasks = ["T1", "T2"]\nafter = { T2 = "T1" }')),
                 "jobs.J1.after.T2", "list")


def test_sequences_element_not_a_list(write):
    expect_error(write(jobs=job('sequences = ["T1"]')), "jobs.J1.sequences[0]", "list")


def test_sequences_element_empty(write):
    expect_error(write(jobs=job('sequences = [["T1"], []]')), "jobs.J1.sequences[1]", "non-empty")


def test_sequences_empty(write):
    expect_error(write(jobs=job("sequences = []")), "jobs.J1.sequences", "at least one")


def test_sequences_not_a_list(write):
    expect_error(write(jobs=job('sequences = "T1"')), "jobs.J1.sequences", "list")


def test_sequences_item_not_a_string(write):
    expect_error(write(jobs=job("sequences = [[1]]")), "jobs.J1.sequences[0][0]", "integer")


def test_job_tasks_empty(write):
    expect_error(write(jobs=job("tasks = []")), "jobs.J1.tasks", "empty")


def test_job_tasks_listed_twice(write):
    expect_error(write(jobs=job('tasks = ["T1", "T1"]')), "jobs.J1.tasks", "twice")


# -- valid sites ----------------------------------------------------------------------------


def test_minimal_site_loads(write):
    path = write()
    site = load_site(path)
    assert site.name == "t"
    assert site.prefix == "teop/t"
    assert site.path == path
    assert site.time_scale == 1.0
    assert set(site.resources) == {"psi1"}
    t1 = site.tasks["T1"]
    assert t1.resources == frozenset({"psi1"})
    assert t1.duration_s == 1.0
    assert [s.op for s in t1.program] == ["sort"]
    assert set(site.nodes) == {"R1", "X1"}
    assert site.nodes["R1"].kind is NodeKind.ROBOT
    assert site.nodes["R1"].robot is not None and site.nodes["R1"].robot.driver == "timed"
    assert site.nodes["X1"].kind is NodeKind.RELAY and site.nodes["X1"].robot is None
    assert [n.id for n in site.robot_nodes] == ["R1"]
    assert site.distributor_neighbours == ("R1",)
    assert [(j.id, j.sequences) for j in site.jobs] == [("J1", (("T1",),))]


def test_site_without_jobs_loads(write):
    assert load_site(write(jobs=None)).jobs == ()


def test_site_options_load(write):
    site_t = '[site]\nname = "lab-2"\nprefix = "lab/two"\ntime_scale = 0.5\ndescription = "x"\n'
    nodes = (node("R1", "robot", '["P1"]', extra='options = { seed = "a", data_size = 3 }')
             + node("P1", "resource", '["R1"]', extra='resource = "psi1"'))
    progs = task("T1", program='["sort", { op = "add", value = 2 }, { op = "wait", seconds = 0 },'
                               ' { op = "div", value = -1.5 }]', duration="2")
    site = load_site(write(site=site_t, nodes=nodes, tasks=progs,
                           extra="[migration]\nack_timeout_s = 3\n"))
    assert (site.name, site.prefix, site.time_scale) == ("lab-2", "lab/two", 0.5)
    assert site.nodes["R1"].robot.options == {"seed": "a", "data_size": 3}
    assert site.nodes["P1"].resource == "psi1"
    assert site.migration.ack_timeout_s == 3.0
    t1 = site.tasks["T1"]
    assert t1.duration_s == 2.0 and isinstance(t1.duration_s, float)
    assert [s.op for s in t1.program] == ["sort", "add", "wait", "div"]
    assert t1.program[1].arg("value") == 2
    assert t1.program[3].arg("value") == -1.5


def test_neighbour_links_are_two_way(write):
    # R1 lists only X1, X1 lists only X2, X2 lists only R1: a triangle given one way round.
    nodes = (node("R1", "robot", '["X1"]') + node("X1", "relay", '["X2"]')
             + node("X2", "relay", '["R1"]'))
    site = load_site(write(nodes=nodes))
    assert site.nodes["R1"].neighbours == ("X1", "X2")  # own list first, then the others
    assert site.nodes["X1"].neighbours == ("X2", "R1")
    assert site.nodes["X2"].neighbours == ("R1", "X1")
    for nid, spec in site.nodes.items():
        for other in spec.neighbours:
            assert nid in site.nodes[other].neighbours


def test_one_way_link_makes_node_reachable(write):
    # Y1 is only listed by X1 (Y1 lists X1 too, but nothing else lists Y1's side)
    nodes = (node("R1", "robot", '["X1"]') + node("X1", "relay", '["R1"]')
             + node("Y1", "relay", '["X1"]'))
    site = load_site(write(nodes=nodes))
    assert "Y1" in site.nodes["X1"].neighbours
    assert site.nodes["Y1"].neighbours == ("X1",)


def test_count_expands_job_ids(write):
    site = load_site(write(jobs=job('count = 3\nsequences = [["T1"]]', jid="X")))
    assert [j.id for j in site.jobs] == ["X-1", "X-2", "X-3"]
    assert all(j.sequences == (("T1",),) for j in site.jobs)


def test_count_one_keeps_plain_id(write):
    site = load_site(write(jobs=job('count = 1\nsequences = [["T1"]]', jid="X")))
    assert [j.id for j in site.jobs] == ["X"]


def test_tasks_and_after_become_two_chains(write):
    site = load_site(write(tasks=tasks("T1", "T2", "T3", "T4"),
                           jobs=job('tasks = ["T1", "T2", "T3", "T4"]\n'
                                    'after = { T2 = ["T1"], T4 = ["T3"] }')))
    assert site.jobs[0].sequences == (("T1", "T2"), ("T3", "T4"))


def test_tasks_and_after_follow_precedence_not_listing_order(write):
    site = load_site(write(tasks=tasks("T1", "T2", "T3"),
                           jobs=job('tasks = ["T3", "T1", "T2"]\n'
                                    'after = { T1 = ["T2"], T3 = ["T1"] }')))
    assert site.jobs[0].sequences == (("T2", "T1", "T3"),)


def test_tasks_without_after_are_independent(write):
    site = load_site(write(tasks=tasks("T1", "T2"), jobs=job('tasks = ["T1", "T2"]')))
    assert site.jobs[0].sequences == (("T1",), ("T2",))


def test_sequences_kept_as_given(write):
    site = load_site(write(tasks=tasks("T1", "T2", "T3"),
                           jobs=job('sequences = [["T3", "T1"], ["T2"]]')))
    assert site.jobs[0].sequences == (("T3", "T1"), ("T2",))
    assert site.jobs[0].tasks == ["T3", "T1", "T2"]


def test_several_jobs_keep_file_order(write):
    jobs = job('sequences = [["T1"]]', jid="B") + job('tasks = ["T1"]', jid="A")
    assert [j.id for j in load_site(write(jobs=jobs)).jobs] == ["B", "A"]


CONFIGS = sorted(p for p in (ROOT / "configs").glob("*.toml") if not p.name.startswith("jobs-"))
"""Shipped site files (jobs files for ``teop submit`` are called ``jobs-*.toml``)."""


@pytest.mark.parametrize(
    "path",
    [pytest.param(p, id=p.name) for p in CONFIGS]
    or [pytest.param(None, marks=pytest.mark.skip(reason="no configs/*.toml"), id="none")])
def test_shipped_configs_load(path):
    site = load_site(path)
    assert site.nodes and site.robot_nodes


# -- the CLI --------------------------------------------------------------------------------


def run_validate(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-m", "teop_hw", "validate", str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


CLI_BAD = {
    "empty": "",
    "not_toml": "[site\nname = 't'\n",
    "wrong_type": site_text(site="[site]\nname = 5\n"),
    "unknown_id": site_text(tasks=task("T1", resources='["psi9"]')),
    "cycle": site_text(tasks=tasks("T1", "T2"),
                       jobs=job('tasks = ["T1", "T2"]\nafter = { T1 = ["T2"], T2 = ["T1"] }')),
}


@pytest.mark.parametrize("case", sorted(CLI_BAD))
def test_cli_validate_bad_file(write, case):
    path = write(CLI_BAD[case], name=f"{case}.toml")
    proc = run_validate(path)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("teop: error: "), proc.stderr
    assert str(path) in lines[0]
    assert proc.stdout == ""
    if case == "cycle":
        assert "cyclic" in lines[0]
    if case == "unknown_id":
        assert "tasks.T1.resources[0]" in lines[0]


def test_cli_validate_missing_file(tmp_path):
    path = tmp_path / "missing.toml"
    proc = run_validate(path)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.splitlines() == [f"teop: error: {path}: no such file"]


def test_cli_validate_good_file(write):
    path = write(name="good.toml")
    proc = run_validate(path)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout.startswith(f"{path}: ok")
    assert "2 nodes, 1 robots, 1 tasks, 1 jobs" in proc.stdout


def test_count_has_an_upper_bound(write):
    expect_error(write(jobs=job('count = 1000000000\nsequences = [["T1"]]')), "jobs.J1.count",
                 "1 to 10000")


def test_infinite_duration_rejected(write):
    expect_error(write(tasks='[[tasks]]\nid = "T1"\nresources = ["psi1"]\nduration_s = inf\n'
                             'program = [{ op = "sort" }]\n'), "tasks.T1.duration_s", "finite")


def test_unknown_driver_option_rejected(write):
    nodes = node("R1", "robot", '["X1"]', extra='options = { speed = 3 }') + node("X1", "relay", '["R1"]')
    expect_error(write(nodes=nodes), "nodes.R1.options.speed", "unknown option")


def test_sim_robot_needs_a_world_and_a_free_slot(write):
    sim = node("R1", "robot", '["R2"]', extra='driver = "sim"\noptions = { slot = 1 }')
    sim2 = node("R2", "robot", '["R1"]', extra='driver = "sim"\noptions = { slot = 1 }')
    expect_error(write(nodes=sim + sim2), "nodes.R1.driver", "[world]")
    expect_error(write(nodes=sim + sim2, extra="[world]\nseed = 1\n"), "nodes.R2.options.slot",
                 "already R1")


# -- the example site (docs/site-files.md shows it, generated) and the sample jobs file ------------
# (that the docs show every range of LIMITS is tests/test_docs.py's)

EXAMPLE = ROOT / "configs" / "readme-example.toml"
SAMPLE_JOBS = ROOT / "configs" / "jobs-sample.toml"


def test_the_example_site_uses_every_section_a_site_may_have():
    site = load_site(EXAMPLE)
    assert {n.kind for n in site.nodes.values()} == set(NodeKind)
    assert [j.id for j in site.jobs] == ["order-1", "order-2", "order-3", "order-4", "audit"]
    assert any(r.handoff for r in site.resources.values())
    assert site.nodes["R1"].battery_threshold_mv == 6500 and site.nodes["R1"].rejoin_mv == 7200
    assert [s.action for s in site.script] == ["drain", "resume"]


@pytest.mark.parametrize("site", ["readme-example.toml", "paper-warehouse-timed.toml"])
def test_sample_jobs_file_loads_against_the_sites_it_names(site):
    from teop_hw.config import load_jobs

    loaded = load_site(ROOT / "configs" / site)
    jobs = load_jobs(SAMPLE_JOBS, loaded, taken=[j.id for j in loaded.jobs])
    assert [j.id for j in jobs] == ["sample-order-1", "sample-order-2", "sample-restock", "sample-audit"]
    assert jobs[2].sequences == (("T1", "T2"), ("T3", "T4"))


@pytest.mark.timeout(120)
def test_the_example_site_runs_to_the_end(tmp_path):
    events = tmp_path / "example.jsonl"
    proc = subprocess.run([PYTHON, "-m", "teop_hw", "run", str(EXAMPLE), "--headless", "--time-scale", "0.05",
                           "--timeout", "90", "--events", str(events)],
                          cwd=ROOT, capture_output=True, text=True, timeout=110)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "5/5 jobs done, 0 failed" in proc.stdout
    assert "check: ok" in proc.stdout
    # a site without a world still gets task durations and idle periods, on the wall clock
    assert "task durations (wall-clock s" in proc.stdout and "idle between two tasks" in proc.stdout


# -- driver capabilities, batteries and scripts ---------------------------------------------


def test_driver_capabilities_come_from_the_driver_classes():
    from teop_hw.config import driver_capabilities

    timed, sim = driver_capabilities("timed"), driver_capabilities("sim")
    assert timed is not None and "compute" in timed and "set_wheel_speeds" not in timed
    assert sim is not None and {"set_wheel_speeds", "set_claw", "floor_colour"} <= sim
    assert driver_capabilities("no-such-driver") is None


def test_driver_capabilities_hook_is_asked_first(write, monkeypatch):
    import drivers

    monkeypatch.setattr(drivers, "capabilities", lambda name: frozenset({"set_claw"}), raising=False)
    expect_error(write(), "tasks.T1.program[0]", "'sort' needs a robot that can compute", "R1")


def test_motion_step_on_a_robot_without_wheels_is_refused(write):
    expect_error(write(tasks=with_program('[{ op = "turn", direction = "left", angle_deg = 90 }]')),
                 "tasks.T1.program[0]", "drive its wheels", "timed driver")


def test_wait_and_release_need_no_capability(write):
    site = load_site(write(tasks=task("T1", program='[{ op = "wait", seconds = 1 }, '
                                                    '{ op = "release", resources = ["psi1"] }]')))
    assert [s.op for s in site.tasks["T1"].program] == ["wait", "release"]


def test_battery_levels_in_range_and_ordered_load(write):
    nodes = node("R1", "robot", '["X1"]', extra="battery_threshold_mv = 6500\nrejoin_mv = 6500") \
        + node("X1", "relay", '["R1"]')
    site = load_site(write(nodes=nodes))
    assert (site.nodes["R1"].battery_threshold_mv, site.nodes["R1"].rejoin_mv) == (6500, 6500)


def test_script_waiting_for_an_inserted_task_is_accepted(write):
    extra = ('[[script]]\nwhen = { kind = "task_start", job = "J1", task = "T1" }\n'
             'edit = { kind = "insert", task = "T9", after = "T1", program = ["sort"], resources = ["psi1"] }\n'
             '[[script]]\nwhen = { kind = "task_end", job = "J1", task = "T9" }\ndrain = "R1"\n')
    site = load_site(write(extra=extra))
    assert [s.action for s in site.script] == ["edit", "drain"]


def test_ids_in_messages_are_escaped_and_cut(write):
    exc = expect_error(write(tasks=task("T1", resources='["' + "\\u001b" + "x" * 200 + '"]')),
                       "tasks.T1.resources[0]", "not a valid id")
    assert "\x1b" not in str(exc) and "x" * 41 not in str(exc)
