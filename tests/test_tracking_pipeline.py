"""Tracking on two threads (`edgemocap.pipeline`): the same results as one thread, in order,
with failures where they happened."""

import threading
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from edgemocap.body.scene import prepare_motion, render_scene
from edgemocap.evaluation import frame_camera
from edgemocap.frames import DepthFrame
from edgemocap.pipeline import map_ahead, pipelining_supported, track_frames
from edgemocap.tracker import Tracker, TrackerOptions

DATA = Path(str(resources.files("edgemocap") / "data"))


def test_map_ahead_keeps_order_and_works_one_item_ahead_on_another_thread():
    caller = threading.current_thread().name
    computed = []
    second_ready = threading.Event()

    def square(x):
        computed.append(x)
        if x == 1:
            second_ready.set()
        return x * x, threading.current_thread().name

    stream = map_ahead(square, range(6))
    value, thread = next(stream)
    assert value == 0 and thread != caller
    # while the caller holds the first result, the worker computes the next
    assert second_ready.wait(5.0)
    assert [v for v, _ in stream] == [1, 4, 9, 16, 25]
    assert computed == list(range(6))


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # dies()
def test_map_ahead_raises_failures_in_place_and_stops_when_closed():
    def fn(x):
        if x == 2:
            raise ValueError("frame 2 is bad")
        return x

    stream = map_ahead(fn, range(5))
    assert next(stream) == 0 and next(stream) == 1
    with pytest.raises(ValueError, match="frame 2 is bad"):
        next(stream)

    def items():
        yield 0
        yield 1
        raise OSError("camera unplugged")

    assert list(zip(range(2), map_ahead(lambda x: x, items()))) == [(0, 0), (1, 1)]
    with pytest.raises(OSError, match="unplugged"):
        list(map_ahead(lambda x: x, items()))

    def dies(_x):  # not an Exception: the thread ends without handing anything over
        raise SystemExit

    with pytest.raises(RuntimeError, match="stopped without a result"):
        list(map_ahead(dies, range(3)))

    seen = []
    stream = map_ahead(seen.append, iter(range(1000)))
    next(stream)
    stream.close()  # the worker stops after its current item
    count = len(seen)
    assert count < 10
    threading.Event().wait(0.2)
    assert len(seen) == count


def test_the_pipeline_tracks_exactly_as_one_thread(tmp_path):
    """The bundled walk with a frame without a person in the middle (the estimator resets and
    re-initialises) and past the depth check's leg-swap probe (every 5th check): every result
    the same, bit for bit."""
    scene = prepare_motion(DATA / "demo_walk.amc", DATA / "demo_subject.asf", fps=30.0,
                           max_frames=24)
    scene = replace(scene, camera=frame_camera(scene))
    intr = scene.camera.intrinsics
    frames = [DepthFrame(depth, intr, i, t)
              for i, (depth, _labels, _truth, t) in enumerate(render_scene(scene, "kinect",
                                                                           seed=5))]
    frames[9] = replace(frames[9], depth=np.zeros_like(frames[9].depth))
    tracker = Tracker.load(options=TrackerOptions(exclude_motions=("cmu/02/02_01.amc",)),
                           skeleton=scene.skeleton)
    tracker.warmup()
    assert pipelining_supported()  # omp here; workqueue would fall back to one thread

    runs = {}
    for pipelined in (False, True, False, True):
        tracker.reset()
        runs[pipelined] = list(track_frames(tracker, frames, pipelined))
    one, two = runs[False], runs[True]
    assert [r.frame for r in two] == list(range(len(frames)))
    assert [r.state for r in two] == [r.state for r in one]
    assert two[9].state == "no_person" and sum(r.ok for r in two) >= 20
    for a, b in zip(one, two):
        assert (a.pose is None) == (b.pose is None)
        if a.pose is not None:
            assert np.array_equal(a.pose, b.pose)
            assert np.array_equal(a.markers.positions, b.markers.positions, equal_nan=True)
            assert all(np.array_equal(a.joints[n], b.joints[n]) for n in a.joints)
        assert set(b.timings_ms) == set(a.timings_ms)
        assert b.timings_ms["total"] >= b.timings_ms["segment"] + b.timings_ms["forest"]
    # a pose given back (`Tracker.with_pose`, as `edgemocap.lookahead` does): the same joints
    # and angles as tracked; another pose moves them
    tracked = two[3]
    again = tracker.with_pose(tracked, tracked.pose)
    assert again.joints == tracked.joints and again.angles_deg == tracked.angles_deg
    bent = tracked.pose.copy()
    bent[3:] += 0.05
    other = tracker.with_pose(tracked, bent)
    assert other.joints["lhand"] != tracked.joints["lhand"] and other.frame == tracked.frame
    assert other.angles_deg["lfemur"] != tracked.angles_deg["lfemur"]
