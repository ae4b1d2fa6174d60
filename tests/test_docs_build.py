"""The documentation site builds with ``mkdocs build --strict`` (any warning fails: broken links, missing pages,
docstrings mkdocstrings cannot read), and its API page documents every name of ``mcrl.__all__``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import mcrl

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "WARNING" not in proc.stderr, proc.stderr[-4000:]
    return out


def test_every_page_in_the_nav_is_built(site):
    for page in ("tutorial", "reproductions", "troubleshooting", "api", "algorithms", "ope-diagnostics"):
        assert (site / page / "index.html").is_file(), page
    assert (site / "index.html").is_file()


def test_api_page_documents_every_public_name(site):
    html = (site / "api" / "index.html").read_text()
    missing = [name for name in mcrl.__all__ if f'id="{mcrl._EXPORTS[name]}.{name}"' not in html]
    assert not missing, f"not on the API page: {missing}"
    assert "Monte Carlo ES (Sutton &amp; Barto 5.3)" in html  # a docstring's text, rendered


def test_tutorial_figures_exist_and_are_small():
    text = (ROOT / "docs" / "tutorial.md").read_text() + (ROOT / "docs" / "reproductions.md").read_text()
    figures = sorted({line.split("](", 1)[1].split(")", 1)[0] for line in text.splitlines() if "![" in line})
    assert figures, "the tutorial and reproductions pages show figures"
    for figure in figures:
        path = ROOT / "docs" / figure
        assert path.is_file(), figure
        assert path.stat().st_size < 400_000, f"{figure} is {path.stat().st_size:,} bytes"
