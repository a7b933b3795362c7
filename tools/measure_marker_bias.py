#!/usr/bin/env python3
"""Measure where the mean-shift markers land relative to the part anchors, in the anchor
bone's frame, on synthetic renders (training motions, random performers and views).

The median offset per part is the default marker offset v0 (edgemocap/data/marker_bias.json):
the tracker uses it when no actor file is given and calibration pulls v towards it (`--tpose`:
T-poses labelled as calibration labels them, with the T-pose forest when it is installed).
Usage: python tools/measure_marker_bias.py [--views N] [-o FILE]
"""

import argparse
import json
import sys
from importlib import resources
from pathlib import Path

import numpy as np

from edgemocap.body.model import BodyModel, BodyShape
from edgemocap.body.render import Camera, Renderer, Room
from edgemocap.body.sensor import SensorModel
from edgemocap.forest.views import ViewRanges, random_performer, tpose
from edgemocap.frames import BODY_PARTS, CameraIntrinsics, DepthFrame
from edgemocap.heldout import HELD_OUT_MOTIONS
from edgemocap.markerset import anchor_points
from edgemocap.posedb import apply_heading, load_pose_database
from edgemocap.skeleton.kinematics import PointKinematics, forward_kinematics
from edgemocap.skeleton.standard import standard_skeleton
from edgemocap.tracker import Tracker


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=400)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--tpose", action="store_true",
                    help="T-poses only (for calibration: data/marker_bias_tpose.json)")
    ap.add_argument("-o", "--output",
                    default=str(Path(str(resources.files("edgemocap") / "data")) /
                                "marker_bias.json"))
    args = ap.parse_args(argv)
    if args.tpose and args.output.endswith("marker_bias.json"):
        args.output = args.output.replace("marker_bias.json", "marker_bias_tpose.json")
    rng = np.random.default_rng(args.seed)
    db = load_pose_database()
    names = np.asarray(db.motions)[db.motion_id]
    allowed = np.flatnonzero(~np.isin(names, HELD_OUT_MOTIONS))
    tracker = Tracker.load()
    tracker.warmup()
    intr = CameraIntrinsics.kinect_default()
    sensor = SensorModel.kinect(seed=args.seed)
    base = standard_skeleton()
    offsets = [[] for _ in BODY_PARTS]
    renderer = None
    for view in range(args.views):
        skel = random_performer(base, rng, ViewRanges())
        body = BodyModel(skel, BodyShape(girth=float(rng.uniform(0.85, 1.3))))
        if args.tpose:  # calibration: facing the camera, as the instructions ask
            q = apply_heading(tpose(rng), rng.uniform(-0.3, 0.3), np.zeros(2))[0]
        else:
            q = tpose(rng) if view % 5 == 0 else db.poses[rng.choice(allowed)].astype(float)
            q = apply_heading(q, rng.uniform(-1.0, 1.0), np.zeros(2))[0]
        q[1] -= body.primitives(q).lowest_point()
        distance = rng.uniform(2.5, 3.5) if args.tpose else rng.uniform(2.2, 3.6)
        cam = Camera.looking_at(distance, rng.uniform(0.8, 1.3), 0.0, 0.0, (0, 0, 0), intr)
        if renderer is None:
            renderer = Renderer(cam, Room())
        else:
            renderer.set_camera(cam)
        depth, _ = renderer.render(body.primitives(q))
        depth = sensor.apply(depth, rng)
        tracker.reset()
        frame = DepthFrame(depth, intr, 0, 0.0)
        obs = tracker.observe(frame)
        if obs.markers_camera is None:
            continue
        if args.tpose and tracker.tpose_forest is not None:  # calibration labels T-poses so
            obs = tracker.relabel(frame, obs, tracker.tpose_forest)
        points = anchor_points(skel)
        anchors = PointKinematics(skel, points).positions(q)
        rot = forward_kinematics(skel, q).bone_rotation
        cw = cam.camera_from_world
        mk = obs.markers_camera
        for i in np.flatnonzero(mk.present):
            world = cw[:3, :3].T @ (mk.positions[i] - cw[:3, 3])
            offsets[i].append(rot[points.bone[i]].T @ (world - anchors[i]))
    bias = np.array([np.median(o, axis=0) if len(o) else np.zeros(3) for o in offsets])
    spread = np.array([np.median(np.abs(np.asarray(o) - b), axis=0) if len(o) else np.zeros(3)
                       for o, b in zip(offsets, bias)])
    for name, b, s, o in zip(BODY_PARTS, bias, spread, offsets):
        print(f"{name:12s} bias {100 * b.round(3)} cm  (median abs deviation "
              f"{100 * s.round(3)} cm, n={len(o)})")
    out = {"format": "edgemocap-marker-bias", "version": 1,
           "note": "median marker - anchor in the anchor bone's rest frame, metres",
           "views": args.views, "seed": args.seed,
           "offsets_m": {n: [round(float(v), 4) for v in b] for n, b in zip(BODY_PARTS, bias)}}
    Path(args.output).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
