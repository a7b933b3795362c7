"""The headless service: source -> tracker -> sinks, from a `DaemonConfig`.

Threads: a capture thread reads the source into a small bounded queue; the calling thread
(the worker) runs `tracker.process(frame)` and writes every sink. With `pipeline` (the
default, where numba allows it) a third thread takes the queue's frames and labels their
pixels (`Tracker.label_pixels`) one frame ahead of the worker, which poses them
(`Tracker.track_labelled`; `edgemocap.pipeline`): the same results, more frames per second;
one labelled frame at most waits for the worker, so a live source still drops its stale
frames at the queue.
Policies:
- Warm-up: `tracker.warmup()` (JIT compilation) runs before the camera opens.
- Queue: for a live source (a camera, a real-time replay) a full queue drops its OLDEST frame
  (the tracker always works on the freshest one; drops are counted); for a source that is
  read on demand (replay as fast as possible) the capture thread waits instead, so nothing is
  lost. The queue never grows beyond `queue_size`.
- Faults never stop the service: a sink that raises is logged and counted (and tried again on
  the next frame); a frame of the wrong size is answered with an `ok: false` result
  (state "bad_frame"); NaN/inf/negative depth is set to 0 (no measurement) and counted; a
  tracker exception gives an `ok: false` result (state "error"); a source that raises or goes
  away is closed and reopened with exponential back-off (`max_reconnects` > 0 bounds the
  attempts in a row, then the daemon stops with an error).
- Every frame the worker takes gives exactly one result to every sink, so outputs can be
  matched by frame index. With `[tracker] lookahead_frames = 1` (the default) each result is
  written a frame late, its pose averaged with its neighbours' (`edgemocap.lookahead`); the
  one held goes out as it is when no frame came for 0.1 s, and at the end.
- A source whose `frames()` returns (the end of a recording) ends the run once the queued
  frames are done. SIGINT / SIGTERM set the stop event; sinks are closed (files finalised).
- A status line (fps, latency, drops, faults, tracking state) is logged every
  `status_interval_s`.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import signal
import threading
import time
from contextlib import closing
from dataclasses import dataclass, field

import numpy as np

from edgemocap.config import (
    DaemonConfig,
    DepthAIProfile,
    OpenNIProfile,
    SourceConfig,
    TrackerConfig,
    resolve_profile,
)
from edgemocap.errors import SourceError
from edgemocap.frames import DepthFrame, PoseResult
from edgemocap.lookahead import Lookahead

log = logging.getLogger("edgemocap.daemon")

_END = object()  # end of stream marker in the frame queue
LOG_FIRST_FAULTS = 5  # per kind: log the first few in full, then only the 10th, 100th, ...


def fault_is_logged(n: int) -> bool:
    """Is the n-th fault of a kind logged? The first `LOG_FIRST_FAULTS`, then every power of
    ten: a fault on every frame (a VMC receiver not started yet, at 130 fps) would otherwise
    fill the log for as long as it lasts; the status line carries the running counts."""
    if n <= LOG_FIRST_FAULTS:
        return True
    while n % 10 == 0:
        n //= 10
    return n == 1


class FrameQueue:
    """A bounded queue of (frame, capture time). `put(..., drop_oldest=True)` never blocks:
    it evicts the oldest entry when full and returns how many it evicted."""

    def __init__(self, maxsize: int):
        if maxsize < 1:
            raise ValueError("maxsize must be >= 1")
        self.maxsize = maxsize
        self._items: collections.deque = collections.deque()
        self._cond = threading.Condition()

    def put(self, item, drop_oldest: bool, stop: threading.Event | None = None) -> int:
        with self._cond:
            dropped = 0
            if drop_oldest:
                while len(self._items) >= self.maxsize:
                    self._items.popleft()
                    dropped += 1
            else:
                while len(self._items) >= self.maxsize:
                    if stop is not None and stop.is_set():
                        return 0
                    self._cond.wait(0.1)
            self._items.append(item)
            self._cond.notify_all()
            return dropped

    def get(self, timeout: float):
        """The oldest item, or None after `timeout` seconds."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            if not self._items:
                return None
            item = self._items.popleft()
            self._cond.notify_all()
            return item

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


@dataclass
class DaemonStats:
    frames_captured: int = 0
    frames_processed: int = 0
    frames_ok: int = 0
    frames_dropped: int = 0
    bad_frames: int = 0
    nonfinite_frames: int = 0
    source_faults: int = 0
    tracker_faults: int = 0
    sink_faults: dict = field(default_factory=dict)
    reconnects: int = 0
    last_state: str = "init"
    latency_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=256))

    @property
    def total_sink_faults(self) -> int:
        return sum(self.sink_faults.values())


def check_frame(frame: DepthFrame) -> tuple[DepthFrame | None, str | None, bool]:
    """(usable frame or None, problem, values_fixed). Wrong shape/type -> None; NaN, inf and
    negative depth -> 0 (no measurement), values_fixed True."""
    depth = frame.depth
    intr = frame.intrinsics
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        return None, f"depth is not a 2-D array ({type(depth).__name__})", False
    if depth.shape != (intr.height, intr.width):
        return None, (f"depth {depth.shape[1]}x{depth.shape[0]} does not match the camera "
                      f"{intr.width}x{intr.height}"), False
    if depth.dtype != np.float32:
        if not np.issubdtype(depth.dtype, np.number):
            return None, f"depth dtype {depth.dtype} is not numeric", False
        depth = depth.astype(np.float32)
    bad = ~np.isfinite(depth) | (depth < 0)
    if bad.any():
        depth = np.where(bad, np.float32(0.0), depth)
        frame = dataclasses.replace(frame, depth=np.ascontiguousarray(depth))
        return frame, f"{int(bad.sum())} NaN/inf/negative depth values set to 0", True
    if depth is not frame.depth:
        frame = dataclasses.replace(frame, depth=depth)
    return frame, None, False


# ---------------------------------------------------------------------------------------------
# Default factories (tests inject their own)


def load_tracker(config: TrackerConfig):
    """The real tracker. `edgemocap.tracker.Tracker` is the lead's module."""
    from edgemocap.build_estimate import BuildEstimateParams
    from edgemocap.tracker import Tracker, TrackerOptions

    build_estimate = BuildEstimateParams(enabled=config.estimate_build,
                                         new_performer_after_s=config.new_performer_after_s)
    kwargs = {"actor_path": config.actor, "log": log.info,
              "options": TrackerOptions(build_estimate=build_estimate)}
    if config.forest is not None:
        kwargs["forest_path"] = config.forest
    if config.database is not None:
        kwargs["database_path"] = config.database
    return Tracker.load(**kwargs)


def make_source_factory(config: DaemonConfig):
    from edgemocap.sources import open_source, parse_source_spec

    source_cfg: SourceConfig = config.source
    scheme, _ = parse_source_spec(source_cfg.spec)
    options = {"realtime": source_cfg.realtime, "loop": source_cfg.loop}
    if source_cfg.profile is not None:
        kind = {"depthai": DepthAIProfile, "openni": OpenNIProfile}.get(scheme)
        base = config.path.resolve().parent if config.path else None
        options["profile"] = (resolve_profile(source_cfg.profile, kind, base) if kind
                              else source_cfg.profile)

    def factory():
        return open_source(source_cfg.spec, **options)

    return factory


def build_sinks(config: DaemonConfig, skeleton, fps: float) -> list:
    """The sinks the config names, not yet opened."""
    sinks = []
    cfg = config.sinks
    if cfg.jsonl is not None:
        from edgemocap.sinks.jsonl import JsonlSink

        sinks.append(JsonlSink(cfg.jsonl.path))
    if cfg.bvh is not None or cfg.bvh_stream is not None:
        from edgemocap.bvh import BvhLayout
    if cfg.bvh is not None:
        from edgemocap.sinks.bvh_file import BvhFileSink

        sinks.append(BvhFileSink(cfg.bvh.path, BvhLayout.from_skeleton(skeleton, cfg.bvh.units),
                                 fps=fps))
    if cfg.vmc is not None:
        from edgemocap.sinks.vmc import VmcSink

        sinks.append(VmcSink(skeleton, cfg.vmc.host, cfg.vmc.port))
    if cfg.bvh_stream is not None:
        from edgemocap.sinks.bvh_stream import BvhStreamSink

        layout = BvhLayout.from_skeleton(skeleton, cfg.bvh_stream.units)
        sinks.append(BvhStreamSink(layout, cfg.bvh_stream.host, cfg.bvh_stream.port))
    return sinks


# ---------------------------------------------------------------------------------------------


class Daemon:
    """See the module docstring. Factories: `tracker_factory(TrackerConfig) -> tracker` (with
    warmup(), process(frame) -> PoseResult, skeleton); `source_factory() -> DepthSource`
    (not yet opened; called again for every reopen); `sink_factory(config, skeleton, fps) ->
    list of sinks`."""

    def __init__(self, config: DaemonConfig, tracker_factory=None, source_factory=None,
                 sink_factory=None):
        self.config = config
        self.settings = config.daemon
        self.tracker_factory = tracker_factory or load_tracker
        self.source_factory = source_factory or make_source_factory(config)
        self.sink_factory = sink_factory or build_sinks
        self.stats = DaemonStats()
        self.stop_event = threading.Event()
        self.fatal_error: Exception | None = None
        self._first_error: Exception | None = None
        self.sinks: list = []
        self._queue = FrameQueue(self.settings.queue_size)
        self._capture_thread: threading.Thread | None = None
        self._fault_counts: collections.Counter = collections.Counter()
        self._lock = threading.Lock()
        self._status_frames = 0
        self._status_time = time.monotonic()

    # ------------------------------------------------------------------ control
    def stop(self) -> None:
        self.stop_event.set()

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM -> stop (main thread only)."""
        def handler(signum, _frame):
            log.info("signal %s: stopping", signal.Signals(signum).name)
            self.stop_event.set()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def _fault(self, kind: str, message: str, *args) -> None:
        with self._lock:  # the worker and the labelling thread both report
            self._fault_counts[kind] += 1
            n = self._fault_counts[kind]
        if fault_is_logged(n):
            suffix = f" ({n} so far)" if n > 1 else ""
            log.warning(f"{kind}: {message}{suffix}", *args)

    # ------------------------------------------------------------------ capture thread
    def _open_source(self):
        source = self.source_factory()
        source.open()
        return source

    def _back_off(self, exc, failures: int, delay: float) -> float | None:
        """After a failure: give up (None) past max_reconnects or when stopped while waiting,
        else wait `delay` and return the next, longer delay."""
        settings = self.settings
        if settings.max_reconnects and failures > settings.max_reconnects:
            self._give_up(exc, failures)
            return None
        if self.stop_event.wait(delay):
            return None
        return min(delay * settings.reconnect_factor, settings.reconnect_max_s)

    def _capture(self, source, failures: int = 0) -> None:
        settings = self.settings
        delay = settings.reconnect_initial_s
        if failures:  # the first open (in run) failed: back off before the next attempt
            delay = self._back_off(self._first_error, failures, delay)
            if delay is None:
                return
        while not self.stop_event.is_set():
            if source is None:
                try:
                    source = self._open_source()
                    log.info("source %s open", source.name)
                except Exception as exc:  # noqa: BLE001 - any failure to open is retried
                    source = None
                    with self._lock:
                        self.stats.source_faults += 1
                    failures += 1
                    self._fault("source", "cannot open the source: %s", exc)
                    delay = self._back_off(exc, failures, delay)
                    if delay is None:
                        return
                    continue
            try:
                for frame in source.frames():
                    if self.stop_event.is_set():
                        break
                    failures = 0
                    delay = settings.reconnect_initial_s
                    dropped = self._queue.put((frame, time.monotonic()),
                                              drop_oldest=source.live, stop=self.stop_event)
                    with self._lock:
                        self.stats.frames_captured += 1
                        self.stats.frames_dropped += dropped
                else:
                    if not self.stop_event.is_set():
                        log.info("source %s: end of stream", source.name)
                        self._queue.put(_END, drop_oldest=False, stop=self.stop_event)
                    self._close_source(source)
                    return
            except Exception as exc:  # noqa: BLE001 - a source failing mid-stream is reopened
                with self._lock:
                    self.stats.source_faults += 1
                    self.stats.reconnects += 1
                failures += 1
                self._fault("source", "source %s failed: %s: %s; reopening in %.2f s",
                            source.name, type(exc).__name__, exc, delay)
                self._close_source(source)
                source = None
                delay = self._back_off(exc, failures, delay)
                if delay is None:
                    return
                continue
            break  # stop requested inside the for loop
        if source is not None:
            self._close_source(source)

    def _give_up(self, exc, failures) -> None:
        self.fatal_error = SourceError(f"source failed {failures} times in a row, last: {exc}")
        log.error("%s; stopping", self.fatal_error)
        self.stop_event.set()

    @staticmethod
    def _close_source(source) -> None:
        try:
            source.close()
        except Exception as exc:  # noqa: BLE001 - closing a broken device
            log.debug("source close: %s", exc)

    # ------------------------------------------------------------------ worker
    def _checked(self, frame: DepthFrame) -> DepthFrame | PoseResult:
        """The frame with bad values zeroed, or the `ok: false` answer to an unusable one."""
        checked, problem, fixed = check_frame(frame)
        if checked is None:
            with self._lock:
                self.stats.bad_frames += 1
            self._fault("bad_frame", "frame %d: %s", frame.index, problem)
            return PoseResult(frame=frame.index, t=frame.timestamp_s, ok=False,
                              state="bad_frame")
        if fixed:
            with self._lock:
                self.stats.nonfinite_frames += 1
            self._fault("bad_values", "frame %d: %s", frame.index, problem)
        return checked

    def _tracker_fault(self, frame: DepthFrame, exc: Exception) -> PoseResult:
        with self._lock:
            self.stats.tracker_faults += 1
        self._fault("tracker", "frame %d: %s: %s", frame.index, type(exc).__name__, exc)
        return PoseResult(frame=frame.index, t=frame.timestamp_s, ok=False, state="error")

    def _step(self, frame: DepthFrame, step, value):
        """step(value), or `value` itself when it is already the frame's answer (a PoseResult);
        an exception becomes the frame's `ok: false` answer (one bad frame must not stop the
        service)."""
        if isinstance(value, PoseResult):
            return value
        try:
            return step(value)
        except Exception as exc:  # noqa: BLE001
            return self._tracker_fault(frame, exc)

    def _process(self, tracker, frame: DepthFrame) -> PoseResult:
        return self._step(frame, tracker.process, self._checked(frame))

    def _label(self, tracker, frame: DepthFrame):
        """The pipeline's first half, on its thread: a LabelledFrame, or the frame's answer."""
        return self._step(frame, lambda checked: tracker.label_pixels(checked, own_buffers=True),
                          self._checked(frame))

    def _pose(self, tracker, frame: DepthFrame, labelled) -> PoseResult:
        """The pipeline's second half, on the worker."""
        return self._step(frame, tracker.track_labelled, labelled)

    def _queued(self):
        """The frame queue as a stream of (frame, capture time), None when a wait times out
        (so the worker still logs its status), until the end of the stream or a stop."""
        while not self.stop_event.is_set():
            item = self._queue.get(timeout=0.1)
            if item is _END:
                return
            yield item

    def _results(self, tracker, pipelined: bool):
        """(capture time, result) per queued frame, in order; None when a wait timed out."""
        if not pipelined:
            for item in self._queued():
                yield None if item is None else (item[1], self._process(tracker, item[0]))
            return
        from edgemocap.pipeline import map_ahead

        def label(item):
            return None if item is None else (item, self._label(tracker, item[0]))

        with closing(map_ahead(label, self._queued())) as labelled_items:
            for entry in labelled_items:
                if entry is None:
                    yield None
                    continue
                (frame, captured_at), labelled = entry
                yield captured_at, self._pose(tracker, frame, labelled)

    def _write(self, captured_at: float, result: PoseResult) -> None:
        """One result to every sink, counted; latency from its frame's capture."""
        self._write_sinks(result)
        with self._lock:
            self.stats.frames_processed += 1
            self.stats.frames_ok += bool(result.ok)
            self.stats.last_state = result.state if result.ok else (
                result.state if result.state != "ok" else "lost")
            self.stats.latency_ms.append((time.monotonic() - captured_at) * 1000.0)

    def _write_sinks(self, result: PoseResult) -> None:
        for sink in self.sinks:
            try:
                sink.write(result)
            except Exception as exc:  # noqa: BLE001 - a failing sink never stops the daemon
                with self._lock:
                    self.stats.sink_faults[sink.name] = self.stats.sink_faults.get(sink.name,
                                                                                   0) + 1
                self._fault(f"sink {sink.name}", "%s: %s", type(exc).__name__, exc)

    def _open_sinks(self, skeleton, fps: float) -> None:
        for sink in self.sink_factory(self.config, skeleton, fps):
            try:
                sink.open()
            except Exception as exc:  # noqa: BLE001 - the others still work
                with self._lock:
                    self.stats.sink_faults[sink.name] = self.stats.sink_faults.get(sink.name,
                                                                                   0) + 1
                log.error("sink %s disabled: cannot open: %s", sink.name, exc)
                continue
            self.sinks.append(sink)

    def _close_sinks(self) -> None:
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as exc:  # noqa: BLE001
                log.error("sink %s: close failed: %s", sink.name, exc)
        self.sinks = []

    def status_line(self) -> str:
        now = time.monotonic()
        with self._lock:
            s = self.stats
            elapsed = max(now - self._status_time, 1e-9)
            fps = (s.frames_processed - self._status_frames) / elapsed
            self._status_frames, self._status_time = s.frames_processed, now
            latency = float(np.mean(s.latency_ms)) if s.latency_ms else 0.0
            sink_faults = ",".join(f"{k}:{v}" for k, v in sorted(s.sink_faults.items())) or "0"
            sink_internal = sum(getattr(k, "faults", 0) for k in self.sinks)
            return (f"status: fps={fps:.1f} latency={latency:.1f}ms "
                    f"processed={s.frames_processed} ok={s.frames_ok} "
                    f"dropped={s.frames_dropped} bad={s.bad_frames} "
                    f"nonfinite={s.nonfinite_frames} faults(source={s.source_faults} "
                    f"tracker={s.tracker_faults} sinks={sink_faults} "
                    f"clients={sink_internal}) reconnects={s.reconnects} "
                    f"state={s.last_state}")

    def _pipelined(self, tracker) -> bool:
        """Whether to label frames on a thread of their own: the setting, a tracker with the
        two halves (`Tracker.label_pixels` / `track_labelled`), a thread-safe numba layer."""
        if not self.settings.pipeline or not hasattr(tracker, "label_pixels"):
            return False
        from edgemocap.pipeline import pipelining_supported

        if not pipelining_supported():
            log.info("numba's threading layer is not thread-safe: labelling frames on the "
                     "worker thread (no pipeline)")
            return False
        log.info("pipeline: frames labelled on a thread of their own, posed on the worker")
        return True

    def run(self) -> DaemonStats:
        """Run until the stream ends, `stop()` or a signal; returns the statistics.
        Raises the fatal error (SourceError) when the source could not be kept open."""
        tracker = self.tracker_factory(self.config.tracker)
        t0 = time.monotonic()
        tracker.warmup()
        log.info("tracker warm-up done in %.1f s", time.monotonic() - t0)
        source = None
        first_failures = 0
        try:
            source = self._open_source()
            log.info("source %s open", source.name)
        except Exception as exc:  # noqa: BLE001 - retried by the capture thread
            with self._lock:
                self.stats.source_faults += 1
            first_failures = 1
            self._first_error = exc
            self._fault("source", "cannot open the source: %s (will retry)", exc)
        fps = (source.fps if source is not None else None) or 30.0
        self._open_sinks(getattr(tracker, "skeleton", None), fps)
        self._capture_thread = threading.Thread(target=self._capture, args=(source, first_failures),
                                                name="capture", daemon=True)
        self._capture_thread.start()
        next_status = time.monotonic() + self.settings.status_interval_s
        results = self._results(tracker, self._pipelined(tracker))
        # each pose written a frame late, averaged with its neighbours (`edgemocap.lookahead`);
        # a tracker without `with_pose` (a test's stand-in) writes them as tracked
        lookahead = (Lookahead(tracker) if self.config.tracker.lookahead_frames
                     and hasattr(tracker, "with_pose") else None)
        try:
            for entry in results:
                now = time.monotonic()
                if now >= next_status:
                    log.info(self.status_line())
                    next_status = now + self.settings.status_interval_s
                if entry is None:  # no frame for a while: the held pose goes out as it is
                    for captured_at, result in lookahead.flush() if lookahead else ():
                        self._write(captured_at, result)
                    continue
                for captured_at, result in (lookahead.push(entry[1], entry[0]) if lookahead
                                            else [entry]):
                    self._write(captured_at, result)
        finally:
            self.stop_event.set()
            results.close()  # stops the labelling thread, if any
            for captured_at, result in lookahead.flush() if lookahead else ():
                self._write(captured_at, result)  # the last pose too: nothing is lost
            if self._capture_thread is not None:
                self._capture_thread.join(timeout=5.0)
                if self._capture_thread.is_alive():
                    log.warning("capture thread did not stop within 5 s")
            self._close_sinks()
            log.info(self.status_line())
        if self.fatal_error is not None:
            raise self.fatal_error
        return self.stats


def run_in_foreground(config: DaemonConfig, log_level: str) -> DaemonStats:
    """What `edgemocap daemon` and `edgemocap track` share: log to stderr, stop on SIGINT or
    SIGTERM, run until the stream ends; returns the statistics."""
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    daemon = Daemon(config)
    daemon.install_signal_handlers()
    return daemon.run()
