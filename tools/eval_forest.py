#!/usr/bin/env python3
"""Forest and marker accuracy on renders of held-out motions with unseen body shapes.

Per-pixel part accuracy (argmax vs. the rendered label, over the person's classified pixels),
marker error (distance from each marker to the same part's anchor on the true body, camera
frame) and missing rate where the part is visible (>= 150 labelled pixels).
Usage: python tools/eval_forest.py [--forest F] [--frames N] [--mocap DIR] [--tpose]
"""

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from edgemocap.body.model import BodyShape
from edgemocap.body.scene import prepare_motion, render_scene
from edgemocap.evaluation import frame_camera
from edgemocap.frames import BODY_PARTS, DepthFrame
from edgemocap.heldout import HELD_OUT_MOTIONS
from edgemocap.markerset import anchor_points
from edgemocap.skeleton.joints import transform_points
from edgemocap.skeleton.kinematics import PointKinematics
from edgemocap.tracker import Tracker

SHAPES = [BodyShape(girth=0.85, height_scale=0.95), BodyShape(girth=1.3, torso_depth=1.1),
          BodyShape(girth=1.05, height_scale=1.08)]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--forest", default=None)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--mocap", default=str(Path(__file__).resolve().parents[2] / "shared/mocap"))
    ap.add_argument("--tpose", action="store_true", help="evaluate on T-pose frames only")
    args = ap.parse_args(argv)
    tracker = Tracker.load(forest_path=args.forest)
    tracker.warmup()
    correct = total = 0
    conf = np.zeros((15, 15), np.int64)
    marker_err, missing, visible = [], np.zeros(15), np.zeros(15)
    for m_i, rel in enumerate(HELD_OUT_MOTIONS):
        amc = Path(args.mocap) / rel
        asf = sorted(amc.parent.glob("*.asf"))[0]
        shape = SHAPES[m_i % len(SHAPES)]
        n_t = args.frames if args.tpose else 0
        scene = prepare_motion(amc, asf, fps=10.0, shape=shape, tpose_frames=n_t,
                               max_frames=args.frames)
        scene = replace(scene, camera=frame_camera(scene))
        kin = PointKinematics(scene.skeleton, anchor_points(scene.skeleton))
        tracker.reset()
        for i, (depth, labels, _truth, t) in enumerate(render_scene(scene, seed=m_i + 100)):
            obs = tracker.observe(DepthFrame(depth, scene.camera.intrinsics, i, t))
            if obs.parts is None:
                continue
            p = obs.parts
            lab = labels[p.rows, p.cols].astype(int)
            on_body = lab > 0
            pred = np.argmax(p.probs, axis=1) + 1
            correct += int(np.sum(pred[on_body] == lab[on_body]))
            total += int(on_body.sum())
            np.add.at(conf, (lab[on_body] - 1, pred[on_body] - 1), 1)
            anchors = transform_points(scene.camera.camera_from_world,
                                       kin.positions(scene.poses[i]))
            counts = np.bincount(labels.ravel(), minlength=16)[1:]
            vis = counts >= 150
            mk = obs.markers_camera
            visible += vis
            missing += vis & ~mk.present
            ok = vis & mk.present
            marker_err.append(np.linalg.norm(mk.positions[ok] - anchors[ok], axis=1))
    err = np.concatenate(marker_err)
    print(f"per-pixel accuracy {100 * correct / max(total, 1):.1f}% over {total} pixels")
    print(f"marker error median {100 * np.median(err):.1f} cm, 90th pct "
          f"{100 * np.percentile(err, 90):.1f} cm; missing where visible "
          f"{100 * missing.sum() / max(visible.sum(), 1):.1f}%")
    per_part = conf.diagonal() / np.maximum(conf.sum(axis=1), 1)
    print("per part:", " ".join(f"{n}={100 * a:.0f}" for n, a in zip(BODY_PARTS, per_part)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
