"""The CLI's switch of NumPy's huge-page marks (mcrl._core.memory)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from mcrl._core.memory import MALLOC_SWITCHES, compaction_stalls, keep_freed_memory, unmark_numpy_hugepages


@pytest.mark.parametrize(("selected", "stalls"), [
    ("always defer defer+madvise [madvise] never\n", True),
    ("always defer [defer+madvise] madvise never\n", True),
    ("always [defer] defer+madvise madvise never\n", False),
    ("[always] defer defer+madvise madvise never\n", False),
    ("always defer defer+madvise madvise [never]\n", False),
])
def test_compaction_stalls_reads_the_selected_defrag_policy(tmp_path, selected, stalls):
    defrag = tmp_path / "defrag"
    defrag.write_text(selected)
    assert compaction_stalls(defrag) is stalls


def test_no_defrag_file_means_no_stalls(tmp_path):
    assert compaction_stalls(tmp_path / "missing") is False


def test_the_switch_is_left_alone_once_numpy_is_imported_or_the_user_set_it(tmp_path, monkeypatch):
    defrag = tmp_path / "defrag"
    defrag.write_text("always defer defer+madvise [madvise] never\n")
    monkeypatch.delenv("NUMPY_MADVISE_HUGEPAGE", raising=False)
    assert "numpy" in sys.modules  # pytest's plugins import it
    assert unmark_numpy_hugepages(defrag) is False
    assert "NUMPY_MADVISE_HUGEPAGE" not in os.environ


def test_the_program_turns_the_marks_off_where_faults_compact_and_keeps_a_users_choice():
    probe = "import os, mcrl.cli, numpy._core.multiarray as m; print(os.environ.get('NUMPY_MADVISE_HUGEPAGE'), " \
            "m._get_madvise_hugepage())"
    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True).stdout
    assert out.split()[0] == ("0" if compaction_stalls() else "None")
    if compaction_stalls():
        assert out.split()[1] == "False"
    chosen = subprocess.run([sys.executable, "-c", probe], env={**env, "NUMPY_MADVISE_HUGEPAGE": "1"},
                            capture_output=True, text=True, check=True).stdout
    assert chosen.split()[0] == "1"


FAULTS_PROBE = """
import resource, sys
import numpy as np
if sys.argv[1] == "cli":
    import mcrl.cli  # noqa: F401
def faults_of_a_fresh_array():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    np.ones(100 * 2**20 // 8)  # 100 MiB, touched, freed
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
faults_of_a_fresh_array()
print(faults_of_a_fresh_array())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc only")
def test_the_program_keeps_freed_memory_so_a_second_large_array_does_not_fault_again():
    env = {k: v for k, v in os.environ.items() if k not in MALLOC_SWITCHES} | {"NUMPY_MADVISE_HUGEPAGE": "0"}

    def faults(mode: str) -> int:
        return int(subprocess.run([sys.executable, "-c", FAULTS_PROBE, mode], env=env, capture_output=True,
                                  text=True, check=True).stdout)

    pages = 100 * 2**20 // 4096
    assert faults("plain") > pages // 2  # glibc maps the array afresh: a fault per 4 KiB page
    assert faults("cli") < pages // 20  # the freed memory is reused


def test_a_users_malloc_settings_are_kept(monkeypatch):
    monkeypatch.setenv("MALLOC_MMAP_MAX_", "65536")
    assert keep_freed_memory() is False
