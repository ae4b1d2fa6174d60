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
