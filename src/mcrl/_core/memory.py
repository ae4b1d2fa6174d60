"""The CLI's choices of how its process gets memory: NumPy's huge-page marks (decided before NumPy is imported)
and glibc's reuse of freed blocks.

NumPy marks every array of 4 MiB or more with ``madvise(MADV_HUGEPAGE)``. Where the kernel's transparent huge page
policy compacts memory synchronously for such regions (``/sys/kernel/mm/transparent_hugepage/defrag`` set to
``madvise`` or ``defer+madvise``, the default of several distributions), a page fault in a fragmented memory can
stall on that compaction (numpy/numpy#31590): on the 2-core VM of docs/benchmarks.md, evaluating a 10M-step log
spent twice the system time with the marks than without them. The ``mcrl`` program turns the marks off there,
with NumPy's own switch ``NUMPY_MADVISE_HUGEPAGE=0``, unless the user has set it; the library leaves its host
process alone.

The program also keeps the memory it frees for its next arrays (:func:`keep_freed_memory`): glibc's ``malloc``
maps every block over 32 MiB afresh and unmaps it when freed, so each temporary array of a large log paid a page
fault per 4 KiB it touched (on the 10M-step evaluation of docs/benchmarks.md, 636k faults and 2 s of system time;
with the freed memory kept, 395k and 1.2 s). A CLI process is short-lived and its peak memory is what it holds
either way.
"""

from __future__ import annotations

import ctypes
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


M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
"""glibc's ``mallopt`` parameters (malloc.h)."""
MALLOC_SWITCHES = ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_")
"""The environment variables by which a user sets glibc's choices instead (then they are kept)."""


def keep_freed_memory() -> bool:
    """Make glibc's ``malloc`` serve every block from its heap (no ``mmap``) and never give freed memory back to
    the system during the process, unless the user set any of :data:`MALLOC_SWITCHES`; nothing where the C
    library is not glibc. Whether it was set."""
    if any(name in os.environ for name in MALLOC_SWITCHES) or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
        libc.mallopt, libc.gnu_get_libc_version  # noqa: B018 (glibc only)
    except (OSError, AttributeError):
        return False
    mallopt = libc.mallopt
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, 2**31 - 1))
