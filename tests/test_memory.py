"""The CLI's switch of NumPy's huge-page marks (mcrl._core.memory)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from mcrl._core.memory import compaction_stalls, unmark_numpy_hugepages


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
