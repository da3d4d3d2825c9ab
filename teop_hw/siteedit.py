"""Set a robot node's driver options in a site file, keeping every comment and the layout.

The lab's site files are commented by hand (``configs/lab-nxt.toml``), so a tool that writes
into them (``teop robot calibrate``) edits the text, not a re-dump of the parsed data: the
node's one-line ``options = { ... }`` inline table, its ``[nodes.options]`` table, or a new
``options`` line after its ``id``. The result is parsed again and must equal the old site with
just those options changed, or nothing is written.
"""

from __future__ import annotations

import copy
import os
import re
import tomllib
from pathlib import Path
from typing import Any, Mapping

from .errors import ConfigError

_HEADER = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_.\-\" ]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.1f}" if abs(v - round(v, 1)) < 1e-9 else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"cannot write {type(v).__name__} into a site file")


def _inline_end(line: str, start: int) -> int:
    """Index of the ``}`` closing the inline table opened at ``start`` (strings skipped)."""
    depth, quote, i = 0, "", start
    while i < len(line):
        c = line[i]
        if quote:
            if c == "\\" and quote == '"':
                i += 1
            elif c == quote:
                quote = ""
        elif c in "\"'":
            quote = c
        elif c in "{[":
            depth += 1
        elif c in "}]":
            depth -= 1
            if depth == 0:
                return i
        i += 1
    return -1


def _set_inline(line: str, values: Mapping[str, Any]) -> str:
    open_at = line.index("{", line.index("=") + 1)
    close_at = _inline_end(line, open_at)
    if close_at < 0:
        raise ValueError("the options table does not end on its line")
    body = line[open_at + 1:close_at]
    for key, v in values.items():
        pat = re.compile(rf"(^|,)(\s*){re.escape(key)}(\s*=\s*)([^,]*?)(\s*)(?=,|$)")
        if m := pat.search(body):
            body = body[:m.start()] + f"{m[1]}{m[2]}{key}{m[3]}{_value(v)}{m[5]}" + body[m.end():]
        else:
            stripped = body.rstrip()
            sep = ", " if stripped.strip() else " "
            body = f"{stripped}{sep}{key} = {_value(v)} "
    return line[:open_at + 1] + body + line[close_at:]


def _edit(text: str, node: str, values: Mapping[str, Any]) -> str:
    lines = text.splitlines(keepends=True)
    blocks: list[tuple[int, int]] = []  # [[nodes]] blocks: (first line, end line)
    heads = [(i, m[1].replace(" ", "")) for i, ln in enumerate(lines) if (m := _HEADER.match(ln))]
    for k, (i, name) in enumerate(heads):
        if name == "nodes" and lines[i].lstrip().startswith("[["):
            end = next((j for j, n in heads[k + 1:] if not n.startswith("nodes.")), len(lines))
            blocks.append((i, end))
    id_line = re.compile(rf"^\s*id\s*=\s*[\"']{re.escape(node)}[\"']\s*(#.*)?$")
    for first, end in blocks:
        ids = [i for i in range(first + 1, end) if id_line.match(lines[i])]
        if not ids:
            continue
        sub = next((i for i, n in heads if first < i < end and n == "nodes.options"), None)
        if sub is not None:  # a [nodes.options] table: set or append its key = value lines
            stop = next((i for i, _ in heads if i > sub), end)
            for key, v in values.items():
                pat = re.compile(rf"^(\s*){re.escape(key)}\s*=.*?(\s*#.*)?$")
                hit = next((i for i in range(sub + 1, stop) if pat.match(lines[i].rstrip("\n"))), None)
                if hit is not None:
                    m = pat.match(lines[hit].rstrip("\n"))
                    assert m is not None
                    lines[hit] = f"{m[1]}{key} = {_value(v)}{m[2] or ''}\n"
                else:
                    last = max(i for i in range(sub, stop) if lines[i].strip()) + 1
                    lines.insert(last, f"{key} = {_value(v)}\n")
                    stop += 1
            return "".join(lines)
        opts = next((i for i in range(first + 1, end) if re.match(r"^\s*options\s*=\s*\{", lines[i])), None)
        if opts is not None:
            lines[opts] = _set_inline(lines[opts], values)
        else:
            pairs = ", ".join(f"{k} = {_value(v)}" for k, v in values.items())
            lines.insert(ids[0] + 1, f"options = {{ {pairs} }}\n")
        return "".join(lines)
    raise KeyError(node)


def set_robot_options(path: str | Path, node: str, values: Mapping[str, Any]) -> str:
    """Write ``values`` into robot node ``node``'s options in the site file at ``path``;
    returns the new text. Raises ConfigError (nothing written) if that cannot be done."""
    path = Path(path)
    for key in values:
        if not _KEY.match(key):
            raise ConfigError(str(path), f"nodes.{node}.options", f"{key!r} is not a bare key")
    try:
        text = path.read_text()
        before = tomllib.loads(text)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(str(path), "", f"cannot read the site file: {exc}") from None
    try:
        new = _edit(text, node, values)
    except KeyError:
        raise ConfigError(str(path), "nodes", f"no [[nodes]] table with id = {node!r}") from None
    except ValueError as exc:
        raise ConfigError(str(path), f"nodes.{node}.options", str(exc)) from None
    expected = copy.deepcopy(before)
    for n in expected.get("nodes", []):
        if n.get("id") == node:
            n.setdefault("options", {}).update(values)
    try:
        after = tomllib.loads(new)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"nodes.{node}.options", f"the edit would break the file ({exc})") from None
    if after != expected:
        raise ConfigError(str(path), f"nodes.{node}.options",
                          "the file's layout is one this tool does not edit; set the options by hand")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(new)
    os.replace(tmp, path)
    return new
