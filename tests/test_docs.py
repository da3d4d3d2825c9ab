"""The docs: the MkDocs site builds with --strict, every link of the README and the pages resolves,
every path they name exists, and the generated references cover what the code has (a new site
field, range, command or reserved event kind without its words fails here)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest

import drivers
from teop_hw import checker, config, events, programs
from teop_hw.errors import ConfigError
from teop_hw.keys import parse_security
from teop_hw.model import LIMITS

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
_spec = importlib.util.spec_from_file_location("teop_docs_reference", DOCS / "gen" / "reference.py")
assert _spec is not None and _spec.loader is not None
reference = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = reference  # dataclasses look their module up there
_spec.loader.exec_module(reference)

PAGES = sorted(DOCS.glob("*.md"))
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")
PATH = re.compile(r"`((?:teop_hw|drivers|sim_backend|tui|tests|configs|firmware|docs)/[\w./@-]*\w)`")


def _slug(heading: str) -> str:
    """A heading's anchor as Python-Markdown's toc makes it (MkDocs' default)."""
    text = re.sub(r"[^\w\s-]", "", re.sub(r"`", "", heading)).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def _anchors(page: Path) -> set[str]:
    text = reference.expand(page.read_text(encoding="utf-8"), str(page))
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # a '#' line in a code block is no heading
    return {_slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", text, flags=re.M)}


def _broken_links(page: Path) -> list[str]:
    broken = []
    for target in LINK.findall(page.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+:", target):
            continue
        file, _, anchor = target.partition("#")
        path = (page.parent / file).resolve() if file else page
        if not path.exists():
            broken.append(f"{target}: no such file")
        elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
            broken.append(f"{target}: no heading #{anchor} in {path.name}")
    return broken


def test_the_readme_is_short_and_every_link_in_it_resolves():
    readme = ROOT / "README.md"
    assert len(readme.read_text(encoding="utf-8").splitlines()) < 200
    assert _broken_links(readme) == []
    assert len(LINK.findall(readme.read_text(encoding="utf-8"))) >= 10  # it leads into the pages


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_every_link_of_a_page_resolves(page):
    assert _broken_links(page) == []


def test_every_repository_path_the_docs_name_exists():
    missing = [f"{page.name}: {p}" for page in [ROOT / "README.md", *PAGES]
               for p in PATH.findall(page.read_text(encoding="utf-8"))
               if "*" not in p and "<" not in p and not (ROOT / p).exists()]
    assert missing == []


def test_the_mkdocs_site_builds_strict(tmp_path):
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("material") is None:
        pytest.skip("mkdocs and mkdocs-material are not installed (pip install -e '.[docs]'; make test does)")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    built = (tmp_path / "site" / "site-reference" / "index.html").read_text(encoding="utf-8")
    assert "ack_timeout_s" in built and "gen:site" not in built  # the marker became the reference
    cli = (tmp_path / "site" / "cli" / "index.html").read_text(encoding="utf-8")
    assert "usage: teop run" in cli


# -- the site file reference against the schema ---------------------------------------------------------------


def _tables_of_config() -> list[type]:
    return [v for v in vars(config).values()
            if isinstance(v, type) and issubclass(v, msgspec.Struct) and v.__name__.endswith("Table")]


def _security_fields() -> list[str]:
    """The fields a [security] table may have, as the loader's refusal of an unknown one lists them."""
    with pytest.raises(ConfigError) as err:
        parse_security({"no_such_field": 1}, "site.toml")
    return re.search(r"known: ([^)]*)\)", str(err.value)).group(1).split(", ")


def test_the_site_reference_names_every_field_of_the_schema():
    documented = {schema for _, schema in reference.TABLES}
    assert set(_tables_of_config()) <= documented, "a table of teop_hw.config is missing from reference.TABLES"
    text = reference.site_reference()
    sections = {m.group(1): m.group(2) for m in re.finditer(r"^## `([^`]+)`\n(.*?)(?=^## |\Z)", text, re.S | re.M)}
    for table, schema in reference.TABLES:
        if schema in _tables_of_config():
            for f in msgspec.structs.fields(schema):
                assert f"| `{f.name}` |" in sections[table], f"{table} {f.name}"
    for name in _security_fields():
        assert f"| `{name}` |" in sections["[security]"], f"[security] {name}"


def test_a_field_without_its_meaning_stops_the_docs(monkeypatch):
    docs = dict(reference.FIELD_DOCS)
    del docs["migration.lease_s"]
    monkeypatch.setattr(reference, "FIELD_DOCS", docs)
    with pytest.raises(reference.DocsError, match="migration.lease_s"):
        reference.site_reference()


def test_the_ranges_table_has_every_limit_and_where_it_applies(monkeypatch):
    text = reference.limits_table()
    for name, limit in LIMITS.items():
        assert f"| `{name}` |" in text and limit.describe() in text, name
    where = dict(reference.LIMIT_WHERE)
    del where["lease_s"]
    monkeypatch.setattr(reference, "LIMIT_WHERE", where)
    with pytest.raises(reference.DocsError, match="lease_s"):
        reference.limits_table()


def test_the_site_page_shows_the_shipped_example_and_the_ranges():
    page = reference.expand((DOCS / "site-files.md").read_text(encoding="utf-8"))
    example = (ROOT / "configs" / "readme-example.toml").read_text(encoding="utf-8")
    assert example[example.index("[site]"):].rstrip() in page
    assert "| `time_scale` |" in page


# -- commands and events ------------------------------------------------------------------------------------


def test_every_command_has_its_words_and_its_reference():
    table = (DOCS / "cli.md").read_text(encoding="utf-8")
    generated = reference.cli_reference()
    for name in reference.command_names():
        assert re.search(rf"^#+ {re.escape(name)}$", generated, re.M), name
        words = name.split()
        if len(words) == 2 or words[1] in ("bench", "robot", "keys", "ros2", "gen"):
            assert f"[`{name}" in table, f"{name} has no row in docs/cli.md"


def test_the_event_reference_has_every_reserved_and_checked_kind():
    text = reference.events_table()
    read_by_the_checker = ("task_start", "task_end", "agent_hop", "robot_lost", "robot_resumed", "link_lost",
                           "link_restored", "job_submitted", "job_replanned", "agent_returned", "resources_held")
    for kind in {*events.WRITERS, *read_by_the_checker}:
        assert f"| `{kind}` |" in text, kind
    assert "| `collision` |" in text and "the world" in text.split("| `collision` |")[1].split("\n")[0]
    inv = reference.invariants_table()
    for n, name in checker.NAMES.items():
        assert n == 0 or f"| {n} | {name} |" in inv


def test_every_marker_names_a_generator():
    for page in PAGES:
        for name in re.findall(r"^<!-- gen:(\w+)", page.read_text(encoding="utf-8"), re.M):
            assert name in reference.GENERATORS, f"{page.name}: {name}"
    with pytest.raises(reference.DocsError, match="unknown generator"):
        reference.expand("<!-- gen:nothing -->", "x.md")


def test_the_driver_options_reference_has_every_driver_and_option():
    text = reference.driver_options()
    sections = dict(re.findall(r'^### `driver = "(\w+)"`[^\n]*\n(.*?)(?=^### |\Z)', text, re.S | re.M))
    assert set(sections) == set(drivers.REGISTRY)
    for name, entry in drivers.REGISTRY.items():
        for f in msgspec.structs.fields(entry.options):
            assert f"| `{f.name}` |" in sections[name], f"{name}.{f.name}"
    nxt = sections["nxt"]
    assert "| `regulation` | one of `'off'`, `'speed'` | `off` | Wheel motor regulation" in nxt


def test_every_op_of_the_step_language_is_in_the_site_page():
    page = (DOCS / "site-files.md").read_text(encoding="utf-8")
    hand = page[page.index("## Task programs"):page.index("<!-- gen:steps -->")]
    generated = reference.step_arguments()
    for op, args in programs.OPS.items():
        assert f"`{op}`" in hand, f"{op} has no words in docs/site-files.md's step table"
        for arg in args:
            assert f"| `{op}` | `{arg}` |" in generated, f"{op}.{arg}"
