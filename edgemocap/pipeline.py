"""Tracking on two threads: the next frame's pixels are labelled while this frame is posed.

`Tracker.process` is `track_labelled(label_pixels(frame))`. The first half (segmentation and
the forest) does not depend on the pose, so `track_frames` runs it for frame t+1 on a worker
thread while the calling thread runs the second half (limb sides, markers, KNN, prior, LM,
depth check) for frame t. Both halves are mostly numba kernels that release the GIL, so on
two cores the frame rate approaches 1 / max(half) instead of 1 / sum; each frame's latency
is unchanged (it waits for nobody: a frame is labelled as soon as it arrives). The results
are those of `process`, bit for bit: each half keeps its own stream state (the segmentation's
previous mask and floor on the worker, markers and pose history on the caller) and the forest
output is copied out of its workspace (`label_pixels(own_buffers=True)`).

Numba's parallel kernels then run from two threads at once, which its `omp` and `tbb`
threading layers allow and its `workqueue` layer does not (it aborts the process):
`pipelining_supported` says which, and `track_frames` falls back to one thread.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import closing

import numpy as np

from edgemocap._numba import pjit, prange

THREAD_SAFE_LAYERS = ("omp", "tbb")
_DONE = object()


@pjit
def _start_threads(out):
    for i in prange(out.shape[0]):
        out[i] = i


def pipelining_supported() -> bool:
    """True when numba's threading layer lets two threads run parallel kernels at once (numba
    picks the layer on the first parallel call, made here if none was yet)."""
    import numba

    try:
        layer = numba.threading_layer()
    except ValueError:  # "Threading layer is not initialized"
        _start_threads(np.zeros(2))
        layer = numba.threading_layer()
    return layer in THREAD_SAFE_LAYERS


class _Failure:
    def __init__(self, exc: BaseException):
        self.exc = exc


def map_ahead(fn: Callable, items: Iterable, name: str = "edgemocap-label") -> Iterator:
    """fn(item) for each item, in order, computed ahead on a worker thread: while the caller
    works on one result, the worker reads the next items and computes fn of them (one result
    waits in a queue of one, the next is being computed: at most two ahead).

    An exception from fn or from the items is raised to the caller at its place in the
    stream. Closing the iterator early stops the worker after its current item."""
    results: queue.Queue = queue.Queue(maxsize=1)
    stop = threading.Event()

    def put(value) -> bool:
        while not stop.is_set():
            try:
                results.put(value, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in items:
                try:
                    value = fn(item)
                except Exception as exc:  # noqa: BLE001 - handed to the caller, in order
                    value = _Failure(exc)
                if not put(value):
                    return
        except Exception as exc:  # noqa: BLE001 - the items' own failure
            put(_Failure(exc))
        put(_DONE)

    worker = threading.Thread(target=work, name=name, daemon=True)
    worker.start()
    try:
        while True:
            try:
                value = results.get(timeout=0.5)
            except queue.Empty:  # the worker may only be slow; a dead one never answers
                if worker.is_alive() or not results.empty():
                    continue
                raise RuntimeError(f"thread {name} stopped without a result") from None
            if value is _DONE:
                return
            if isinstance(value, _Failure):
                raise value.exc
            yield value
    finally:
        stop.set()
        worker.join(timeout=5.0)


def track_frames(tracker, frames: Iterable, pipelined: bool | None = None) -> Iterator:
    """`tracker.process(frame)` for each frame, in order, with the two halves on two threads
    when pipelined (None: when `pipelining_supported`). Same results either way."""
    if pipelined is None:
        pipelined = pipelining_supported()
    if not pipelined:
        for frame in frames:
            yield tracker.process(frame)
        return
    import numba

    threads = numba.get_num_threads()  # numba's thread count is per thread: the caller's

    def label(frame):
        if numba.get_num_threads() != threads:
            numba.set_num_threads(threads)
        return tracker.label_pixels(frame, own_buffers=True)

    with closing(map_ahead(label, frames)) as labelled_frames:
        for labelled in labelled_frames:
            yield tracker.track_labelled(labelled)
