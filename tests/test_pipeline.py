"""End-to-end: render -> record -> `edgemocap track` -> JSONL + BVH, and the tracker itself.

Uses only files inside the package (the bundled CMU walk), so it runs on a fresh clone.
"""

import json
import subprocess
import sys
from dataclasses import replace
from importlib import resources
from pathlib import Path

import bvhio
import numpy as np
import pytest

from edgemocap.body.scene import cut_body, prepare_motion, render_scene
from edgemocap.errors import BadFileError
from edgemocap.evaluation import frame_camera
from edgemocap.frames import DepthFrame
from edgemocap.recording import RecordingWriter
from edgemocap.skeleton.joints import JOINT_NAMES
from edgemocap.tracker import Tracker, TrackerOptions

DATA = Path(str(resources.files("edgemocap") / "data"))
WALK, SUBJECT = DATA / "demo_walk.amc", DATA / "demo_subject.asf"
N_FRAMES = 24


@pytest.fixture(scope="module")
def walk_scene():
    scene = prepare_motion(WALK, SUBJECT, fps=30.0, max_frames=N_FRAMES)
    return replace(scene, camera=frame_camera(scene))


@pytest.fixture(scope="module")
def walk_frames(walk_scene):
    return list(render_scene(walk_scene, "kinect", seed=3))


@pytest.fixture(scope="module")
def tracker(walk_scene):
    t = Tracker.load(options=TrackerOptions(exclude_motions=("cmu/02/02_01.amc",)),
                     skeleton=walk_scene.skeleton)
    t.warmup()
    return t


def test_tracker_follows_a_held_out_walk(tracker, walk_scene, walk_frames):
    tracker.reset()
    errors, states = [], []
    for i, (depth, _labels, truth, t) in enumerate(walk_frames):
        result = tracker.process(DepthFrame(depth, walk_scene.camera.intrinsics, i, t))
        states.append(result.state)
        assert set(result.timings_ms) >= {"segment", "forest", "markers", "knn", "prior",
                                          "solve", "total"}
        if result.ok:
            errors.append([np.linalg.norm(np.subtract(result.joints[n], truth["joints"][n]))
                           for n in JOINT_NAMES])
    errors = np.array(errors)
    assert len(errors) >= 0.8 * N_FRAMES, states
    assert states[0] in ("init", "lost")
    assert np.median(errors) < 0.15  # a broken stage (mirrored, wrong frame) is metres off
    assert np.mean(errors < 0.3) > 0.8


def test_tracker_frames_without_a_person(tracker, walk_scene):
    intr = walk_scene.camera.intrinsics
    empty = np.zeros((intr.height, intr.width), np.float32)
    result = tracker.process(DepthFrame(empty, intr, 0, 0.0))
    assert not result.ok and result.state == "no_person" and result.joints is None
    nan_frame = np.full((intr.height, intr.width), np.nan, np.float32)
    assert not tracker.process(DepthFrame(nan_frame, intr, 1, 0.1)).ok
    with pytest.raises(BadFileError, match="does not match"):
        tracker.process(DepthFrame(empty[:100], intr, 2, 0.2))


def bvhio_positions(path, names, frames):
    root = bvhio.readAsHierarchy(str(path))
    joints = {j.Name: j for j, _, _ in root.layout()}
    out = {}
    for f in frames:
        root.loadPose(f)
        out[f] = {n: np.array(joints[n].PositionWorld) for n in names}
    return out


def test_track_command_writes_matching_jsonl_and_bvh(tmp_path, walk_scene, walk_frames):
    rec = tmp_path / "rec"
    with RecordingWriter(rec, walk_scene.camera.intrinsics, fps=30.0, device="synthetic") as w:
        for depth, labels, truth, t in walk_frames:
            w.write(depth, labels, truth, t)
    jsonl, bvh = tmp_path / "poses.jsonl", tmp_path / "poses.bvh"
    run = subprocess.run([sys.executable, "-m", "edgemocap", "track", "--source", f"replay:{rec}",
                          "--jsonl", str(jsonl), "--bvh", str(bvh)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "standard skeleton" in run.stderr + run.stdout  # no actor file: says so
    lines = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert [r["frame"] for r in lines] == list(range(N_FRAMES))
    ok = [r for r in lines if r["ok"]]
    assert len(ok) >= 0.7 * N_FRAMES
    first = ok[0]
    assert set(first) >= {"frame", "t", "ok", "joints", "angles", "markers",
                          "world_from_camera", "ms"}
    assert set(first["joints"]) == set(JOINT_NAMES)
    assert len(first["angles"]["lclavicle"]) == 2 and len(first["angles"]["lradius"]) == 1
    # interfaces.md: bvhio's FK of the BVH = JSONL joints (camera -> world, cm), within 1 mm.
    # The END of bone X is where X's first child joint sits in the BVH.
    from edgemocap.skeleton.standard import standard_skeleton

    skel = standard_skeleton()
    child_of = {skel.names[b]: skel.names[skel.children(b)[0]] for b in range(skel.n_bones)
                if skel.children(b)}
    names = ["root"] + [child_of[n] for n in JOINT_NAMES[1:] if n in child_of]
    frames = [r["frame"] for r in ok[:: max(1, len(ok) // 5)]]
    theirs = bvhio_positions(bvh, names, frames)
    checked = 0
    for r in (lines[f] for f in frames):
        t = np.array(r["world_from_camera"])
        for joint in JOINT_NAMES:
            bvh_name = "root" if joint == "root" else child_of.get(joint)
            if bvh_name is None:
                continue
            world = t[:3, :3] @ np.array(r["joints"][joint]) + t[:3, 3]
            assert np.abs(theirs[r["frame"]][bvh_name] / 100.0 - world).max() < 1e-3, joint
            checked += 1
    assert checked > 50


def test_demo_saves_a_recording_that_replays(tmp_path, capsys):
    """`edgemocap demo --recording DIR`: a first recording for users without a camera."""
    from edgemocap.cli import main
    from edgemocap.recording import RecordingReader

    out, rec = tmp_path / "out", tmp_path / "rec"
    assert main(["demo", "--frames", "8", "-o", str(out), "--recording", str(rec)]) == 0
    assert "tracked 8/8 frames" in capsys.readouterr().out
    reader = RecordingReader(rec)
    assert len(reader) == 8 and reader.fps == 30.0
    depth = reader.read(3).depth
    assert depth.shape == (reader.intrinsics.height, reader.intrinsics.width)
    assert 2.0 < np.median(depth[depth > 0]) < 8.0  # metres: the performer, 2.6 m or more away
    poses = [json.loads(line) for line in (out / "demo.jsonl").read_text().splitlines()]
    assert len(poses) == 8 and all(p["ok"] for p in poses)
    assert main(["demo", "--frames", "8", "-o", str(out), "--recording", str(rec)]) == 1
    err = capsys.readouterr().err  # never written over, and no --overwrite offered
    assert "folder exists and is not empty" in err and "--overwrite" not in err

def test_track_command_user_errors(tmp_path):
    run = subprocess.run([sys.executable, "-m", "edgemocap", "track", "--source",
                          f"replay:{tmp_path / 'nothing'}"], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 1
    assert "Traceback" not in run.stderr and "nothing" in run.stderr
    assert "recording folder not found" in run.stderr
    assert "retry" not in run.stderr and "warm-up" not in run.stderr  # before the models load
    (tmp_path / "empty").mkdir()
    run = subprocess.run([sys.executable, "-m", "edgemocap", "track", "--source",
                          f"replay:{tmp_path / 'empty'}"], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 1 and "not an edgemocap recording" in run.stderr
    assert "retry" not in run.stderr
    run = subprocess.run([sys.executable, "-m", "edgemocap", "track", "--source",
                          f"replay:{tmp_path / 'empty'}", "--profile", "oak.toml"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 1 and "takes no device profile" in run.stderr
    assert "retry" not in run.stderr


def test_frames_without_a_floor_use_the_streams_last_one(tracker, walk_scene, walk_frames,
                                                         monkeypatch):
    """The forest's height feature needs the floor: a frame whose floor is out of view (here
    blanked) gets the last plane the stream saw, not a guess; a reset forgets it."""
    from edgemocap.forest import kernel

    seen = []
    real = kernel.classify_pixels

    def spy(*args, **kwargs):
        seen.append(args[6] if len(args) > 6 else kwargs.get("floor_plane"))
        return real(*args, **kwargs)

    monkeypatch.setattr(kernel, "classify_pixels", spy)
    intr = walk_scene.camera.intrinsics
    depth, labels = walk_frames[0][0], walk_frames[0][1]
    no_floor = np.where(labels > 0, depth, 0.0).astype(np.float32)  # the person only
    tracker.reset()
    first = tracker.observe(DepthFrame(depth, intr, 0, 0.0))
    second = tracker.observe(DepthFrame(no_floor, intr, 1, 1 / 30))
    assert first.segmentation.floor_plane is not None and second.segmentation.floor_plane is None
    np.testing.assert_array_equal(seen[1], first.segmentation.floor_plane)
    tracker.reset()
    tracker.observe(DepthFrame(no_floor, intr, 2, 2 / 30))
    assert seen[2] is None


def test_person_still_found_when_the_legs_leave_the_view(walk_scene, walk_frames):
    """A performer tracked whole, then seen only from the hips up with no floor in view, is
    still the person (shorter than a person, but on the last mask); without that rule the
    segmentation finds no one."""
    from edgemocap.segmentation import SegmentationParams, segment_person

    intr = walk_scene.camera.intrinsics
    for params, should_find in ((SegmentationParams(), True),
                                (SegmentationParams(min_height_tracked_m=10.0), False)):
        previous = segment_person(walk_frames[0][0], intr, None, params)
        found = []
        for depth, labels, _truth, _t in walk_frames[1:6]:
            # cut at 45% of the body's image height (under 0.8 m of it left), no floor in view
            depth, labels = cut_body(depth, labels, 0.45, 0.4)
            seg = segment_person(depth, intr, previous, params)
            body = labels > 0
            found.append((seg.mask & body).sum() / max((seg.mask | body).sum(), 1) > 0.8)
            previous = seg
        assert all(found) if should_find else not any(found), found


def test_markers_are_told_when_no_floor_is_in_view(tracker, walk_scene, walk_frames,
                                                   monkeypatch):
    """The tracker tells mean-shift whether this frame shows a floor: without one (legs cut
    off, the performer close) weak lower-leg modes are dropped (`markers.find_markers`)."""
    import edgemocap.markers as markers_mod

    seen = []
    real = markers_mod.find_markers

    def spy(*args, floor_in_view=True, **kwargs):
        seen.append(floor_in_view)
        return real(*args, floor_in_view=floor_in_view, **kwargs)

    monkeypatch.setattr(markers_mod, "find_markers", spy)
    intr = walk_scene.camera.intrinsics
    tracker.reset()
    for i, (depth, labels, _truth, t) in enumerate(walk_frames[:4]):
        if i >= 2:
            depth, labels = cut_body(depth, labels, 0.45, 0.4)  # hips up, no floor
        tracker.process(DepthFrame(depth, intr, i, t))
    assert seen == [True, True, False, False]


def test_markers_come_from_the_bundled_forests_votes(tracker, walk_scene, walk_frames):
    """The bundled forest has leaf offsets and the tracker hands its pixels' votes to mean-shift
    (its markers are those of `find_markers` with the votes). The votes come from bodies of every
    build seen from every side; a fixed push-back fits one girth. On the bundled walk turning in
    place at 90 deg/s with a heavy build (girth 1.3) the voted markers lie nearer the parts'
    centres on the rendered body than the surface modes pushed back (measured, 24 frames:
    median 2.6 against 3.7 cm, mean 4.6 against 5.5 cm; with the default build facing the
    camera the push-back's median is the better one, 2.3 against 2.7 cm, the means 4.1 / 4.2)."""
    from edgemocap.body.model import BodyShape
    from edgemocap.body.scene import scene_body
    from edgemocap.evaluation import turning
    from edgemocap.markers import find_markers
    from edgemocap.skeleton.joints import transform_points

    assert tracker.forest.has_votes
    intr = walk_scene.camera.intrinsics
    tracker.reset()
    previous = None
    for i, (depth, _labels, _truth, t) in enumerate(walk_frames[:6]):
        obs = tracker.observe(DepthFrame(depth, intr, i, t))
        parts = obs.parts
        assert parts.votes is not None and parts.votes.shape == (parts.n, 15, 3)
        as_tracked = find_markers(parts.rows, parts.cols, parts.probs, depth, intr, parts.stride,
                                  previous, votes=parts.votes)
        np.testing.assert_array_equal(obs.markers_camera.positions, as_tracked.positions)
        previous = obs.markers_camera

    heavy = prepare_motion(WALK, SUBJECT, fps=30.0, max_frames=N_FRAMES,
                           shape=BodyShape(girth=1.3))
    heavy = turning(heavy, 90.0)
    heavy = replace(heavy, camera=frame_camera(heavy))
    body = scene_body(heavy)
    intr = heavy.camera.intrinsics
    voted, surface = [], []
    tracker.reset()
    for i, (depth, _labels, _truth, t) in enumerate(render_scene(heavy, "kinect", seed=3)):
        parts = tracker.observe(DepthFrame(depth, intr, i, t)).parts
        plain = find_markers(parts.rows, parts.cols, parts.probs, depth, intr, parts.stride)
        votes = find_markers(parts.rows, parts.cols, parts.probs, depth, intr, parts.stride,
                             votes=parts.votes)
        centres = transform_points(heavy.camera.camera_from_world,
                                   body.primitives(heavy.poses[i]).part_centres())
        both = plain.present & votes.present
        voted.append(np.linalg.norm(votes.positions - centres, axis=1)[both])
        surface.append(np.linalg.norm(plain.positions - centres, axis=1)[both])
    voted, surface = np.concatenate(voted), np.concatenate(surface)
    print(f"heavy build turning: voted median {100 * np.median(voted):.1f} mean "
          f"{100 * np.mean(voted):.1f} cm, surface {100 * np.median(surface):.1f} / "
          f"{100 * np.mean(surface):.1f} cm")
    assert voted.size >= 300
    assert np.median(voted) < 0.85 * np.median(surface)
    assert np.mean(voted) < 0.92 * np.mean(surface)


def _lower_leg_side_accuracy(tracker, walk_scene, walk_frames):
    """Share of the true lower-leg pixels whose larger lower-leg probability is the right side."""
    from edgemocap.frames import PART_INDEX

    sides = np.array([PART_INDEX["l_lower_leg"], PART_INDEX["r_lower_leg"]])
    tracker.reset()
    right = total = 0
    for i, (depth, labels, _truth, t) in enumerate(walk_frames):
        frame = DepthFrame(depth, walk_scene.camera.intrinsics, i, t)
        tracker.process(frame)
        parts = tracker.last_observation.parts  # labelled before this frame was posed
        if parts is None or i == 0:
            continue
        true_part = labels[parts.rows, parts.cols].astype(int) - 1
        on_leg = np.isin(true_part, sides)
        guess = sides[np.argmax(parts.probs[on_leg][:, sides], axis=1)]
        right += int(np.sum(guess == true_part[on_leg]))
        total += int(on_leg.sum())
    return right / total


def test_tracked_legs_give_lower_leg_pixels_their_side(tracker, walk_scene, walk_frames):
    # the sides alone: the limb segments' step moves probability between a side's two leg
    # parts, which can change which side's lower leg is larger
    shipped = tracker.options
    tracker.options = replace(shipped, limb_segments=False)
    try:
        with_sides = _lower_leg_side_accuracy(tracker, walk_scene, walk_frames)
        tracker.options = replace(shipped, limb_sides=False, limb_segments=False)
        forest_only = _lower_leg_side_accuracy(tracker, walk_scene, walk_frames)
    finally:
        tracker.options = shipped
    print(f"lower-leg pixels on the right side: {forest_only:.3f} -> {with_sides:.3f}")
    assert with_sides > forest_only + 0.03


def _leg_segment_accuracy(tracker, scene, frames):
    """Share of the true upper- and lower-leg pixels whose larger probability of their side's
    two leg parts is the right one."""
    from edgemocap.frames import PART_INDEX

    segments = np.array([[PART_INDEX[f"{s}_upper_leg"], PART_INDEX[f"{s}_lower_leg"]]
                         for s in "lr"])
    tracker.reset()
    right = total = 0
    for i, (depth, labels, _truth, t) in enumerate(frames):
        tracker.process(DepthFrame(depth, scene.camera.intrinsics, i, t))
        parts = tracker.last_observation.parts  # labelled before this frame was posed
        if parts is None or i == 0:
            continue
        true_part = labels[parts.rows, parts.cols].astype(int) - 1
        for pair in segments:
            on_leg = np.flatnonzero(np.isin(true_part, pair))
            guess = pair[np.argmax(parts.probs[on_leg][:, pair], axis=1)]
            right += int(np.sum(guess == true_part[on_leg]))
            total += on_leg.size
    return right / total


def test_tracked_legs_give_thigh_and_shin_pixels_their_part(tracker):
    """The bundled walk turning in place at 90 deg/s (the forest's knee boundary wanders most
    seen from the side; facing the camera it is right for 96-97% of the leg pixels either way).
    Measured: 91.7% -> 95.9% of the leg pixels on the right segment."""
    from edgemocap.evaluation import turning

    scene = prepare_motion(WALK, SUBJECT, fps=30.0, max_frames=86)
    scene = turning(replace(scene, camera=frame_camera(scene)), 90.0)
    frames = list(render_scene(scene, "kinect", seed=3))
    with_segments = _leg_segment_accuracy(tracker, scene, frames)
    shipped = tracker.options
    tracker.options = replace(shipped, limb_segments=False)
    try:
        forest_only = _leg_segment_accuracy(tracker, scene, frames)
    finally:
        tracker.options = shipped
    print(f"leg pixels given the right segment: {forest_only:.3f} -> {with_segments:.3f}")
    assert with_segments > forest_only + 0.02


def test_an_oak_recording_renders_and_tracks_from_the_command_line(tmp_path):
    """`render --camera oak-d` writes an OAK-D-like recording (640x400 stereo depth, focal
    length 441 px); `track` reads its intrinsics from camera.json and follows the walk on it
    (the forest's offsets scaled to that camera: `forest.kernel.camera_offsets`)."""
    from edgemocap.cli import main

    rec, jsonl = tmp_path / "oak", tmp_path / "oak.jsonl"
    assert main(["render", str(WALK), "--asf", str(SUBJECT), "-o", str(rec), "--camera", "oak-d",
                 "--frames", "8", "--yaw", "20"]) == 0
    camera = json.loads((rec / "camera.json").read_text())
    assert (camera["width"], camera["height"], camera["fx"], camera["fy"]) == (640, 400, 441.0,
                                                                               441.0)
    assert main(["track", "--source", f"replay:{rec}", "--jsonl", str(jsonl)]) == 0
    lines = [json.loads(line) for line in jsonl.read_text().splitlines()]
    truth = [json.loads(line) for line in (rec / "truth.jsonl").read_text().splitlines()]
    assert len(lines) == 8 and all(r["ok"] for r in lines)
    err = [np.linalg.norm(np.array(r["joints"][j]) - np.array(t["joints"][j]))
           for r, t in zip(lines, truth) for j in ("root", "lfemur", "rtibia", "head")]
    print(f"median joint error {np.median(err):.3f} m")
    assert np.median(err) < 0.06  # uncalibrated (standard skeleton); measured 3.2 cm


def test_a_high_resolution_camera_gets_a_coarser_forest_grid(tracker):
    """`Tracker.stream_stride`: 640x480 / 640x400 cameras keep the stride of 4; an OAK-D at
    1280x800 (882 px, the body on ~4x the pixels) gets 7, and its frames are classified on it."""
    from edgemocap.frames import CameraIntrinsics

    for name in ("kinect", "xtion", "oak-d", "oak-d-lite"):
        assert tracker.stream_stride(CameraIntrinsics.preset(name)) == 4, name
    full = CameraIntrinsics(1280, 800, 882.5, 882.5, 639.5, 399.5)
    assert tracker.stream_stride(full) == 7
    scene = prepare_motion(WALK, SUBJECT, fps=30.0, max_frames=2, intrinsics=full)
    scene = replace(scene, camera=frame_camera(scene, intrinsics=full))
    depth, labels, _truth, t = next(iter(render_scene(scene, "kinect", seed=3)))
    tracker.reset()
    try:
        tracker.process(DepthFrame(depth, full, 0, t))
        parts = tracker.last_observation.parts
        assert parts.stride == 7 and np.all(parts.rows % 7 == 0) and np.all(parts.cols % 7 == 0)
        lab = labels[parts.rows, parts.cols]
        print(f"pixels right at stride 7: {np.mean(parts.probs.argmax(1) + 1 == lab):.3f}")
        assert np.mean(parts.probs.argmax(1) + 1 == lab) > 0.7
        # the depth check renders on the same coarser grid (a 183x115 image, not 320x200)
        check = tracker.depth_check_for(full)
        assert check.params.downscale == 7
        seg = tracker.last_observation.segmentation
        assert check.score(tracker.estimator.save_state().last_pose, depth, seg.mask,
                           seg.world_from_camera) < 0.06
        assert tracker.depth_check_for(CameraIntrinsics.preset("kinect")).params.downscale == 4
    finally:
        tracker.reset()


def test_frames_with_the_person_at_the_image_edge_hold_back_the_far_marker_gate(
        tracker, walk_scene, walk_frames):
    """The tracker counts the frames in a row with the person clear of the image's left and
    right edges (`EstimatorParams.marker_gate_in_view`: the far-marker gate waits for them); a
    frame with the person cut off by an edge starts the count again."""
    intr = walk_scene.camera.intrinsics
    tracker.reset()
    try:
        counts = []
        for i, (depth, _labels, _truth, t) in enumerate(walk_frames[:6]):
            tracker.process(DepthFrame(depth, intr, i, t))
            bbox = tracker.last_observation.segmentation.bbox
            counts.append(tracker.frames_in_view)
            assert (counts[-1] > 0) == (bbox[1] > 3 and bbox[3] < intr.width - 3)
        assert counts[-1] >= 1
        depth = walk_frames[6][0]
        cols = np.flatnonzero((depth > 0).any(axis=0) & (depth < 3.5).any(axis=0))
        cut = np.roll(depth, -int(np.median(cols)), axis=1)  # the body across the left edge
        cut[:, -int(np.median(cols)):] = 0.0
        tracker.process(DepthFrame(cut, intr, 6, walk_frames[6][3]))
        assert tracker.last_observation.segmentation.bbox[1] <= 3
        assert tracker.frames_in_view == 0
    finally:
        tracker.reset()


_FIRST_FRAMES_SCRIPT = r"""
import sys
from dataclasses import replace
from numba.core.dispatcher import Dispatcher
from edgemocap.body.scene import prepare_motion, render_scene
from edgemocap.evaluation import frame_camera
from edgemocap.frames import DepthFrame
from edgemocap.tracker import Tracker

walk, subject, n_frames = sys.argv[1], sys.argv[2], 4
scene = prepare_motion(walk, subject, fps=30.0, max_frames=n_frames)
scene = replace(scene, camera=frame_camera(scene))
frames = list(render_scene(scene, "kinect", seed=3))  # the renderer's kernels are not counted


def specialisations():
    found = {}
    for name, module in list(sys.modules.items()):
        if name.startswith("edgemocap"):
            for attr, value in vars(module).items():
                if isinstance(value, Dispatcher):
                    found[f"{name}.{attr}"] = len(value.overloads)
    return found


tracker = Tracker.load()
tracker.warmup()
before = specialisations()
print("compact", "compact" in vars(tracker.forest))  # the walk's layout, built in 0.6 s
states = []
for i, (depth, _labels, _truth, t) in enumerate(frames):
    states.append(tracker.process(DepthFrame(depth, scene.camera.intrinsics, i, t)).state)
after = specialisations()
added = sorted(k for k in after if after[k] != before.get(k, 0))
print("states", *states)
print("added", *added)
"""


def test_after_warmup_the_first_frames_compile_nothing(tmp_path):
    """`Tracker.warmup` compiles (or loads from numba's cache) every kernel specialisation the
    first frames use: initialisation, then tracking with the depth term and the depth check.
    A specialisation first met on a camera's first frame costs seconds there (a floor-plane
    refit and the depth check's layout once did: 1.9 s). Counted in a fresh interpreter, as
    numba's own dispatchers see it, so earlier tests cannot have compiled them already."""
    script = tmp_path / "first_frames.py"
    script.write_text(_FIRST_FRAMES_SCRIPT)
    out = subprocess.run([sys.executable, str(script), str(WALK), str(SUBJECT)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = dict(line.split(" ", 1) for line in out.stdout.splitlines() if " " in line)
    states = lines["states"].split()
    assert states[0] == "init" and "ok" in states[1:], states
    assert lines["compact"] == "True"
    assert lines.get("added", "").strip() == "", lines["added"]
