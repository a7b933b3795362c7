"""Numba options in one place.

Every kernel uses `jit` (serial) or `pjit` (parallel). `cache=True` so compile time is paid once
per machine; the cache directory is set before numba is imported (see `configure_cache`).
No blanket fastmath: depth frames carry invalid pixels, and `nnan`/`ninf` would let the
compiler drop our checks. `FASTMATH` is the one safe flag set for pure-arithmetic kernels.
"""

import os
from pathlib import Path

FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


def configure_cache() -> None:
    """Point numba's cache at a writable directory unless the user chose one.

    site-packages may be read-only on an edge box (or the daemon runs as a user without HOME),
    so fall back to ~/.cache/edgemocap/numba, then to a temp directory.
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    for base in (os.environ.get("XDG_CACHE_HOME"), str(Path.home() / ".cache"), "/tmp"):
        if not base:
            continue
        path = Path(base) / "edgemocap" / "numba"
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(path, os.W_OK):
            os.environ["NUMBA_CACHE_DIR"] = str(path)
            return


configure_cache()

import numba  # noqa: E402  (after the cache directory is chosen)

jit = numba.njit(cache=True, nogil=True)
pjit = numba.njit(cache=True, nogil=True, parallel=True)
jit_fast = numba.njit(cache=True, nogil=True, fastmath=FASTMATH)
pjit_fast = numba.njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
prange = numba.prange
