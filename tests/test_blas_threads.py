"""The program gives NumPy's BLAS one thread (mcrl._core.threads.single_threaded_blas); the library does not."""

from __future__ import annotations

import os
import subprocess
import sys

from mcrl._core.threads import BLAS_THREADS_VARIABLES, single_threaded_blas

PROBE = "import os, {module}, numpy; print(os.environ.get('OPENBLAS_NUM_THREADS'), os.environ.get('MKL_NUM_THREADS'))"


def probe(module: str, **extra: str) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k not in BLAS_THREADS_VARIABLES} | extra
    return subprocess.run([sys.executable, "-c", PROBE.format(module=module)], env=env, capture_output=True,
                          text=True, check=True).stdout.split()


def test_the_program_sets_one_blas_thread_before_numpy_loads_and_the_library_does_not():
    assert probe("mcrl.cli") == ["1", "1"]
    assert probe("mcrl") == ["None", "None"]


def test_a_users_thread_choice_is_kept():
    assert probe("mcrl.cli", OMP_NUM_THREADS="2") == ["None", "None"]
    assert probe("mcrl.cli", OPENBLAS_NUM_THREADS="2") == ["2", "None"]


def test_nothing_changes_once_numpy_is_imported():
    assert "numpy" in sys.modules  # pytest's plugins import it
    assert single_threaded_blas() is False
