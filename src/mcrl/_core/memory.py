"""The CLI's choice of how NumPy asks the kernel for memory, made before NumPy is imported.

NumPy marks every array of 4 MiB or more with ``madvise(MADV_HUGEPAGE)``. Where the kernel's transparent huge page
policy compacts memory synchronously for such regions (``/sys/kernel/mm/transparent_hugepage/defrag`` set to
``madvise`` or ``defer+madvise``, the default of several distributions), a page fault in a fragmented memory can
stall on that compaction (numpy/numpy#31590): on the 2-core VM of docs/benchmarks.md, evaluating a 10M-step log
spent twice the system time with the marks than without them. The ``mcrl`` program turns the marks off there,
with NumPy's own switch ``NUMPY_MADVISE_HUGEPAGE=0``, unless the user has set it; the library leaves its host
process alone.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

THP_DEFRAG = Path("/sys/kernel/mm/transparent_hugepage/defrag")

STALLING_DEFRAG = re.compile(r"\[(madvise|defer\+madvise)\]")
"""The selected ``defrag`` policies under which a fault of a region marked for huge pages compacts synchronously."""


def compaction_stalls(defrag: Path = THP_DEFRAG) -> bool:
    """Whether this kernel compacts memory on a fault of a region marked for huge pages (False where unknown)."""
    try:
        return STALLING_DEFRAG.search(defrag.read_text()) is not None
    except OSError:
        return False


def unmark_numpy_hugepages(defrag: Path = THP_DEFRAG) -> bool:
    """Set ``NUMPY_MADVISE_HUGEPAGE=0`` for this process and its children where :func:`compaction_stalls`, unless
    it is set already or NumPy is imported (it reads the switch once, at import). Whether it was set."""
    if "NUMPY_MADVISE_HUGEPAGE" in os.environ or "numpy" in sys.modules or not compaction_stalls(defrag):
        return False
    os.environ["NUMPY_MADVISE_HUGEPAGE"] = "0"
    return True
