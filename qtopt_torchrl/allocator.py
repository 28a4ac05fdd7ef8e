"""Keep freed tensor memory in the process instead of handing it back to the kernel (glibc only).

Every CEM iteration allocates and frees a few ``[B * S, H]`` activations (8 MB each at paper settings).
glibc serves blocks that large with ``mmap`` and unmaps them when freed (or, once its adaptive
threshold has grown past them, trims them off the top of its heap), so the next iteration's tensors land
on fresh pages that the kernel must fault in and zero: about 3,700 page faults per Bellman target batch,
which then took 13.4 against 7.1 ms at paper settings (``benchmarks/profile_update.py`` with and without
``--system-malloc``, on the 2-core machine of ``docs/performance.md``). Raising glibc's mmap and trim thresholds keeps those blocks on the heap
for reuse; tensors above the mmap threshold (replay storage, datasets) are still mapped and unmapped.

Threads other than the main one allocate from arenas of their own, whose heaps glibc unmaps once they
are empty whatever the thresholds: the compiled target CEM (``precision.compile``) took about 210 page
faults per target that way. One arena for the process (``M_ARENA_MAX``) keeps those blocks too; it binds
threads that have not allocated yet, so the trainer calls this first.

This is what jemalloc or tcmalloc under ``LD_PRELOAD`` do for PyTorch CPU workloads, without a
preload or a system package. It is process-wide and changes no result, only where memory comes from.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
MMAP_THRESHOLD = 32 << 20  # above the scorer's 8-16 MB blocks, below replay storage and datasets
TRIM_THRESHOLD = 256 << 20  # free memory at the heap's top kept for reuse before trimming


@functools.cache
def keep_freed_memory() -> bool:
    """Raise glibc's mmap / trim thresholds once per process; ``False`` where there is no glibc."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl, macOS, Windows: their allocators differ; leave them alone
        return False
    return (
        bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))
        and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
        and bool(mallopt(_M_ARENA_MAX, 1))
    )
