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


def configure_openmp() -> None:
    """OMP_WAIT_POLICY=PASSIVE unless the user chose a policy (or GOMP_SPINCOUNT).

    libgomp reads it when numba's OpenMP layer loads it (first parallel call), so it must be set
    before. Measured on the shared 2-core box (load 3-4, forest kernel at 2 threads in a frame
    loop with 3 ms of serial work between calls, 3 interleaved rounds): PASSIVE 5.5-13 ms vs
    default 12-13 ms; ACTIVE kept workers spinning and made the *serial* kernels 1.6-2.3x
    slower. Idle workers that spin compete with the camera thread and the sinks; a sleeping
    worker costs a futex wake per parallel region (one per frame).
    """
    if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"


configure_cache()
configure_openmp()

import numba  # noqa: E402  (after the cache directory is chosen)

jit = numba.njit(cache=True, nogil=True)
pjit = numba.njit(cache=True, nogil=True, parallel=True)
jit_fast = numba.njit(cache=True, nogil=True, fastmath=FASTMATH)
pjit_fast = numba.njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
prange = numba.prange
