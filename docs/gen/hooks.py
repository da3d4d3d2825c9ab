"""MkDocs hook: the ``<!-- gen:NAME ARG -->`` markers of a page become the reference text that
docs/gen/reference.py generates from the code (``mkdocs.yml``: ``hooks: [docs/gen/hooks.py]``)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

# MkDocs loads a hook by its path, not as a package member: load the generators beside it the same way
_spec = importlib.util.spec_from_file_location("teop_docs_reference", Path(__file__).with_name("reference.py"))
assert _spec is not None and _spec.loader is not None
reference = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = reference  # dataclasses look their module up there
_spec.loader.exec_module(reference)


def on_page_markdown(markdown: str, page: Any, **_: Any) -> str:
    return reference.expand(markdown, page.file.src_path)
