"""The error split of `edgemocap eval --feed`: the tracker fed a perfect forest or perfect markers.

On the bundled demo walk (left out of the pose database). Measured on 20 frames: forest 11 mm,
true labels 11 mm, true markers 8 mm MPJPE (13, 11 and 8 with the markers' solve run to
convergence before the depth rounds; before the depth term, `edgemocap.depth_term`: 36, 29 and
10 mm); the bounds leave room for noise but fail if the truth is not what reaches the
solver (it would then track like the forest).
"""

from importlib import resources

import numpy as np
import pytest

from edgemocap.evaluation import run_motion
from edgemocap.frames import CameraIntrinsics

DATA = resources.files("edgemocap") / "data"


def _walk(max_frames=20, **kwargs):
    """The summary of the bundled walk tracked (left out of the database) with `kwargs`."""
    return run_motion(DATA / "demo_walk.amc", DATA / "demo_subject.asf", max_frames=max_frames,
                      motion_name="02/02_01.amc", **kwargs).summary()


def _shipped_and_patched(monkeypatch, target, name, value, **kwargs):
    """`_walk(**kwargs)` as shipped, then again with `target.name` replaced by `value`."""
    shipped = _walk(**kwargs)
    monkeypatch.setattr(target, name, value)
    return shipped, _walk(**kwargs)


def _without_depth_check(monkeypatch):
    """The depth check restarts a pose tracked turned round whatever turned it round
    (`edgemocap.depth_check`), so a step's own gain is measured with the check off."""
    import functools

    from edgemocap import evaluation
    from edgemocap.depth_check import DepthCheckParams

    monkeypatch.setattr(evaluation, "TrackerOptions", functools.partial(
        evaluation.TrackerOptions, depth_check=DepthCheckParams(enabled=False)))


def _assert_shipped_tracks_better(what, shipped, patched, max_mm, max_ratio):
    """Every frame tracked as shipped, under max_mm MPJPE and under max_ratio x patched."""
    print(f"{what}: {shipped['mpjpe_mm']:.0f} mm as shipped, {patched['mpjpe_mm']:.0f} mm "
          "patched")
    assert shipped["tracked_pct"] == 100
    assert shipped["mpjpe_mm"] < max_mm
    assert shipped["mpjpe_mm"] < max_ratio * patched["mpjpe_mm"]


def test_feeding_the_truth_splits_the_error_between_the_stages():
    forest, labels, anchors = (_walk(feed=feed) for feed in ("forest", "labels", "anchors"))
    assert forest["condition"] == "all three terms"
    assert labels["condition"] == "all three terms, true labels"
    assert anchors["condition"] == "all three terms, true markers"
    for s in (forest, labels, anchors):
        assert s["tracked_pct"] == 100
    print({s["condition"]: round(s["mpjpe_mm"], 1) for s in (forest, labels, anchors)})
    assert anchors["mpjpe_mm"] < 25
    # the depth term sees the body whatever the markers are, so better markers gain less than
    # before it (true markers 0.5 x true labels' MPJPE without it, 0.7 x with 240 points, 0.82
    # x with 960 points and 5 rounds, 5.3 against 6.5 mm, with up to 10, 5.4 against 6.6, with
    # the joint limits widened to the database's range, `database_limits`, 5.6 against 6.0)
    assert anchors["mpjpe_mm"] < 0.95 * labels["mpjpe_mm"]
    # with the depth points matched along the camera's rays (`depth_term`) the walk's three
    # are 3.2 (the forest) / 3.5 (true labels) / 3.1 mm: the labels' markers matter little
    # once the depth points hold the body, and a perfect forest is within this short walk's
    # noise of ours; a stage gone wrong would stand out
    assert labels["mpjpe_mm"] < 1.25 * forest["mpjpe_mm"]
    assert forest["mpjpe_mm"] < 1.25 * labels["mpjpe_mm"] + 1.0


def test_an_oak_camera_is_tracked_as_well_as_the_training_camera(monkeypatch):
    """An OAK-D's stereo depth at 640x400 has a focal length of ~441 px against the training
    views' 525: the forest's offsets are scaled to it (`forest.kernel.camera_offsets`).
    Measured on 20 frames of the walk: OAK-D 6 mm, OAK-D unscaled 10 mm (7 and 10 with 5
    depth rounds of 3; with 240 depth points and 2 rounds, `DepthTermParams`, 11 and 13; with
    160 points 13 and 18; 14 and 21 with the markers' solve run to convergence before the
    depth rounds; before the depth term: Kinect 27 mm, OAK-D 28, unscaled 42; OAK-D Lite,
    432 px: 29 / 46 mm): the denser depth term makes up for much of
    the unscaled forest's labels, so the bound is 0.9x."""
    from edgemocap.forest import kernel

    oak = CameraIntrinsics.preset("oak-d")
    shipped, unscaled = _shipped_and_patched(
        monkeypatch, kernel, "camera_offsets", lambda forest, *_a, **_k: forest.compact.offsets,
        intrinsics=oak)
    _assert_shipped_tracks_better("OAK-D 640x400", shipped, unscaled, 35, 0.9)


def test_an_oaks_stereo_depth_needs_subpixel_disparity():
    """Why the OAK profiles turn subpixel disparity on (`firmware_cfg/oak-*.toml`): without it
    an OAK-D at 640x400 resolves depth at 3 m in 27 cm steps (`SensorModel.stereo`). Measured
    on 20 frames of the walk: stereo depth with DepthAI's 1/8 px steps 9 mm, whole pixels
    81 mm (89 with 5 depth rounds of 3; with 240 depth points and 2 rounds 14 and 63; 62 with the markers' solve run to
    convergence first; before the depth term 28 and
    76 mm; the Kinect-like model on the same camera 28)."""
    oak = CameraIntrinsics.preset("oak-d")
    subpixel = _walk(intrinsics=oak, noise="stereo")
    whole_pixels = _walk(intrinsics=oak, noise="stereo-integer")
    _assert_shipped_tracks_better("OAK-D stereo depth (patched: whole-pixel disparity)",
                                  subpixel, whole_pixels, 35, 0.6)


def test_an_unknown_feed_is_refused():
    with pytest.raises(ValueError, match="feed must be one of"):
        _walk(feed="oracle")


def test_a_walk_across_the_room_is_rendered_with_its_walls_clear_of_it():
    """`room_around`: the default room's back wall stands 4.2 m from the camera, where a walk
    framed by `frame_camera` ends; rendered in the default room the walker reaches the wall
    and is lost or merged with it, in the room moved out around the walk every frame's
    person is found. A walk on a treadmill keeps the default room."""
    from dataclasses import replace

    from edgemocap.body.render import Room, room_from_camera
    from edgemocap.body.scene import prepare_motion, render_scene
    from edgemocap.evaluation import frame_camera, on_treadmill, room_around
    from edgemocap.segmentation import segment_person
    from edgemocap.skeleton.joints import transform_points

    walk = prepare_motion(DATA / "demo_walk.amc", DATA / "demo_subject.asf", fps=30.0)
    scene = replace(walk, camera=frame_camera(walk, min_depth=2.6))
    room = room_around(scene)
    axes, origin = room_from_camera(scene.camera)
    roots = transform_points(scene.camera.camera_from_world, scene.poses[:, :3]) @ axes.T + origin
    assert room.back_wall >= roots[:, 2].max() + 1.0 - 1e-9 > Room().back_wall
    treadmill = on_treadmill(walk)
    assert room_around(replace(treadmill, camera=frame_camera(treadmill, min_depth=2.6))) == Room()

    def found(rendered_room):
        hits = []
        for depth, labels, _truth, _t in render_scene(scene, "kinect", rendered_room, seed=0):
            seg = segment_person(depth, scene.camera.intrinsics)
            body = labels > 0
            if body[:, :8].any() or body[:, -8:].any():
                continue  # partly out of view
            ok = seg.mask is not None and (seg.mask & body).sum() > 0.9 * max(seg.mask.sum(),
                                                                              body.sum())
            hits.append(bool(ok))
        return hits

    assert all(found(room))
    assert not all(found(Room()))


def test_a_performer_turning_round_keeps_their_sides(monkeypatch):
    """The bundled walk turned in place at 90 deg/s (three quarters of a turn in its 86
    frames): with the performer's back to the camera the forest's sides are a guess, and the
    limb sides from the last pose carry them (measured: 70 mm MPJPE, 84% within 10 cm; with the
    lower legs only, as when facing the camera, 161 mm and 59%; over the first 60 frames, half
    a turn, 62 and 70 mm: the way back round is where the sides are lost). Without the depth
    check, which restarts the lower-legs-only run as well (67 mm, and 67 with all limbs).
    With the depth term (`edgemocap.depth_term`): 13 mm, lower legs only 42 mm (15 and 48
    with the markers' solve run to convergence before its rounds); with the far-marker gate
    leaving out up to six markers (`EstimatorParams.marker_gate_max`), 13 and 18 mm: the gate
    now drops much of what the lower-legs-only run got wrong. "Lower legs only" here, though
    facing the camera the upper legs are relabelled too (`limb_sides.EVERY_FRAME`; with them
    and no other limb, 14 mm). With the solver weights of now (smoothness 8, prior 10), 7.8
    and 9.1 mm."""
    import edgemocap.limb_sides as limb_sides

    _without_depth_check(monkeypatch)
    monkeypatch.setattr(limb_sides, "EVERY_FRAME", limb_sides.LIMBS[:1])
    all_limbs, lower_legs_only = _shipped_and_patched(
        monkeypatch, limb_sides, "turned_away", lambda heading, params=None: False,
        max_frames=86, turn_deg_per_s=90.0)
    _assert_shipped_tracks_better("turning (patched: lower legs only)", all_limbs,
                                  lower_legs_only, max_mm=90, max_ratio=0.9)


def test_a_performer_starting_with_their_back_to_the_camera_is_found_facing_away(monkeypatch):
    """The bundled walk turned 180 deg from the first frame on (`start_heading_deg`): the
    forest labels a back as a mirrored front and at the first frame there is no last pose to
    correct it; the swapped markers' database match decides (measured, 30 frames: 32 mm MPJPE;
    with `init_mirror_ratio` 0 the whole walk is tracked facing the camera, 249 mm; with the
    depth term 16 and 251 mm; 18 and 255 with the markers' solve run to convergence before its
    rounds). Without the depth check, which rescues that run too (next
    test)."""
    import functools

    import edgemocap.pose_estimator as pose_estimator
    from edgemocap.body.scene import heading_of, prepare_motion
    from edgemocap.evaluation import turning

    scene = prepare_motion(DATA / "demo_walk.amc", DATA / "demo_subject.asf", max_frames=3)
    away = turning(scene, 0.0, start_deg=180.0)
    for q, q_away in zip(scene.poses, away.poses):
        turned = heading_of(scene.skeleton, q_away) - heading_of(scene.skeleton, q)
        assert abs(np.cos(turned) + 1) < 1e-6

    _without_depth_check(monkeypatch)
    checked, unchecked = _shipped_and_patched(
        monkeypatch, pose_estimator, "EstimatorParams",
        functools.partial(pose_estimator.EstimatorParams, init_mirror_ratio=0.0),
        max_frames=30, start_heading_deg=180.0)
    _assert_shipped_tracks_better("back to the camera (patched: no first-frame check)",
                                  checked, unchecked, max_mm=60, max_ratio=0.4)


def test_the_depth_check_finds_a_back_the_first_frame_missed(monkeypatch):
    """The walk from behind again, without the first-frame mirror check: the pose tracked
    facing the camera disagrees with the depth image and is restarted from the swapped
    markers (measured, 30 frames: 32 mm, as with the first-frame check; 249 mm without
    either)."""
    import functools

    import edgemocap.pose_estimator as pose_estimator

    monkeypatch.setattr(pose_estimator, "EstimatorParams", functools.partial(
        pose_estimator.EstimatorParams, init_mirror_ratio=0.0))
    walk = _walk(max_frames=30, start_heading_deg=180.0)
    assert walk["tracked_pct"] == 100
    assert walk["mpjpe_mm"] < 60


def test_plots_are_written_with_an_untracked_frame(tmp_path):
    """An untracked frame (all NaN) is a gap in the error-over-time line, not a warning."""
    import warnings

    pytest.importorskip("matplotlib")
    from edgemocap.evaluation import RunResult, save_plots

    angle_err = np.full((5, 30), 2.0)
    angle_err[2] = np.nan
    result = RunResult("02/02_01.amc", "all three terms", 5, 4, angle_err,
                       np.full((5, 23), 0.03), {"total": [5.0] * 5})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        paths = save_plots([result], tmp_path)
    assert [p.name for p in paths] == ["per_joint_angle_error.png", "angle_error_over_time.png"]
    assert all(p.stat().st_size > 1000 for p in paths)


def test_eval_command_runs_each_motion_with_several_noise_seeds_and_averages(tmp_path, capsys):
    """`edgemocap eval --seeds N`: each motion tracked N times with sensor-noise seeds 0..N-1
    (the renders differ), the table ending with each condition's mean over every run."""
    import json

    from edgemocap.cli import main
    from edgemocap.evaluation import mean_rows

    out = tmp_path / "eval"
    assert main(["eval", "--mocap", str(DATA), "--motions", "demo_walk.amc", "--frames", "4",
                 "--seeds", "2", "--experiment", "crossval", "-o", str(out)]) == 0
    rows = json.loads((out / "results.json").read_text())
    assert [r["motion"] for r in rows] == ["demo_walk.amc (noise seed 0)",
                                           "demo_walk.amc (noise seed 1)"]
    assert rows[0]["mpjpe_mm"] != rows[1]["mpjpe_mm"]  # two noise draws, not one run twice
    (mean,) = mean_rows(rows)
    assert mean["runs"] == 2 and mean["frames"] == 8
    assert mean["mpjpe_mm"] == pytest.approx((rows[0]["mpjpe_mm"] + rows[1]["mpjpe_mm"]) / 2)
    table = (out / "results.md").read_text()
    assert "| **mean of 2** | all three terms | 8 |" in table
    assert f"**{mean['mpjpe_mm']:.1f}**" in table
    assert main(["eval", "--mocap", str(DATA), "--motions", "demo_walk.amc", "--seeds", "0",
                 "-o", str(out)]) == 2
    assert "--seeds must be 1 or more" in capsys.readouterr().err
    oak = tmp_path / "oak"
    assert main(["eval", "--mocap", str(DATA), "--motions", "demo_walk.amc", "--frames", "4",
                 "--experiment", "crossval", "--camera", "oak-d", "-o", str(oak)]) == 0
    (row,) = json.loads((oak / "results.json").read_text())
    assert row["frames"] == 4 and row["mpjpe_mm"] != rows[0]["mpjpe_mm"]  # another camera


def test_eval_command_renders_random_builds_and_tracks_without_the_depth_term(tmp_path):
    """`--random-builds`: another performer's build than the body model's (so other depth and
    other errors), the same build for a motion and seed every time; `--no-depth-term`: the
    condition says so; `--markers-weight` / `--prior-weight` / `--smoothness-weight` /
    `--depth-weight` reach the solver (the shipped values track as without the flags, another
    value otherwise) and are named."""
    import json

    from edgemocap.cli import main
    from edgemocap.depth_term import DepthTermParams
    from edgemocap.solver import LAMBDA_MARKERS, LAMBDA_PRIOR, LAMBDA_SMOOTH

    def run(*flags):
        out = tmp_path / "_".join(flags or ("plain",))
        assert main(["eval", "--mocap", str(DATA), "--motions", "demo_walk.amc", "--frames",
                     "4", "--experiment", "crossval", "-o", str(out), *flags]) == 0
        (row,) = json.loads((out / "results.json").read_text())
        return row

    plain, built, built_again = run(), run("--random-builds"), run("--random-builds")
    assert built["mpjpe_mm"] != plain["mpjpe_mm"]
    assert built_again["mpjpe_mm"] == built["mpjpe_mm"]
    without = run("--no-depth-term")
    assert without["condition"] == "all three terms, no depth term"
    assert plain["condition"] == "all three terms"
    assert without["mpjpe_mm"] != plain["mpjpe_mm"]
    depth_weight = DepthTermParams().weight
    shipped = run("--markers-weight", f"{LAMBDA_MARKERS:g}", "--prior-weight", f"{LAMBDA_PRIOR:g}",
                  "--smoothness-weight", f"{LAMBDA_SMOOTH:g}", "--depth-weight",
                  f"{depth_weight:g}")
    assert shipped["condition"] == (f"all three terms, markers weight {LAMBDA_MARKERS:g}, "
                                    f"prior weight {LAMBDA_PRIOR:g}, smoothness weight "
                                    f"{LAMBDA_SMOOTH:g}, depth weight {depth_weight:g}")
    assert shipped["mpjpe_mm"] == plain["mpjpe_mm"]
    assert shipped["angle_err_deg"] == plain["angle_err_deg"]
    stronger = run("--prior-weight", f"{10 * LAMBDA_PRIOR:g}")
    assert stronger["condition"] == f"all three terms, prior weight {10 * LAMBDA_PRIOR:g}"
    assert stronger["angle_err_deg"] != plain["angle_err_deg"]
    for flag in ("--markers-weight", "--depth-weight"):  # each reaches its term
        assert run(flag, "0.01")["angle_err_deg"] != plain["angle_err_deg"], flag


def test_mean_rows_average_each_condition_over_its_runs():
    from edgemocap.evaluation import mean_rows

    def row(condition, mpjpe, frames=10):
        return {"motion": "m", "condition": condition, "frames": frames, "tracked_pct": 100.0,
                "angle_err_deg": mpjpe / 10, "mpjpe_mm": mpjpe, "map10_pct": 90.0,
                "total_ms": 5.0}

    means = mean_rows([row("a", 30), row("b", 50), row("a", 40, frames=20)])
    assert [m["condition"] for m in means] == ["a", "b"]
    assert means[0]["mpjpe_mm"] == 35 and means[0]["runs"] == 2 and means[0]["frames"] == 30
    assert means[0]["angle_err_deg"] == pytest.approx(3.5)
    assert means[1]["mpjpe_mm"] == 50 and means[1]["runs"] == 1
    untracked = {**row("a", float("nan")), "tracked_pct": 0.0, "map10_pct": 0.0}
    means = mean_rows([row("a", 30), untracked])
    assert means[0]["mpjpe_mm"] == 30 and means[0]["map10_pct"] == 45  # a miss in mAP only


def test_the_leg_swap_probe_frees_a_leg_locked_at_initialisation(monkeypatch):
    """Held-out dance 05_02, noise seed 0, 120 frames on a treadmill: at its first frame the
    left lower leg is nearly hidden and the forest gives the right one's pixels to the left,
    so the pose starts with its left lower leg on the right one, and the limb sides then
    relabel the pixels to fit it: 77-83 mm for all 120 frames, its depth disagreement (3 cm) under
    the check's threshold. The probe's restart with the lower legs swapped fits the depth
    better (2 cm) and replaces it within a few frames (measured 24 mm). That was with the
    depth term's 160 points, 2 rounds and weight 320 (`early_depth_term`), kept here for the
    case; the depth term shipped (`DepthTermParams`: denser, more rounds) frees the leg by
    itself (240 points: 23 mm without the probe; 18 with the smoothness weight 1, now 16),
    which the last run checks. (With the smoothness weight 8 the early term's case still holds:
    23 mm probed, 80 locked.)"""
    import functools

    from early_depth_term import sparse_depth_term
    from shared_data import CMU, require_shared

    from edgemocap import evaluation
    from edgemocap.depth_check import DepthCheckParams

    amc, asf = require_shared(CMU / "05" / "05_02.amc"), require_shared(CMU / "05" / "05.asf")

    shipped_options = evaluation.TrackerOptions

    def mpjpe_mm(**options):
        """The run with `options` over the shipped TrackerOptions."""
        monkeypatch.setattr(evaluation, "TrackerOptions",
                            functools.partial(shipped_options, **options))
        return run_motion(amc, asf, max_frames=120, seed=0, motion_name="05/05_02.amc"
                          ).summary()["mpjpe_mm"]

    sparse = sparse_depth_term(160)
    no_probe = DepthCheckParams(leg_swap_every=0)
    probed = mpjpe_mm(depth_term=sparse)
    locked = mpjpe_mm(depth_term=sparse, depth_check=no_probe)
    dense_unprobed = mpjpe_mm(depth_check=no_probe)
    print(f"05_02 seed 0, 160 depth points: {probed:.0f} mm with the leg-swap probe, "
          f"{locked:.0f} mm without; as shipped, without it: {dense_unprobed:.0f} mm")
    assert locked > 60
    assert probed < 40
    assert dense_unprobed < 40


def test_a_calibrated_build_tracks_a_heavy_performer_like_the_true_one():
    """`--build calibrated`: the performer (girth 1.3, a deeper torso) calibrated on a rendered
    T-pose first, the body model given the build from the radii. Measured: the default build
    kept (`fixed`) 26.0 mm, calibrated 8.4, true 4.5, with the depth points matched along the
    camera's rays (`depth_term`); before, 30.4 / 17.1 / 16.3 (and before the marker offsets
    for the build, 15.6 true). The sharper depth term makes the build matter more: calibration
    closes 82% of the gap from the default build to the true one (94% before)."""
    from edgemocap.body.model import BodyShape

    heavy = BodyShape(girth=1.3, torso_depth=1.1)
    default, calibrated, true = (_walk(shape=heavy, build=b)
                                 for b in ("fixed", "calibrated", "true"))
    print({s["condition"]: round(s["mpjpe_mm"], 1) for s in (default, calibrated, true)})
    assert calibrated["condition"] == "all three terms, calibrated build"
    assert "calibration failed" not in calibrated["motion"]
    assert calibrated["mpjpe_mm"] < 0.7 * default["mpjpe_mm"]
    assert calibrated["mpjpe_mm"] - true["mpjpe_mm"] < 0.3 * (default["mpjpe_mm"]
                                                              - true["mpjpe_mm"])


def test_a_heavy_performer_tracks_as_well_with_the_marker_offsets_of_the_build(monkeypatch):
    """The build given (`--build true`), the marker offsets for its girth
    (`markerset.default_marker_offsets`) against the plain table with the same build, over
    the whole walk (86 frames: 10.3 against 13.1 mm; over its first 40, where it was 1 mm or
    more with the smoothness weight 1, 11.8 against 12.0 with 8). With the floor contacts off
    both were lower, 7.6 against 8.4 mm; with the depth points matched along the camera's rays
    (`depth_term`) the depth term holds the body and the two tie, 3.89 and 3.89 mm: the
    offsets no longer gain on this walk, and must not cost."""
    from edgemocap import markerset
    from edgemocap.body.model import BodyShape

    heavy = BodyShape(girth=1.3, torso_depth=1.1)
    table = markerset.default_marker_offsets
    shipped, plain = _shipped_and_patched(
        monkeypatch, markerset, "default_marker_offsets",
        lambda tpose=False, girth=None: table(tpose), shape=heavy, build="true", max_frames=90)
    print(f"heavy walk, true build: {shipped['mpjpe_mm']:.1f} mm with the build's offsets, "
          f"{plain['mpjpe_mm']:.1f} with the table")
    assert shipped["mpjpe_mm"] < 1.02 * plain["mpjpe_mm"]


def test_a_heavy_performer_tracks_better_with_the_build_estimated_while_tracking():
    """No calibration: the girth measured on the first frames facing the camera
    (`edgemocap.build_estimate`, the default) against the body model's build kept."""
    from edgemocap.body.model import BodyShape

    heavy = BodyShape(girth=1.3, torso_depth=1.1)
    estimated, fixed = (_walk(shape=heavy, build=b, max_frames=86) for b in ("default", "fixed"))
    assert fixed["condition"] == "all three terms, fixed build"
    print(f"heavy walk: {estimated['mpjpe_mm']:.1f} mm with the build estimated, "
          f"{fixed['mpjpe_mm']:.1f} with the default kept")
    assert estimated["mpjpe_mm"] < fixed["mpjpe_mm"] - 2.0


def test_frames_with_part_of_the_performer_outside_the_image_are_also_scored_apart():
    """mAP@10cm counts every frame (an untracked one is a miss); the frames where the whole
    true body is in the image are scored apart too (walking in at the edge)."""
    from edgemocap.evaluation import RunResult, markdown_table, wholly_in_view
    from edgemocap.frames import CameraIntrinsics
    from edgemocap.skeleton.joints import JOINT_NAMES

    intr = CameraIntrinsics.kinect_default()
    joints = {n: np.array([0.1 * (i % 5 - 2), 0.05 * i - 0.5, 2.5])
              for i, n in enumerate(JOINT_NAMES)}
    assert wholly_in_view(joints, intr)
    off_side = dict(joints, lhand=np.array([2.0, 0.0, 2.5]))  # u = 420 px right of the centre
    behind = dict(joints, head=np.array([0.0, 0.0, -0.1]))
    assert not wholly_in_view(off_side, intr) and not wholly_in_view(behind, intr)

    joint_err = np.full((4, 23), 0.03)
    joint_err[0] = np.nan  # frame 0 untracked, frame 1 off by 20 cm: both outside the image
    joint_err[1] = 0.20
    result = RunResult("m", "all three terms", 4, 3, np.full((4, 30), 1.0), joint_err,
                       {"total": [5.0] * 4}, np.array([False, False, True, True]))
    s = result.summary()
    assert s["map10_pct"] == 50.0 and s["map10_in_view_pct"] == 100.0 and s["in_view_pct"] == 50.0
    assert "wholly in the image on 50.0% of the frames" in markdown_table([s])
    whole = RunResult("m", "all three terms", 4, 3, np.full((4, 30), 1.0), joint_err,
                      {"total": [5.0] * 4}).summary()  # no view flags: every frame in view
    assert whole["map10_in_view_pct"] == whole["map10_pct"] == 50.0
    assert "wholly in the image" not in markdown_table([whole])


def test_eval_per_frame_records_and_per_dof_errors_add_up_to_the_run(tmp_path):
    """`edgemocap eval --per-frame` writes one line per frame, whose MPJPE values average to
    the run's; results.json's per-DoF angle errors average to its angle error."""
    import json

    from edgemocap.cli import main

    out = tmp_path / "eval"
    assert main(["eval", "--mocap", str(DATA), "--motions", "demo_walk.amc", "--frames", "5",
                 "--experiment", "crossval", "--per-frame", "-o", str(out)]) == 0
    (row,) = json.loads((out / "results.json").read_text())
    frames = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert [f["frame"] for f in frames] == list(range(5))
    assert {f["state"] for f in frames} <= {"init", "ok", "lost", "no_person"}
    tracked = [f for f in frames if f["mpjpe_mm"] is not None]
    assert len(tracked) == round(row["tracked_pct"] * 5 / 100) >= 4
    assert all(f["state"] in ("init", "ok") and f["in_view"] for f in tracked)
    assert np.mean([f["mpjpe_mm"] for f in tracked]) == pytest.approx(row["mpjpe_mm"], abs=0.1)
    assert all(f["worst_joint_mm"] >= f["mpjpe_mm"] for f in tracked)
    dofs = row["dof_angle_err_deg"]
    assert len(dofs) == 30 and "lfemur.rx" in dofs
    assert np.mean(list(dofs.values())) == pytest.approx(row["angle_err_deg"], abs=1e-3)


def test_the_poses_are_scored_as_written_a_frame_late_or_as_tracked():
    """`run_motion` scores what the product writes (`edgemocap.lookahead`, one frame late,
    averaged with the neighbours) unless lookahead=0; the same frames either way, the first
    and last poses untouched, the averaged ones nearer the truth on the walk."""
    amc, asf = DATA / "demo_walk.amc", DATA / "demo_subject.asf"
    runs = {la: run_motion(amc, asf, max_frames=30, motion_name="02/02_01.amc", lookahead=la)
            for la in (1, 0)}
    written, tracked = runs[1], runs[0]
    assert tracked.condition == "all three terms, no look-ahead"
    assert written.condition == "all three terms"
    assert written.frames == tracked.frames == 30 and written.tracked == tracked.tracked == 30
    assert np.array_equal(written.angle_err_deg[[0, -1]], tracked.angle_err_deg[[0, -1]])
    assert not np.allclose(written.angle_err_deg[1:-1], tracked.angle_err_deg[1:-1])
    assert np.nanmean(written.angle_err_deg) < np.nanmean(tracked.angle_err_deg)
