"""The girth estimated while tracking (`edgemocap.build_estimate`), on rendered walks."""

from importlib import resources

import numpy as np
import pytest

from edgemocap.body.model import BodyShape
from edgemocap.body.scene import prepare_motion, render_scene
from edgemocap.build_estimate import BuildEstimateParams
from edgemocap.errors import ConfigError
from edgemocap.evaluation import frame_camera, on_treadmill
from edgemocap.frames import DepthFrame
from edgemocap.markerset import default_marker_offsets
from edgemocap.tracker import Tracker, TrackerOptions

DATA = resources.files("edgemocap") / "data"


def _walk_frames(shape, n=60):
    from dataclasses import replace

    scene = on_treadmill(prepare_motion(DATA / "demo_walk.amc", DATA / "demo_subject.asf",
                                        fps=30.0, max_frames=n, shape=shape))
    scene = replace(scene, camera=frame_camera(scene, min_depth=2.6))
    frames = [DepthFrame(d, scene.camera.intrinsics, i, t)
              for i, (d, _l, _t, t) in enumerate(render_scene(scene, "kinect", seed=4))]
    return scene, frames


@pytest.fixture(scope="module")
def heavy_walk():
    return _walk_frames(BodyShape(girth=1.3))


def _tracker(scene, **options):
    told = []
    tracker = Tracker.load(skeleton=scene.skeleton, log=told.append,
                           options=TrackerOptions(exclude_motions=("cmu/02/02_01.amc",),
                                                  **options))
    return tracker, told


def test_a_heavy_performer_s_girth_is_estimated_and_taken(heavy_walk):
    scene, frames = heavy_walk
    tracker, told = _tracker(scene)
    table = tracker.marker_offsets.copy()
    assert tracker.body_shape is None
    for frame in frames:
        tracker.process(frame)
    girth = tracker._girth_estimator.girth
    assert girth is not None and abs(girth - 1.3) < 0.12
    # the build reaches the depth term, the depth check and the markers' offsets
    assert tracker.body_shape == BodyShape(girth=girth)
    assert tracker.estimator.surface.body.shape == tracker.body_shape
    assert tracker.depth_check_for(scene.camera.intrinsics)._body.shape == tracker.body_shape
    np.testing.assert_allclose(tracker.marker_offsets,
                               table + default_marker_offsets(girth=girth)
                               - default_marker_offsets())
    assert any(f"girth {girth:.2f}" in line for line in told)
    # a new stream starts from the default build again
    tracker.reset()
    assert tracker.body_shape is None and tracker._girth_estimator.girth is None
    np.testing.assert_array_equal(tracker.marker_offsets, table)
    assert tracker.estimator.surface.body.shape == BodyShape()


def test_the_default_build_is_kept_for_a_performer_of_that_build():
    scene, frames = _walk_frames(None, 60)
    tracker, told = _tracker(scene)
    for frame in frames:
        tracker.process(frame)
    girth = tracker._girth_estimator.girth
    assert girth is not None and abs(girth - 1.0) < 0.1
    assert abs(girth - 1.0) < BuildEstimateParams().min_change  # within the estimate's scatter
    assert tracker.body_shape is None and not told


def _later(frames, start_s, first_index):
    return [DepthFrame(f.depth, f.intrinsics, first_index + i, start_s + f.timestamp_s)
            for i, f in enumerate(frames)]


def test_a_person_back_after_an_absence_is_estimated_anew(heavy_walk):
    """Performers taking turns while the camera streams: the heavy performer leaves, the
    room is empty for 2.5 s, a performer of the default build walks in."""
    scene, frames = heavy_walk
    _, slight = _walk_frames(None, 60)
    end = frames[-1].timestamp_s
    empty = [DepthFrame(np.zeros_like(frames[0].depth), frames[0].intrinsics, len(frames) + i,
                        end + (i + 1) / 30.0) for i in range(75)]
    tracker, told = _tracker(scene)
    for frame in frames + empty:
        tracker.process(frame)
    assert tracker.body_shape is not None  # the heavy performer's, kept while nobody is there
    back = _later(slight, empty[-1].timestamp_s + 1 / 30.0, empty[-1].index + 1)
    tracker.process(back[0])
    assert tracker.body_shape is None and tracker._girth_estimator.girth is None
    assert any("out of view" in line for line in told)
    for frame in back[1:]:
        tracker.process(frame)
    girth = tracker._girth_estimator.girth
    assert girth is not None and abs(girth - 1.0) < 0.1 and tracker.body_shape is None
    # a gap shorter than the wait, or the rule off: the first performer's build is kept
    for options in ({}, dict(build_estimate=BuildEstimateParams(new_performer_after_s=0.0))):
        tracker, _ = _tracker(scene, **options)
        gap = 0.5 if not options else 60.0
        for frame in frames + _later(slight, end + gap, len(frames)):
            tracker.process(frame)
        assert tracker.body_shape is not None and abs(tracker.body_shape.girth - 1.3) < 0.12


def test_a_given_build_is_not_estimated(heavy_walk):
    scene, _frames = heavy_walk
    tracker = Tracker.load(skeleton=scene.skeleton, body_shape=BodyShape(girth=1.2))
    assert tracker._girth_estimator is None
    off, _ = _tracker(scene, build_estimate=BuildEstimateParams(enabled=False))
    assert off._girth_estimator is None
    # the tools' shorthand for it, the other options as they were
    kept = TrackerOptions(stride=3).with_build_kept()
    assert not kept.build_estimate.enabled and kept.stride == 3
    assert Tracker.load(skeleton=scene.skeleton, options=kept)._girth_estimator is None


def test_side_on_frames_are_not_measured(heavy_walk):
    from edgemocap.build_estimate import GirthEstimator

    scene, _frames = heavy_walk
    estimator = GirthEstimator(scene.skeleton)
    pose = np.zeros(3)
    pose[2] = 3.0  # 3 m in front of the camera (world +Z is the camera's side)
    # facing away along +Z: the camera is behind; turned 90 deg: side-on
    assert estimator.offer(_NoParts(), None, np.array([0.0, 0.0, -3.0]), 0.0) is None
    assert estimator.facing_frames == 0  # no parts: not counted
    for heading in (np.pi, np.pi / 2):
        estimator.offer(_Parts(), None, np.array([0.0, 0.0, -3.0]), heading)
    assert estimator.facing_frames == 0


class _NoParts:
    parts = None


class _Parts:
    parts = object()  # never read: the frame is turned away before the torso is fitted


@pytest.mark.parametrize("bad", [dict(every=0), dict(samples=0), dict(facing_deg=0.0),
                                 dict(min_change=1.5), dict(min_points=10),
                                 dict(max_points=60), dict(new_performer_after_s=-1.0)])
def test_bad_parameters_are_config_errors(bad):
    with pytest.raises(ConfigError, match="build_estimate"):
        BuildEstimateParams(**bad)


def test_warmup_leaves_the_fit_s_imports_to_no_frame():
    """The torso fit's first call imported scipy.optimize (~0.3 s) inside a stream's first
    second; `Tracker.warmup` does it before the camera opens (a fresh interpreter)."""
    import subprocess
    import sys

    script = ("import sys\nfrom edgemocap.tracker import Tracker\nt = Tracker.load()\n"
              "assert 'scipy.optimize' not in sys.modules, 'imported at load'\n"
              "t.warmup()\nprint('scipy.optimize' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "True"
