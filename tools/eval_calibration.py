#!/usr/bin/env python3
"""Calibration accuracy and its effect on tracking (issue: actor calibration).

Synthetic performers from 150 to 195 cm, thin to heavy (not in forest training: random shapes
are drawn per training view, these are fixed new ones): a 12-frame T-pose, then a held-out
motion. Calibrate on the T-pose, then track the motion with the true skeleton, the calibrated
one with the build from its radii and the marker offsets for its girth (as `edgemocap track
--actor`), the standard one, and the calibrated one with the body model's default build and
the plain offset table (`--true-build`: also with the true build and its offsets); print a
Markdown table. No run estimates the build while tracking (`edgemocap.build_estimate`).
Usage: python tools/eval_calibration.py [--motion cmu/135/135_04.amc] [--frames 60] [--tuning]
       [--random-builds N] [--true-build] [--camera kinect|xtion|oak-d|oak-d-lite]
       [--noise kinect|stereo|...]
"""

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from edgemocap.body.model import BodyShape
from edgemocap.body.scene import prepare_motion, render_scene
from edgemocap.calibration.capture import calibrate
from edgemocap.calibration.fit import standing_height
from edgemocap.cli.options import add_render_camera_arguments
from edgemocap.evaluation import frame_camera, tpose_facing_the_camera
from edgemocap.frames import CameraIntrinsics, DepthFrame
from edgemocap.skeleton.joints import JOINT_NAMES
from edgemocap.skeleton.standard import standard_skeleton
from edgemocap.tracker import Tracker, TrackerOptions

# every bone the fit sets (left side; the fit is symmetric), hands and toes included
BONES = ("lhipjoint", "lfemur", "ltibia", "lfoot", "ltoes", "lowerback", "upperback", "thorax",
         "lowerneck", "upperneck", "head", "lclavicle", "lhumerus", "lradius", "lwrist", "lhand")
# (target height m, girth): the subject-02 skeleton is scaled to the height
PERFORMERS = ((1.50, 0.8), (1.62, 1.0), (1.75, 1.4), (1.82, 0.85), (1.95, 1.2))
# for choosing calibration settings, so the reported performers stay unseen: other builds, a
# motion of the forest's training set
TUNING_PERFORMERS = ((1.55, 1.15), (1.68, 0.9), (1.78, 1.25), (1.90, 0.95))
TUNING_MOTION = "cmu/135/135_07.amc"


def track(frames, skeleton, offsets, intrinsics, motion, truth_frames, body_shape=None):
    from edgemocap.forest.model import load_forest
    from edgemocap.posedb import load_pose_database
    from edgemocap.tracker import default_forest_path

    # the build as given: not estimated while tracking (`edgemocap.build_estimate`), so the
    # columns without a build keep the body model's default
    options = TrackerOptions(exclude_motions=(motion,)).with_build_kept()
    tracker = Tracker(skeleton, load_forest(default_forest_path()), load_pose_database(),
                      offsets, options, body_shape=body_shape)
    errors = []
    for i, (depth, t) in enumerate(frames):
        r = tracker.process(DepthFrame(depth, intrinsics, i, t))
        if r.ok:
            errors.append([np.linalg.norm(np.subtract(r.joints[n], truth_frames[i]["joints"][n]))
                           for n in JOINT_NAMES])
    return 1000 * float(np.mean(errors)) if errors else float("nan"), len(errors)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--mocap", default=str(Path(__file__).resolve().parents[2] / "shared/mocap"))
    ap.add_argument("--motion", default="cmu/135/135_04.amc")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--default-offsets", action="store_true",
                    help="also track with the calibrated lengths and the default marker offsets")
    ap.add_argument("--tuning", action="store_true",
                    help="the tuning performers and motion (for choosing settings)")
    ap.add_argument("--random-builds", type=int, default=0, metavar="N",
                    help="N performers of random build (BodyShape.random: girth, torso depth, "
                         "limb girth, head, height; seeds 100.. or 200.. with --tuning) instead")
    ap.add_argument("--true-build", action="store_true",
                    help="also track with the calibrated skeleton and the performer's true build")
    add_render_camera_arguments(ap)
    args = ap.parse_args(argv)
    from edgemocap.markerset import default_marker_offsets

    performers = TUNING_PERFORMERS if args.tuning else PERFORMERS
    if args.tuning:
        args.motion = TUNING_MOTION
    if args.random_builds:
        first = 200 if args.tuning else 100
        performers = [(None, BodyShape.random(np.random.default_rng(first + i)))
                      for i in range(args.random_builds)]
    amc = Path(args.mocap) / args.motion
    asf = sorted(amc.parent.glob("*.asf"))[0]
    base_tracker = Tracker.load()
    base_tracker.warmup()
    rows = []
    for target, girth in performers:
        if target is None:  # a random build
            shape, girth = girth, girth.girth
        else:
            probe = prepare_motion(amc, asf, max_frames=1)
            scale = target / standing_height(probe.skeleton)
            shape = BodyShape(height_scale=scale, girth=girth)
        scene = prepare_motion(amc, asf, distance=3.0, fps=30.0, tpose_frames=12,
                               max_frames=12 + args.frames, shape=shape)
        scene = replace(scene, camera=frame_camera(scene, min_depth=2.6,
                                                   intrinsics=CameraIntrinsics.preset(args.camera)))
        scene = tpose_facing_the_camera(scene)
        rendered = list(render_scene(scene, args.noise, seed=11))
        intr = scene.camera.intrinsics
        tpose = [DepthFrame(d, intr, i, t) for i, (d, _, _, t) in enumerate(rendered[:12])]
        truth = scene.skeleton
        try:
            fit = calibrate(tpose, base_tracker, log=lambda _m: None)
        except Exception as exc:  # report, keep going
            print(f"{standing_height(scene.skeleton):.2f} m: calibration failed: {exc}")
            continue
        signed = np.array([fit.skeleton.lengths[truth.index(b)] - truth.lengths[truth.index(b)]
                           for b in BONES])
        err = np.abs(signed)
        print(f"{standing_height(truth):.2f} m girth {girth:.2f}: bone length error (cm, "
              "fitted - true) "
              + " ".join(f"{b}={100 * e:+.1f}" for b, e in zip(BONES, signed)), flush=True)
        motion = [(d, t) for d, _, _, t in rendered[12:]]
        truths = [tr for _, _, tr, _ in rendered[12:]]
        mp_true, _ = track(motion, truth, default_marker_offsets(), intr, args.motion, truths)
        # without the build: the default build and the plain table (the actor's offsets are
        # the table for its girth)
        mp_cal, _ = track(motion, fit.skeleton, default_marker_offsets(), intr, args.motion,
                          truths)
        mp_std, _ = track(motion, standard_skeleton(), default_marker_offsets(), intr,
                          args.motion, truths)
        build = fit.actor.body_shape(fit.skeleton)
        mp_build, _ = track(motion, fit.skeleton, fit.actor.marker_offsets, intr, args.motion,
                            truths, build)
        found = ("none (no torso radius: the default)" if build is None else
                 f"girth {build.girth:.2f}, torso depth {build.torso_depth:.2f}, limb girth "
                 f"{build.limb_girth:.2f}")
        print(f"  true build: girth {shape.girth:.2f}, torso depth {shape.torso_depth:.2f}, limb "
              f"girth {shape.limb_girth:.2f}; from the radii: {found}", flush=True)
        if args.true_build:
            true_build = replace(shape, height_scale=1.0)
            mp_oracle, _ = track(motion, fit.skeleton,
                                 default_marker_offsets(girth=true_build.girth), intr,
                                 args.motion, truths, true_build)
            print(f"  calibrated skeleton with the true build: MPJPE {mp_oracle:.1f} mm")
        if args.default_offsets:
            mp_def, _ = track(motion, fit.skeleton, default_marker_offsets(), intr, args.motion, truths)
            print(f"  calibrated lengths with the default marker offsets: MPJPE {mp_def:.0f} mm")
        rows.append((100 * standing_height(truth), girth,
                     100 * (fit.actor.height_m - standing_height(truth)),
                     100 * err.mean(), 100 * err.max(), BONES[int(err.argmax())], mp_true, mp_cal,
                     mp_std, mp_build))
    print("\n| performer standing height (cm) | girth | height error (cm) | mean bone error (cm) | "
          "worst bone (cm) | MPJPE true skeleton (mm) | MPJPE calibrated (mm) | "
          "MPJPE standard (mm) | MPJPE calibrated, without the build (mm) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for h, g, dh, me, mx, mb, a, b, c, d in rows:
        print(f"| {h:.0f} | {g:.2f} | {dh:+.1f} | {me:.1f} | {mx:.1f} ({mb}) | {a:.1f} | {d:.1f} "
              f"| {c:.1f} | {b:.1f} |")
    if rows:
        means = np.nanmean(np.array([r[6:] for r in rows], dtype=float), axis=0)
        print(f"| mean | | | | | {means[0]:.1f} | {means[3]:.1f} | {means[2]:.1f} | "
              f"{means[1]:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
