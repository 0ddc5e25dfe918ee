"""The process's memory: large arrays go back to the system when they are freed.

glibc serves an allocation of 128 KiB or more with its own ``mmap`` (returned to the system on
``free``), but raises that threshold, up to 32 MiB, each time such a block is freed. After the
first stages have freed their arrays, the next stages' NumPy arrays of a few to tens of MB
come from the heap instead and stay in the process when freed, so the peak of a later stage
stacks on what earlier stages left behind. Fixing the threshold keeps every large array in its
own mapping (``mallopt(M_MMAP_THRESHOLD)``, the same as ``MALLOC_MMAP_THRESHOLD_`` in the
environment). Measured with ``mapreview process`` on the 300 s simulated flight: peak RSS
965 → 912 MB, on the sample forest log 710 → 674 MB, CPU time unchanged.

Smaller blocks (Python objects, Open3D's and SciPy's C++ nodes) stay in malloc's heaps when
freed, the thread arenas included; :func:`trim` hands their free pages back between stages, so
that the next stage's peak does not stack on them (glibc's ``malloc_trim``).
"""

from __future__ import annotations

import ctypes
import sys
from collections.abc import Callable

# glibc's mallopt parameter number of M_MMAP_THRESHOLD (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 1 << 20

_applied: bool | None = None
_trim: Callable[[int], int] | None | bool = None


def _glibc(name: str, argtypes: list[type]) -> Callable[..., int] | None:
    """glibc's function ``name`` (returning an int), or None where there is none (not Linux,
    or another C library: musl has neither ``mallopt`` nor ``malloc_trim``)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = getattr(ctypes.CDLL(None), name)
    except (OSError, AttributeError):
        return None
    fn.argtypes = argtypes
    fn.restype = ctypes.c_int
    return fn


def return_large_frees() -> bool:
    """Serve every allocation of ``MMAP_THRESHOLD_BYTES`` or more by its own mapping, for the
    rest of the process (once; glibc only — elsewhere nothing changes). Returns whether the
    setting is in effect."""
    global _applied
    if _applied is None:
        mallopt = _glibc("mallopt", [ctypes.c_int, ctypes.c_int])
        _applied = mallopt is not None and bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    return _applied


def trim() -> None:
    """Return the free pages of every malloc arena to the system (glibc only; elsewhere
    nothing happens). A few milliseconds."""
    global _trim
    if _trim is None:
        _trim = _glibc("malloc_trim", [ctypes.c_size_t]) or False
    if callable(_trim):
        _trim(0)
