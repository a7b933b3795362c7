#!/usr/bin/env python3
"""Forest and marker accuracy on renders of held-out motions with unseen body shapes.

Per-pixel part accuracy (argmax vs. the rendered label, over the person's classified pixels),
marker error (distance from each marker to the same part's centre on the true body: the
volume-weighted centroid of the part's body-model primitives, camera frame; the distance to
the solver's anchor point is printed too), the share of markers nearer the mirrored part
(left/right swaps) and missing rate where the part is visible (>= 150 labelled pixels),
overall and by view: the performer facing the camera (within 45 deg), side-on, or from behind
(over 135 deg), from the true pelvis heading, with the pixel accuracy also counted with either
side right ("either side": a left part taken for its right twin counts): in depth front and
back look alike, so side-on and behind is where the forest's left and right fail.
The labels are the tracker's (forest, then `smooth_probabilities`); --no-smooth gives the
forest's own; --tracked those of a tracked stream (then also `limb_sides` and
`limb_segments`).
Usage: python tools/eval_forest.py [--forest F] [--frames N] [--mocap DIR] [--tpose]
       [--motions heldout|tuning] [--no-smooth] [--cut-legs] [--at-edge]
       [--tracked [--no-limb-sides] [--no-limb-segments]]
       [--true-labels [--no-votes]]
       [--camera kinect|xtion|oak-d|oak-d-lite] [--noise kinect|stereo|...]
"""

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from edgemocap.body.model import BodyShape
from edgemocap.body.render import Camera
from edgemocap.body.scene import cut_body, heading_of, prepare_motion, render_scene, scene_body
from edgemocap.cli.options import add_render_camera_arguments
from edgemocap.evaluation import frame_camera, on_treadmill, room_around
from edgemocap.frames import BODY_PARTS, CameraIntrinsics, DepthFrame
from edgemocap.heldout import HELD_OUT_MOTIONS, TUNING_MOTIONS
from edgemocap.markers import find_markers
from edgemocap.markerset import MIRRORED, anchor_points
from edgemocap.skeleton.joints import transform_points
from edgemocap.skeleton.kinematics import PointKinematics
from edgemocap.tracker import Tracker, TrackerOptions

VIEWS = ("facing (< 45 deg)", "side-on (45-135)", "from behind (> 135)")
SHAPES = [BodyShape(girth=0.85, height_scale=0.95), BodyShape(girth=1.3, torso_depth=1.1),
          BodyShape(girth=1.05, height_scale=1.08)]


def view_of(scene, pose) -> int:
    """0 facing the camera, 1 side-on, 2 from behind (`VIEWS`): the angle between the pelvis'
    forward direction and the direction to the camera, on the floor."""
    h = heading_of(scene.skeleton, pose)
    forward = np.array([np.sin(h), 0.0, np.cos(h)])
    world_from_camera = np.linalg.inv(scene.camera.camera_from_world)
    to_camera = world_from_camera[:3, 3] - pose[:3]
    cos = (forward[[0, 2]] @ to_camera[[0, 2]]) / max(np.linalg.norm(to_camera[[0, 2]]), 1e-9)
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return 0 if angle < 45 else (1 if angle <= 135 else 2)


# --at-edge: the performer's mean root this far outside the image edge at its depth (negative:
# inside), motion by motion, alternately at the left and the right edge
EDGE_OFFSETS_M = (-0.25, -0.1, 0.05)


def camera_at_edge(scene, m_i: int) -> Camera:
    """The scene's camera moved along its own x axis so the image's left (even m_i) or right
    edge cuts the performer: their mean root `EDGE_OFFSETS_M[m_i % 3]` outside the edge."""
    camera = scene.camera
    roots = transform_points(camera.camera_from_world, scene.poses[:, :3])
    x0, z0 = roots[:, 0].mean(), roots[:, 2].mean()
    intr = camera.intrinsics
    side = -1.0 if m_i % 2 == 0 else 1.0
    edge_x = side * z0 * (intr.width / 2) / intr.fx
    target_x = edge_x + side * EDGE_OFFSETS_M[m_i % len(EDGE_OFFSETS_M)]
    world_from_camera = camera.world_from_camera.copy()
    world_from_camera[:3, 3] += (x0 - target_x) * world_from_camera[:3, 0]
    return Camera(intr, world_from_camera)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--forest", default=None)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--mocap", default=str(Path(__file__).resolve().parents[2] / "shared/mocap"))
    ap.add_argument("--tpose", action="store_true", help="evaluate on T-pose frames only")
    ap.add_argument("--motions", choices=("heldout", "tuning"), default="heldout",
                    help="the held-out motions (reported) or the tuning ones (for choosing)")
    ap.add_argument("--cut-legs", action="store_true",
                    help="after each motion's first frame, blank everything below mid-thigh "
                         "and the floor (a performer close to the camera); that frame's floor "
                         "is the only one the tracker sees")
    ap.add_argument("--at-edge", action="store_true",
                    help="each motion on a treadmill, the camera moved sideways so the image's "
                         "left or right edge cuts the performer (`camera_at_edge`: someone "
                         "half in view)")
    ap.add_argument("--no-smooth", action="store_true",
                    help="the forest's own labels (TrackerOptions.smooth_labels off)")
    ap.add_argument("--tracked", action="store_true",
                    help="track each motion (30 fps, its own skeleton, left out of the pose "
                         "database) and score the labels and markers as tracking leaves them "
                         "(with the limb sides from the previous pose); default: the image "
                         "stages alone, 10 fps")
    ap.add_argument("--no-limb-sides", action="store_true",
                    help="with --tracked: without the limb sides (TrackerOptions.limb_sides off)")
    ap.add_argument("--no-limb-segments", action="store_true",
                    help="with --tracked: without the limb segments (TrackerOptions."
                         "limb_segments off)")
    ap.add_argument("--true-labels", action="store_true",
                    help="markers from the rendered labels (one-hot, same pixels, same "
                         "mean-shift, the forest's votes where the pixel's trees vote for its "
                         "true part) instead of the forest's labels: the marker error a "
                         "perfect labelling would leave")
    ap.add_argument("--no-votes", action="store_true",
                    help="with --true-labels: surface modes pushed back, without votes")
    add_render_camera_arguments(ap)
    args = ap.parse_args(argv)
    options = TrackerOptions(smooth_labels=not args.no_smooth, limb_sides=not args.no_limb_sides,
                             limb_segments=not args.no_limb_segments)
    tracker = Tracker.load(forest_path=args.forest, options=options)
    tracker.warmup()
    correct = total = 0
    conf = np.zeros((15, 15), np.int64)
    marker_err, anchor_err, missing, visible = [], [], np.zeros(15), np.zeros(15)
    hidden, phantom = np.zeros(15), np.zeros(15)  # parts with no pixel in view; found anyway
    part_err = [[] for _ in BODY_PARTS]
    mirror = MIRRORED
    swapped = np.zeros(15)
    by_view = [{"frames": 0, "correct": 0, "either_side": 0, "total": 0, "err": []}
               for _ in VIEWS]
    side_free = np.minimum(np.arange(15), mirror)  # a left/right part and its mirror alike
    motions = HELD_OUT_MOTIONS if args.motions == "heldout" else TUNING_MOTIONS
    for m_i, rel in enumerate(motions):
        amc = Path(args.mocap) / rel
        asf = sorted(amc.parent.glob("*.asf"))[0]
        shape = SHAPES[m_i % len(SHAPES)]
        n_t = args.frames if args.tpose else 0
        scene = prepare_motion(amc, asf, fps=30.0 if args.tracked else 10.0, shape=shape,
                               tpose_frames=n_t, max_frames=args.frames)
        if args.at_edge:
            scene = on_treadmill(scene)
        scene = replace(scene, camera=frame_camera(scene,
                                                   intrinsics=CameraIntrinsics.preset(args.camera)))
        if args.at_edge:
            scene = replace(scene, camera=camera_at_edge(scene, m_i))
        if args.tracked:
            tracker = Tracker.load(forest_path=args.forest, skeleton=scene.skeleton,
                                   options=replace(options, exclude_motions=(rel,)))
        kin = PointKinematics(scene.skeleton, anchor_points(scene.skeleton))
        body = scene_body(scene)
        tracker.reset()
        previous_true = None
        for i, (depth, labels, _truth, t) in enumerate(render_scene(scene, args.noise,
                                                                   room=room_around(scene),
                                                                   seed=m_i + 100)):
            if args.cut_legs and i > 0:
                depth, labels = cut_body(depth, labels, 0.55, 0.5)  # cut at mid-thigh
            frame = DepthFrame(depth, scene.camera.intrinsics, i, t)
            if args.tracked:
                tracker.process(frame)
                obs = tracker.last_observation
            else:
                obs = tracker.observe(frame)
            if obs.parts is None or (args.cut_legs and i == 0):
                continue
            p = obs.parts
            lab = labels[p.rows, p.cols].astype(int)
            on_body = lab > 0
            pred = np.argmax(p.probs, axis=1) + 1
            mk = obs.markers_camera
            if args.true_labels:
                one_hot = np.zeros_like(p.probs)
                one_hot[np.flatnonzero(on_body), lab[on_body] - 1] = 1.0
                mk = find_markers(p.rows, p.cols, one_hot, depth, scene.camera.intrinsics,
                                  p.stride, previous_true,
                                  floor_in_view=obs.segmentation.floor_plane is not None,
                                  votes=None if args.no_votes else p.votes)
                previous_true = mk
            right = int(np.sum(pred[on_body] == lab[on_body]))
            correct += right
            total += int(on_body.sum())
            np.add.at(conf, (lab[on_body] - 1, pred[on_body] - 1), 1)
            anchors = transform_points(scene.camera.camera_from_world,
                                       kin.positions(scene.poses[i]))
            centres = transform_points(scene.camera.camera_from_world,
                                       body.primitives(scene.poses[i]).part_centres())
            counts = np.bincount(labels.ravel(), minlength=16)[1:]
            vis = counts >= 150
            visible += vis
            missing += vis & ~mk.present
            hidden += counts == 0
            phantom += (counts == 0) & mk.present
            ok = vis & mk.present
            err_i = np.linalg.norm(mk.positions - centres, axis=1)
            anchor_err.append(np.linalg.norm(mk.positions - anchors, axis=1)[ok])
            # a left/right swap: the marker sits nearer the mirrored part's centre
            err_mirror = np.linalg.norm(mk.positions - centres[mirror], axis=1)
            swapped += ok & (mirror != np.arange(15)) & (err_mirror < 0.5 * err_i)
            marker_err.append(err_i[ok])
            view = by_view[view_of(scene, scene.poses[i])]
            view["frames"] += 1
            view["correct"] += right
            view["either_side"] += int(np.sum(side_free[pred[on_body] - 1]
                                              == side_free[lab[on_body] - 1]))
            view["total"] += int(on_body.sum())
            view["err"].append(err_i[ok])
            for j in np.flatnonzero(ok):
                part_err[j].append(err_i[j])
    err = np.concatenate(marker_err)
    err_anchor = np.concatenate(anchor_err)
    print(f"{args.motions} motions, {'T-pose' if args.tpose else 'motion'} frames"
          + (", markers from the rendered labels" + (" without votes" if args.no_votes else "")
             + " (pixel figures: the forest's)" if args.true_labels else ""))
    print(f"per-pixel accuracy {100 * correct / max(total, 1):.1f}% over {total} pixels")
    print(f"marker error (to the part centre) median {100 * np.median(err):.1f} cm, 90th pct "
          f"{100 * np.percentile(err, 90):.1f} cm; missing where visible "
          f"{100 * missing.sum() / max(visible.sum(), 1):.1f}%; reported where out of view "
          f"(no labelled pixel) {100 * phantom.sum() / max(hidden.sum(), 1):.1f}% of "
          f"{int(hidden.sum())}")
    print(f"marker to the solver's anchor point: median {100 * np.median(err_anchor):.1f} cm, "
          f"90th pct {100 * np.percentile(err_anchor, 90):.1f} cm")
    print(f"by view: {'view':20s} {'frames':>6s} {'pixel %':>7s} {'either side %':>13s} "
          f"{'median cm':>9s} {'p90 cm':>6s}")
    for name, view in zip(VIEWS, by_view):
        if view["frames"]:
            e = np.concatenate(view["err"])
            n = max(view["total"], 1)
            print(f"         {name:20s} {view['frames']:6d} {100 * view['correct'] / n:7.1f} "
                  f"{100 * view['either_side'] / n:13.1f} {100 * np.median(e):9.1f} "
                  f"{100 * np.percentile(e, 90):6.1f}")
    per_part = conf.diagonal() / np.maximum(conf.sum(axis=1), 1)
    print("per part:", " ".join(f"{n}={100 * a:.0f}" for n, a in zip(BODY_PARTS, per_part)))
    rates = conf / np.maximum(conf.sum(axis=1, keepdims=True), 1)
    print("most confused as:", "; ".join(
        f"{BODY_PARTS[j]}: " + ", ".join(f"{BODY_PARTS[c]} {100 * rates[j, c]:.0f}%"
                                         for c in np.argsort(-rates[j])[1:3])
        for j in range(15)))
    print(f"{'part':12s} {'pixel %':>7s} {'median cm':>9s} {'p90 cm':>7s} {'missing %':>9s} {'L/R swap %':>10s}")
    for j, name in enumerate(BODY_PARTS):
        e = np.array(part_err[j]) if part_err[j] else np.full(1, np.nan)
        n_ok = max(visible[j] - missing[j], 1)
        print(f"{name:12s} {100 * per_part[j]:7.1f} {100 * np.median(e):9.1f} {100 * np.percentile(e, 90):7.1f} "
              f"{100 * missing[j] / max(visible[j], 1):9.1f} {100 * swapped[j] / n_ok:10.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
