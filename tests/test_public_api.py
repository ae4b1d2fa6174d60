import importlib

import mcrl


def test_every_export_resolves():
    for name in mcrl.__all__:
        assert getattr(mcrl, name) is not None, name


def test_import_is_light():
    # The CLI's start-up time depends on `import mcrl` not pulling in the heavy libraries.
    import subprocess
    import sys

    heavy = ("numba", "scipy", "matplotlib", "pyarrow", "gymnasium")
    code = f"import sys, mcrl; print(' '.join(m for m in {heavy!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""
    assert importlib.import_module("mcrl").__version__


def test_the_docs_python_examples_import_public_names_only():
    """A user copies the examples: they must name ``mcrl`` or a subpackage's ``__all__``, not a private module."""
    import re
    from pathlib import Path

    docs = Path(__file__).resolve().parents[1] / "docs"
    private = re.compile(r"^\s*(from|import)\s+mcrl(\.\w+)*\._\w+", re.MULTILINE)
    found = []
    for page in [*sorted(docs.glob("*.md")), docs.parent / "README.md"]:
        for block in re.findall(r"```python\n(.*?)```", page.read_text(encoding="utf-8"), re.DOTALL):
            found += [f"{page.name}: {match.group(0).strip()}" for match in private.finditer(block)]
    assert not found
    for line in re.findall(r"^\s*from\s+(mcrl(?:\.\w+)?)\s+import\s+(.+)$",
                           "\n".join(p.read_text(encoding="utf-8") for p in docs.glob("*.md")), re.MULTILINE):
        module = importlib.import_module(line[0])
        names = [name.strip(" ()") for name in line[1].split("#")[0].split(",") if name.strip(" ()")]
        assert all(name.split(" as ")[0] in module.__all__ for name in names), line
