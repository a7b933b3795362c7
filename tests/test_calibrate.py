"""`edgemocap calibrate` on rendered recordings: a T-pose gives an actor file close to the
performer's true skeleton; walking or a cut-off body gives a clear message, not a bad file."""

import json
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from edgemocap.body.model import BodyShape
from edgemocap.body.scene import prepare_motion, render_scene
from edgemocap.calibration.fit import load_actor, standing_height
from edgemocap.recording import RecordingWriter
from edgemocap.skeleton.standard import standard_skeleton

DATA = Path(str(resources.files("edgemocap") / "data"))


def record(folder, tpose_frames, motion_frames, shape=BodyShape(), distance=3.0, height=1.0):
    scene = prepare_motion(DATA / "demo_walk.amc", DATA / "demo_subject.asf", distance=distance,
                           height=height, fps=30.0, tpose_frames=tpose_frames,
                           max_frames=tpose_frames + motion_frames, shape=shape)
    with RecordingWriter(folder, scene.camera.intrinsics, fps=30.0, device="synthetic") as w:
        for depth, labels, truth, t in render_scene(scene, "kinect", seed=5):
            w.write(depth, labels, truth, t)
    return scene


def calibrate(folder, out):
    return subprocess.run([sys.executable, "-m", "edgemocap", "calibrate", "--source",
                           f"replay:{folder}", "-o", str(out), "--timeout", "120"],
                          capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("shape", [BodyShape(height_scale=0.95, girth=0.9),
                                   BodyShape(height_scale=1.04, girth=1.3, torso_depth=0.9,
                                             limb_girth=1.08)],
                         ids=["short and thin", "tall and heavy"])
def test_calibrate_a_performer(tmp_path, shape):
    scene = record(tmp_path / "rec", 12, 0, shape)
    out = tmp_path / "actor.json"
    run = calibrate(tmp_path / "rec", out)
    assert run.returncode == 0, run.stderr[-2000:]
    actor = load_actor(out)
    truth = scene.skeleton
    # the build the tracker's body model takes from the radii (`calibration.build`)
    build = actor.body_shape(actor.skeleton(standard_skeleton()))  # as `Tracker.load` does
    assert abs(build.girth - shape.girth) < 0.06
    assert abs(build.torso_depth - shape.torso_depth) < 0.12
    assert abs(build.limb_girth - shape.limb_girth) < 0.12
    assert f"girth {build.girth:.2f}" in run.stdout
    assert f"marker offsets: motion table for girth {build.girth:.2f}" in run.stdout
    # the tracker of this actor gives it to the depth term's and the depth check's body model
    from edgemocap.tracker import Tracker

    said = []
    tracker = Tracker.load(actor_path=out, log=said.append)
    assert f"build girth {build.girth:.2f}" in said[0]
    assert tracker.body_shape == build
    assert tracker.estimator.surface.body.shape == build
    assert tracker.depth_check_for(scene.camera.intrinsics)._body.shape == build
    assert abs(actor.height_m - standing_height(truth)) < 0.03
    errors = [abs(actor.bone_lengths[b] - truth.lengths[truth.index(b)])
              for b in ("lfemur", "ltibia", "lhumerus", "upperback", "lclavicle")]
    assert sum(errors) / len(errors) < 0.04
    data = json.loads(out.read_text())
    assert data["format"] == "edgemocap-actor" and data["version"] == 1
    assert set(data["marker_offsets_m"]) >= {"head", "l_lower_leg"}
    # ... and the motion table of marker offsets for that girth (as `Tracker.load` takes them)
    from edgemocap.markerset import default_marker_offsets

    np.testing.assert_allclose(actor.marker_offsets, default_marker_offsets(girth=build.girth),
                               atol=1e-5)
    assert data["info"]["marker_offsets"] == f"motion table for girth {build.girth:.2f}"
    np.testing.assert_allclose(tracker.marker_offsets, actor.marker_offsets)


def test_walking_is_not_a_tpose(tmp_path):
    record(tmp_path / "rec", 0, 20)
    run = calibrate(tmp_path / "rec", tmp_path / "actor.json")
    assert run.returncode == 1
    assert "T-pose" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "actor.json").exists()


def test_cut_off_body_is_reported(tmp_path):
    record(tmp_path / "rec", 12, 0, distance=1.6, height=1.3)
    run = calibrate(tmp_path / "rec", tmp_path / "actor.json")
    assert run.returncode == 1
    assert "cut off" in run.stderr or "cannot see" in run.stderr, run.stderr[-500:]
    assert not (tmp_path / "actor.json").exists()


@pytest.mark.parametrize("missing", ["nothing-here"])
def test_bad_source(tmp_path, missing):
    run = calibrate(tmp_path / missing, tmp_path / "a.json")
    assert run.returncode == 1 and "Traceback" not in run.stderr
