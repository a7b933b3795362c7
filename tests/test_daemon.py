"""Daemon mechanics with a deterministic tracker double: warm-up order, the bounded
latest-frame queue, end of stream, status lines, signals, config-built sources and sinks."""

import dataclasses
import json
import logging
import os
import signal
import threading
import time

import numpy as np
import pytest

from edgemocap.bvh import read_bvh
from edgemocap.config import parse_daemon_config
from edgemocap.daemon import Daemon, FrameQueue, check_frame
from edgemocap.frames import CameraIntrinsics, DepthFrame, PoseResult
from edgemocap.recording import RecordingWriter
from edgemocap.sources.base import DepthSource

INTR = CameraIntrinsics(8, 6, 10.0, 10.0, 3.5, 2.5)



class FakeTracker:
    """Deterministic stand-in for edgemocap.tracker.Tracker: the pose's root is
    (mean valid depth, 0, index / 100); an empty frame is ok=False."""

    def __init__(self, skeleton, events=None, delay_s=0.0):
        self.skeleton = skeleton
        self.events = events if events is not None else []
        self.delay_s = delay_s
        self.processed = []

    def warmup(self):
        self.events.append("warmup")

    def process(self, frame):
        assert np.all(np.isfinite(frame.depth))
        self.processed.append(frame.index)
        if self.delay_s:
            time.sleep(self.delay_s)
        valid = frame.depth > 0
        if not valid.any():
            return PoseResult(frame=frame.index, t=frame.timestamp_s, ok=False,
                              state="no_person")
        pose = np.zeros(36)
        pose[:3] = [float(frame.depth[valid].mean()), 0.0, frame.index / 100.0]
        return PoseResult(frame=frame.index, t=frame.timestamp_s, ok=True, pose=pose,
                          joints={"root": pose[:3].copy()}, angles_deg={"lradius": [0.0]})


class ListSource(DepthSource):
    def __init__(self, frames, live=False, events=None, delay_s=0.0):
        super().__init__()
        self._frames = frames
        self.live = live
        self.events = events if events is not None else []
        self.delay_s = delay_s
        self.name = "list"
        self.fps = 30.0

    def open(self):
        self.events.append("open")
        self._intrinsics = INTR

    def frames(self):
        for frame in self._frames:
            if self.stop_requested:
                return
            if self.delay_s:
                time.sleep(self.delay_s)
            yield frame

    def close(self):
        self.events.append("close")


def depth_frames(n, value=1.5):
    return [DepthFrame(np.full((6, 8), value + 0.01 * i, np.float32), INTR, i, i / 30.0)
            for i in range(n)]


def config(tmp_path, spec="replay:/unused", sinks=None, **daemon):
    daemon.setdefault("status_interval_s", 0.05)
    daemon.setdefault("reconnect_initial_s", 0.01)
    daemon.setdefault("reconnect_max_s", 0.05)
    return parse_daemon_config({"source": {"spec": spec}, "sinks": sinks or {
        "jsonl": {"path": str(tmp_path / "poses.jsonl")}}, "daemon": daemon})


def jsonl(tmp_path):
    return [json.loads(line) for line in (tmp_path / "poses.jsonl").read_text().splitlines()]


def test_frame_queue_drops_oldest_and_never_grows():
    queue = FrameQueue(2)
    dropped = sum(queue.put(i, drop_oldest=True) for i in range(5))
    assert dropped == 3 and len(queue) == 2
    assert queue.get(0.01) == 3 and queue.get(0.01) == 4 and queue.get(0.01) is None


def test_frame_queue_blocks_when_not_dropping():
    queue = FrameQueue(1)
    queue.put("a", drop_oldest=False)
    done = threading.Event()

    def producer():
        queue.put("b", drop_oldest=False)
        done.set()

    threading.Thread(target=producer, daemon=True).start()
    assert not done.wait(0.15)  # waits for room
    assert queue.get(0.1) == "a"
    assert done.wait(1.0) and queue.get(0.1) == "b"


def test_check_frame():
    frame = depth_frames(1)[0]
    same, problem, fixed = check_frame(frame)
    assert same is frame and problem is None and not fixed
    bad = DepthFrame(np.zeros((5, 8), np.float32), INTR, 0, 0.0)
    assert check_frame(bad)[0] is None and "8x5" in check_frame(bad)[1]
    row = np.array([np.nan, np.inf, -1.0, 2.0]).repeat(2)  # 6 bad values a row, 6 rows
    nan = DepthFrame(np.tile(row, (6, 1)), INTR, 0, 0.0)
    fixed_frame, problem, fixed = check_frame(nan)
    assert fixed and fixed_frame.depth.dtype == np.float32
    assert fixed_frame.depth[0].tolist() == [0, 0, 0, 0, 0, 0, 2, 2]
    assert "36 NaN/inf/negative" in problem


def test_daemon_processes_every_frame_of_an_on_demand_source(tmp_path, skeleton):
    events = []
    frames = depth_frames(25)
    cfg = config(tmp_path, sinks={"jsonl": {"path": str(tmp_path / "poses.jsonl")},
                                  "bvh": {"path": str(tmp_path / "poses.bvh")}})
    tracker = FakeTracker(skeleton, events)
    daemon = Daemon(cfg, tracker_factory=lambda _cfg: tracker,
                    source_factory=lambda: ListSource(frames, live=False, events=events))
    stats = daemon.run()
    assert events[:2] == ["warmup", "open"]  # JIT warm-up before the camera opens
    assert events[-1] == "close"
    assert stats.frames_captured == stats.frames_processed == stats.frames_ok == 25
    assert stats.frames_dropped == 0 and stats.source_faults == 0
    records = jsonl(tmp_path)
    assert [r["frame"] for r in records] == list(range(25))
    assert records[7]["joints"]["root"] == pytest.approx([1.57, 0.0, 0.07])
    bvh = read_bvh(tmp_path / "poses.bvh")
    assert bvh.motion.shape[0] == 25
    assert bvh.motion[7, :3] == pytest.approx([157.0, 0.0, 7.0], abs=1e-3)


class TwoHalfTracker(FakeTracker):
    """FakeTracker with the real tracker's two halves, so the daemon pipelines it: the delay
    falls in the second half (the pose), labelling is instant."""

    def label_pixels(self, frame, own_buffers=False):
        return frame

    def track_labelled(self, frame):
        return self.process(frame)


@pytest.mark.parametrize("tracker_kind", [FakeTracker, TwoHalfTracker],
                         ids=["one thread", "pipelined"])
def test_live_source_drops_stale_frames_but_queue_stays_bounded(tmp_path, skeleton,
                                                                tracker_kind):
    frames = depth_frames(60)
    cfg = config(tmp_path, queue_size=2)
    tracker = tracker_kind(skeleton, delay_s=0.01)
    daemon = Daemon(cfg, tracker_factory=lambda _cfg: tracker,
                    source_factory=lambda: ListSource(frames, live=True, delay_s=0.001))
    seen = []
    real_put = daemon._queue.put

    def spy(item, drop_oldest, stop=None):
        dropped = real_put(item, drop_oldest, stop)
        seen.append(len(daemon._queue))
        return dropped

    daemon._queue.put = spy
    stats = daemon.run()
    assert stats.frames_captured == 60
    assert stats.frames_dropped > 0
    assert stats.frames_processed + stats.frames_dropped == 60
    assert max(seen) <= 2
    records = jsonl(tmp_path)
    assert len(records) == stats.frames_processed
    indices = [r["frame"] for r in records]
    assert indices == sorted(indices) and indices[-1] == 59  # the freshest frame is kept


def test_status_line_is_logged(tmp_path, skeleton, caplog):
    caplog.set_level(logging.INFO, logger="edgemocap.daemon")
    cfg = config(tmp_path, status_interval_s=0.05)
    daemon = Daemon(cfg, tracker_factory=lambda _cfg: FakeTracker(skeleton),
                    source_factory=lambda: ListSource(depth_frames(20), delay_s=0.01))
    daemon.run()
    status = [r.getMessage() for r in caplog.records if r.getMessage().startswith("status:")]
    assert len(status) >= 2
    assert "processed=20" in status[-1] and "dropped=0" in status[-1]
    for key in ("fps=", "latency=", "faults(source=0", "state=ok"):
        assert key in status[-1]


@pytest.mark.parametrize("tracker_kind", ["plain", "with_pose"])
def test_sigterm_stops_the_daemon_and_finalises_files(tmp_path, skeleton, tracker_kind):
    """Also with the look-ahead running (a tracker with `with_pose`): the pose it holds when
    the stop comes is written too, so the BVH has a row for every frame processed."""
    cfg = config(tmp_path, sinks={"bvh": {"path": str(tmp_path / "poses.bvh")}})
    endless = (f for i in range(10**9) for f in depth_frames(1))
    kind = FakeTracker if tracker_kind == "plain" else SmoothableTracker
    daemon = Daemon(cfg, tracker_factory=lambda _cfg: kind(skeleton),
                    source_factory=lambda: ListSource(endless, live=True, delay_s=0.005))
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def terminate_once_running():
        # after some frames, not after a fixed time: the first frame may load compiled code
        # (the BVH sink's kinematics) for longer than a timer would wait
        deadline = time.monotonic() + 20.0
        while daemon.stats.frames_processed < 6 and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGTERM)

    try:
        daemon.install_signal_handlers()
        threading.Thread(target=terminate_once_running, daemon=True).start()
        t0 = time.monotonic()
        stats = daemon.run()
        assert time.monotonic() - t0 < 25.0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    assert stats.frames_processed > 5
    bvh = read_bvh(tmp_path / "poses.bvh")
    assert bvh.motion.shape[0] == stats.frames_processed


def test_daemon_from_config_with_a_replay(tmp_path, skeleton):
    rec = tmp_path / "rec"
    with RecordingWriter(rec, INTR, fps=30.0) as writer:
        for _ in range(12):
            writer.write(np.full((6, 8), 2.0, np.float32))
    cfg_path = tmp_path / "daemon.toml"
    cfg_path.write_text('[source]\nspec = "replay:rec"\nrealtime = false\n'
                        '[sinks.jsonl]\npath = "out/poses.jsonl"\n'
                        '[daemon]\nstatus_interval_s = 1.0\n')
    from edgemocap.config import load_daemon_config

    cfg = load_daemon_config(cfg_path)
    assert cfg.source.spec == f"replay:{tmp_path / 'rec'}"
    daemon = Daemon(cfg, tracker_factory=lambda _cfg: FakeTracker(skeleton))
    stats = daemon.run()
    assert stats.frames_processed == 12
    lines = (tmp_path / "out" / "poses.jsonl").read_text().splitlines()
    assert [json.loads(line)["frame"] for line in lines] == list(range(12))


def test_daemon_cli_reports_config_errors(tmp_path, capsys):
    from edgemocap.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('[source]\nspec = "replay:x"\n[daemon]\nqueue_size = 0\n')
    assert main(["daemon", "--config", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "queue_size" in err and "bad.toml:4" in err and "Traceback" not in err


class SmoothableTracker(FakeTracker):
    """FakeTracker with `with_pose`, so the daemon's look-ahead (`edgemocap.lookahead`) runs."""

    def with_pose(self, result, pose):
        return dataclasses.replace(result, pose=pose, joints={"root": pose[:3].copy()})


class PausingSource(ListSource):
    """Frames 0-4, a pause of `pause_s` (the camera stalls), then the rest; `captured` holds
    which frames had been handed over when each pose was written."""

    def __init__(self, frames, pause_s):
        super().__init__(frames, live=False)
        self.pause_s = pause_s
        self.handed = 0

    def frames(self):
        for i, frame in enumerate(self._frames):
            if i == 5:
                time.sleep(self.pause_s)
            self.handed = i + 1
            yield frame


class SpySink:
    name = "spy"

    def __init__(self, source):
        self.source, self.written = source, []

    def open(self):
        pass

    def write(self, result):
        self.written.append((result.frame, self.source.handed, result.joints["root"][2]))

    def close(self):
        pass


def test_lookahead_writes_every_pose_a_frame_late_and_the_held_one_when_the_camera_stalls(
        tmp_path, skeleton):
    """Each pose averaged with its neighbours ((1, 2, 1) / 4: the fake's root z is index /
    100, a straight line, so the average is the same value; its x, the depth, is checked on a
    bent line below); the pose held when no frame comes for 0.1 s goes out then, not after the
    pause; the last at the end; `lookahead_frames = 0` writes each as it is tracked."""
    frames = [DepthFrame(np.full((6, 8), 1.5 + 0.01 * i * i, np.float32), INTR, i, i / 30.0)
              for i in range(10)]
    for lookahead in (1, 0):
        cfg = parse_daemon_config({"source": {"spec": "replay:/unused"},
                                   "tracker": {"lookahead_frames": lookahead},
                                   "daemon": {"status_interval_s": 0.05}})
        source = PausingSource(frames, pause_s=1.0)
        spy = SpySink(source)
        tracker = SmoothableTracker(skeleton)
        stats = Daemon(cfg, tracker_factory=lambda _cfg, t=tracker: t,
                       source_factory=lambda s=source: s,
                       sink_factory=lambda *_a, s=spy: [s]).run()
        assert stats.frames_processed == stats.frames_ok == 10
        assert [f for f, _, _ in spy.written] == list(range(10))
        handed_when_4_written = spy.written[4][1]
        assert handed_when_4_written == 5  # during the pause, before frame 5 came
        assert [z for _, _, z in spy.written] == pytest.approx([i / 100 for i in range(10)])
    # the x of the written poses, the fake's depth 1.5 + 0.01 i^2: averaged it is 0.005 higher
    # inside (frame 5 too: its frame before went out during the pause, as tracked), the ends
    # and frame 4 (held through the pause) as tracked
    cfg = parse_daemon_config({"source": {"spec": "replay:/unused"},
                               "sinks": {"jsonl": {"path": str(tmp_path / "poses.jsonl")}},
                               "daemon": {"status_interval_s": 0.05}})
    Daemon(cfg, tracker_factory=lambda _cfg: SmoothableTracker(skeleton),
           source_factory=lambda: PausingSource(frames, pause_s=1.0)).run()
    x = [r["joints"]["root"][0] for r in jsonl(tmp_path)]
    tracked = [1.5 + 0.01 * i * i for i in range(10)]
    assert x[0] == pytest.approx(tracked[0], abs=1e-5)
    assert x[4] == pytest.approx(tracked[4], abs=1e-5) and x[9] == pytest.approx(tracked[9],
                                                                                 abs=1e-5)
    for i in (1, 2, 3, 5, 6, 7, 8):
        assert x[i] == pytest.approx(tracked[i] + 0.005, abs=1e-5), i
