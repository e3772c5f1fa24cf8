"""One BLAS thread for a block of dense linear algebra (the frozen map's covariances, services/slam/graph.py).

numpy's and scipy's OpenBLAS start one thread per core for a 348 x 348 Cholesky; on a machine whose cores are
busy with other processes (the car's computer runs every service on them) those threads wait for each other:
measured on the 2-core development VM under load, cho_factor 455-624 ms and dpotri 1.0-1.4 s with the default
threads, 1.6-2.2 ms and 3.1-8.0 ms with one. The thread count is set through the libraries' own
`*_set_num_threads` entry points (found among the loaded shared objects) and restored afterwards; without
OpenBLAS (another BLAS, or a platform without /proc) this does nothing.
"""

from __future__ import annotations

import ctypes
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache

# (set, get) symbol names of the OpenBLAS builds numpy and scipy ship, and of a plain OpenBLAS
_SYMBOLS = (("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
            ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
            ("openblas_set_num_threads", "openblas_get_num_threads"))


@cache
def _controls() -> tuple[tuple[ctypes._CFuncPtr, ctypes._CFuncPtr], ...]:
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line})
    except OSError:
        return ()
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _SYMBOLS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                out.append((getattr(lib, set_name), getattr(lib, get_name)))
                break
    return tuple(out)


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block with one OpenBLAS thread in every loaded OpenBLAS (module doc)."""
    controls = _controls()
    before = [get() for _, get in controls]
    for set_, _ in controls:
        set_(1)
    try:
        yield
    finally:
        for (set_, _), n in zip(controls, before, strict=True):
            set_(n)
