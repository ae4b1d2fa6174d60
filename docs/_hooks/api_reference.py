"""mkdocs hook: writes the Python API page from ``mcrl._PUBLIC``, so it lists every public name.

``docs/api.md`` holds the marker ``<!-- public-api -->``; this hook replaces it with one section per comment group
of ``_PUBLIC`` in ``src/mcrl/__init__.py`` and one mkdocstrings block (``::: module.name``) per name. The facade
maps a name to its subpackage; the blocks name the module that defines it (``mcrl._EXPORTS``), since mkdocstrings
reads the sources statically and cannot follow the packages' lazy ``__getattr__``.
"""

from __future__ import annotations

import re
from pathlib import Path

import mcrl

MARKER = "<!-- public-api -->"
INIT = Path(__file__).resolve().parents[2] / "src" / "mcrl" / "__init__.py"


def export_groups(source: str) -> list[tuple[str, list[tuple[str, str]]]]:
    """``[(group title, [(name, module), ...]), ...]`` in the order of the ``_PUBLIC`` literal."""
    body = source.split("_PUBLIC = {", 1)[1].split("\n}", 1)[0]
    groups: list[tuple[str, list[tuple[str, str]]]] = []
    for line in body.splitlines():
        line = line.strip()
        if line.startswith("#"):
            groups.append((line.lstrip("# ").capitalize(), []))
        elif match := re.match(r'"(\w+)":\s*"([\w.]+)"', line):
            if not groups:
                groups.append(("Public API", []))
            groups[-1][1].append((match.group(1), match.group(2)))
    return [group for group in groups if group[1]]


def api_markdown(source: str) -> str:
    parts = []
    for title, names in export_groups(source):
        parts.append(f"## {title}\n")
        for name, _ in names:
            parts.append(f"::: {mcrl._EXPORTS[name]}.{name}\n    options:\n      show_root_full_path: false\n")
    return "\n".join(parts)


def on_page_markdown(markdown: str, page, config, files) -> str:
    if MARKER not in markdown:
        return markdown
    return markdown.replace(MARKER, api_markdown(INIT.read_text()))
