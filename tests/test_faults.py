"""Fault injection: the daemon keeps running, counts and logs each fault, and every good frame
reaches the outputs (counts asserted exactly)."""

import json
import logging
import socket
import threading

import numpy as np
import pytest

from edgemocap.config import parse_daemon_config
from edgemocap.daemon import Daemon
from edgemocap.errors import SourceError
from edgemocap.frames import CameraIntrinsics, DepthFrame, PoseResult
from edgemocap.recording import RecordingWriter, uint16_png_image
from edgemocap.sources.base import DepthSource
from edgemocap.sources.replay import ReplaySource

INTR = CameraIntrinsics(8, 6, 10.0, 10.0, 3.5, 2.5)



class FakeTracker:
    """Deterministic tracker double; raises on the frame indices in `fail_on`."""

    def __init__(self, skeleton, fail_on=()):
        self.skeleton = skeleton
        self.fail_on = set(fail_on)
        self.seen = []

    def warmup(self):
        pass

    def process(self, frame):
        assert np.all(np.isfinite(frame.depth)) and frame.depth.min() >= 0
        self.seen.append(frame.index)
        if frame.index in self.fail_on:
            raise RuntimeError("solver diverged")
        valid = frame.depth > 0
        if not valid.any():
            return PoseResult(frame=frame.index, t=frame.timestamp_s, ok=False,
                              state="no_person")
        pose = np.zeros(36)
        pose[:3] = [float(frame.depth[valid].mean()), 0.0, 2.0]
        return PoseResult(frame=frame.index, t=frame.timestamp_s, ok=True, pose=pose,
                          joints={"root": pose[:3].copy()}, angles_deg={})


class ScriptedSource(DepthSource):
    """Yields `frames`; raises `error` after `fail_after` frames (None = never)."""

    def __init__(self, frames, fail_after=None, error=None, live=False):
        super().__init__()
        self._frames = frames
        self.fail_after = fail_after
        self.error = error or OSError("USB device disconnected")
        self.live = live
        self.name = "scripted"
        self.fps = 30.0
        self.closed = False

    def open(self):
        self._intrinsics = INTR

    def frames(self):
        for k, frame in enumerate(self._frames):
            if self.fail_after is not None and k == self.fail_after:
                raise self.error
            yield frame

    def close(self):
        self.closed = True


def frame(i, value=1.5, shape=(6, 8)):
    return DepthFrame(np.full(shape, value, np.float32), INTR, i, i / 30.0)


def make_config(tmp_path, extra_sinks=None, **daemon):
    sinks = {"jsonl": {"path": str(tmp_path / "poses.jsonl")}}
    sinks.update(extra_sinks or {})
    settings = {"status_interval_s": 10.0, "reconnect_initial_s": 0.01,
                "reconnect_max_s": 0.05}
    settings.update(daemon)
    return parse_daemon_config({"source": {"spec": "replay:/unused"}, "sinks": sinks,
                                "daemon": settings})


def records(tmp_path):
    return [json.loads(line) for line in (tmp_path / "poses.jsonl").read_text().splitlines()]


def run(tmp_path, skeleton, source_factory, tracker=None, extra_sinks=None, **daemon):
    tracker = tracker or FakeTracker(skeleton)
    d = Daemon(make_config(tmp_path, extra_sinks, **daemon),
               tracker_factory=lambda _cfg: tracker, source_factory=source_factory)
    return d, d.run(), tracker


def test_corrupt_and_truncated_pngs_in_a_replay(tmp_path, skeleton, caplog):
    rec = tmp_path / "rec"
    with RecordingWriter(rec, INTR, fps=30.0) as writer:
        for _ in range(10):
            writer.write(np.full((6, 8), 1.5, np.float32))
    (rec / "depth" / "000003.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    data = (rec / "depth" / "000006.png").read_bytes()
    (rec / "depth" / "000006.png").write_bytes(data[:40])
    uint16_png_image(np.zeros((6, 4), np.uint16)).save(rec / "depth" / "000008.png")
    sources = []

    def factory():
        sources.append(ReplaySource(rec, realtime=False))
        return sources[-1]

    caplog.set_level(logging.WARNING)
    _, stats, _ = run(tmp_path, skeleton, factory)
    good = [0, 1, 2, 4, 5, 7, 9]
    assert [r["frame"] for r in records(tmp_path)] == good
    assert all(r["ok"] for r in records(tmp_path))
    assert stats.frames_processed == 7 and stats.source_faults == 0
    assert [i for i, _ in sources[0].skipped] == [3, 6, 8]
    assert "000003.png" in caplog.text and "000006.png" in caplog.text


def test_frames_of_zeros_give_not_ok_results(tmp_path, skeleton):
    frames = [frame(i, 0.0 if i in (2, 3) else 1.5) for i in range(6)]
    _, stats, _ = run(tmp_path, skeleton, lambda: ScriptedSource(frames))
    out = records(tmp_path)
    assert [r["frame"] for r in out] == list(range(6))
    assert [r["ok"] for r in out] == [True, True, False, False, True, True]
    assert out[2]["state"] == "no_person" and "joints" not in out[2]
    assert stats.frames_ok == 4 and stats.bad_frames == 0


def test_nan_and_inf_depth_from_a_source(tmp_path, skeleton, caplog):
    frames = [frame(i) for i in range(8)]
    frames[1].depth[0, 0] = np.nan
    frames[4].depth[:, :] = np.inf
    frames[5].depth[2, 3] = -np.inf
    caplog.set_level(logging.WARNING)
    _, stats, tracker = run(tmp_path, skeleton, lambda: ScriptedSource(frames))
    out = records(tmp_path)
    assert [r["frame"] for r in out] == list(range(8))
    assert stats.nonfinite_frames == 3
    assert tracker.seen == list(range(8))  # the tracker only ever saw finite depth
    assert out[4]["ok"] is False  # all inf -> all missing
    assert out[1]["ok"] and out[5]["ok"]
    assert "NaN/inf/negative" in caplog.text


def test_wrong_resolution_frame(tmp_path, skeleton, caplog):
    frames = [frame(i) for i in range(6)]
    frames[3] = frame(3, shape=(5, 8))
    caplog.set_level(logging.WARNING)
    _, stats, tracker = run(tmp_path, skeleton, lambda: ScriptedSource(frames))
    out = records(tmp_path)
    assert [r["frame"] for r in out] == list(range(6))
    assert [r["ok"] for r in out] == [True, True, True, False, True, True]
    assert out[3]["state"] == "bad_frame"
    assert stats.bad_frames == 1 and 3 not in tracker.seen
    assert "does not match the camera" in caplog.text


def test_source_raising_mid_stream_is_reopened(tmp_path, skeleton, caplog):
    made = []

    def factory():
        if not made:
            source = ScriptedSource([frame(i) for i in range(5)], fail_after=3)
        else:
            source = ScriptedSource([frame(i) for i in range(3, 8)])
        made.append(source)
        return source

    caplog.set_level(logging.WARNING)
    _, stats, _ = run(tmp_path, skeleton, factory)
    assert [r["frame"] for r in records(tmp_path)] == list(range(8))
    assert stats.source_faults == 1 and stats.reconnects == 1 and len(made) == 2
    assert made[0].closed
    assert "USB device disconnected" in caplog.text


def test_source_that_cannot_open_backs_off_then_works(tmp_path, skeleton):
    attempts = []

    class FailingOpen(ScriptedSource):
        def open(self):
            attempts.append(1)
            if len(attempts) <= 3:
                raise SourceError("no device")
            super().open()

    _, stats, _ = run(tmp_path, skeleton, lambda: FailingOpen([frame(i) for i in range(4)]))
    assert len(attempts) == 4 and stats.source_faults == 3
    assert [r["frame"] for r in records(tmp_path)] == [0, 1, 2, 3]


def test_source_that_never_opens_gives_up_after_max_reconnects(tmp_path, skeleton):
    class NeverOpens(ScriptedSource):
        def open(self):
            raise SourceError("no OAK device")

    d = Daemon(make_config(tmp_path, max_reconnects=2),
               tracker_factory=lambda _cfg: FakeTracker(skeleton),
               source_factory=lambda: NeverOpens([]))
    with pytest.raises(SourceError, match="3 times in a row.*no OAK device"):
        d.run()
    assert d.stats.source_faults == 3
    assert (tmp_path / "poses.jsonl").read_text() == ""


def test_tracker_exception_on_one_frame(tmp_path, skeleton):
    tracker = FakeTracker(skeleton, fail_on={2})
    _, stats, _ = run(tmp_path, skeleton, lambda: ScriptedSource([frame(i) for i in range(5)]),
                      tracker=tracker)
    out = records(tmp_path)
    assert [r["ok"] for r in out] == [True, True, False, True, True]
    assert out[2]["state"] == "error" and stats.tracker_faults == 1


def _closed_port(kind):
    probe = socket.socket(socket.AF_INET, kind)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    return port


def test_vmc_receiver_not_listening(tmp_path, skeleton, caplog):
    port = _closed_port(socket.SOCK_DGRAM)
    frames = [frame(i) for i in range(20)]

    class Paced(ScriptedSource):
        def frames(self):
            import time

            for f in super().frames():
                time.sleep(0.003)  # let the ICMP "port unreachable" come back
                yield f

    caplog.set_level(logging.WARNING)
    _, stats, _ = run(tmp_path, skeleton, lambda: Paced(frames),
                      extra_sinks={"vmc": {"host": "127.0.0.1", "port": port},
                                   "bvh": {"path": str(tmp_path / "poses.bvh")}})
    assert [r["frame"] for r in records(tmp_path)] == list(range(20))
    assert stats.sink_faults.get("vmc", 0) >= 1
    assert "jsonl" not in stats.sink_faults and "bvh" not in stats.sink_faults
    assert "sink vmc" in caplog.text and "ConnectionRefusedError" in caplog.text
    from edgemocap.bvh import read_bvh

    assert read_bvh(tmp_path / "poses.bvh").motion.shape[0] == 20


def test_bvh_stream_port_taken_and_client_gone(tmp_path, skeleton, caplog):
    blocker = socket.create_server(("127.0.0.1", 0))
    taken = blocker.getsockname()[1]
    try:
        caplog.set_level(logging.WARNING)
        _, stats, _ = run(tmp_path, skeleton,
                          lambda: ScriptedSource([frame(i) for i in range(10)]),
                          extra_sinks={"bvh_stream": {"host": "127.0.0.1", "port": taken}})
    finally:
        blocker.close()
    # the stream could not bind: disabled, counted once, the JSONL is complete
    assert stats.sink_faults == {"bvh_stream": 1}
    assert [r["frame"] for r in records(tmp_path)] == list(range(10))
    assert "sink bvh_stream disabled" in caplog.text


def test_a_sink_that_always_fails(tmp_path, skeleton, caplog):
    """Every frame still reaches the other sinks; the failures are counted, and logged in
    full only at first and then at the 10th, 100th, ... (the status line has the counts)."""
    from edgemocap.daemon import build_sinks, fault_is_logged

    class Broken:
        name = "broken"

        def open(self):
            pass

        def write(self, result):
            raise BrokenPipeError("receiver went away")

        def close(self):
            pass

    d = Daemon(make_config(tmp_path), tracker_factory=lambda _cfg: FakeTracker(skeleton),
               source_factory=lambda: ScriptedSource([frame(i) for i in range(12)]),
               sink_factory=lambda cfg, skel, fps: [Broken(), *build_sinks(cfg, skel, fps)])
    with caplog.at_level(logging.WARNING, logger="edgemocap.daemon"):
        stats = d.run()
    assert stats.sink_faults == {"broken": 12}
    assert [r["frame"] for r in records(tmp_path)] == list(range(12))
    logged = [r.getMessage() for r in caplog.records if "sink broken" in r.getMessage()]
    assert len(logged) == 6 and logged[-1].endswith("(10 so far)"), logged
    assert [n for n in range(1, 20001) if fault_is_logged(n)] == [1, 2, 3, 4, 5, 10, 100, 1000,
                                                                   10000]


class TwoHalfTracker(FakeTracker):
    """FakeTracker with the real tracker's two halves (`Tracker.label_pixels` and
    `track_labelled`), so the daemon pipelines it; each half can fail on given frames.
    Records the thread each half ran on."""

    def __init__(self, skeleton, label_fails=(), pose_fails=()):
        super().__init__(skeleton)
        self.label_fails, self.pose_fails = set(label_fails), set(pose_fails)
        self.threads = {"label": set(), "pose": set()}

    def label_pixels(self, frame, own_buffers=False):
        self.threads["label"].add(threading.current_thread().name)
        if frame.index in self.label_fails:
            raise RuntimeError("segmentation failed")
        return frame

    def track_labelled(self, frame):
        self.threads["pose"].add(threading.current_thread().name)
        if frame.index in self.pose_fails:
            raise RuntimeError("solver diverged")
        return self.process(frame)


def test_pipelined_daemon_keeps_every_fault_in_its_frame(tmp_path, skeleton):
    """Label fails on frame 2, pose on 5, frame 3 has the wrong size, frame 6 NaNs: each gets
    its answer in its place, on two threads; without the pipeline the same answers."""
    def frames():
        out = [frame(i) for i in range(8)]
        out[3] = frame(3, shape=(4, 8))
        out[6] = frame(6, value=np.nan)
        return out

    answers = {}
    for pipeline in (True, False):
        tracker = TwoHalfTracker(skeleton, label_fails={2}, pose_fails={5})
        _, stats, _ = run(tmp_path, skeleton, lambda: ScriptedSource(frames()), tracker=tracker,
                          pipeline=pipeline)
        out = records(tmp_path)
        answers[pipeline] = [(r["frame"], r["ok"], r["state"]) for r in out]
        assert [r["frame"] for r in out] == list(range(8))
        assert (stats.bad_frames, stats.nonfinite_frames) == (1, 1)
        if pipeline:
            assert [r["state"] for r in out if not r["ok"]] == ["error", "bad_frame", "error",
                                                                 "no_person"]
            assert stats.tracker_faults == 2
            assert tracker.threads["label"].isdisjoint(tracker.threads["pose"])
            assert tracker.seen == [0, 1, 4, 6, 7]
        else:  # process() only, which this double never fails
            assert [r["state"] for r in out if not r["ok"]] == ["bad_frame", "no_person"]
            assert stats.tracker_faults == 0
            assert tracker.threads == {"label": set(), "pose": set()}
            assert tracker.seen == [0, 1, 2, 4, 5, 6, 7]
    # every other frame answered the same
    assert [a for a in answers[True] if a[0] not in (2, 5)] == \
        [a for a in answers[False] if a[0] not in (2, 5)]
