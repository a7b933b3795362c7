#!/usr/bin/env python3
"""Measure where the mean-shift markers land relative to the part anchors, in the anchor
bone's frame, on synthetic renders (training motions, random performers and views).

The median offset per part is the default marker offset v0 (edgemocap/data/marker_bias.json),
which the tracker uses (actor files keep it too). It is measured while tracking: motion
sequences (training motions, neither held out nor tuning) at 30 fps through `Tracker.process`,
so mean-shift starts from the previous frame's markers and the lower legs get their sides
from the previous pose (`edgemocap.limb_sides`) as in use: without the limb sides the lower-leg
markers sat 2 cm nearer the body's midline (the other leg's pixels pulled them in); with the
table measured this way, tuning motions 41.1 -> 40.2 mm, 93.7 -> 93.9% within 10 cm. Single-view
measurement (`--single`, the earlier way) misses what tracking does to the modes: on the tuning
motions the upper-leg markers sat 2-3 cm higher and the lower-leg ones 3-4 cm lower (world
vertical) than its table said, and the solver bent the legs to match (ankles 4-5 cm low).
`--tpose`: T-poses labelled as calibration labels them, with the T-pose forest when it is
installed (data/marker_bias_tpose.json and the label-boundary biases).

The build moves the markers: on heavier performers the torso and waist modes sit further
forward and the leg modes lower down the bone (`markerset.default_marker_offsets`). Tracking
mode also fits, per part, a line through each motion's median offset against the performer's
girth (girth_slope_m, metres per unit girth, about the motions' mean girth girth_reference).
`--girth LO HI` sets the performers' girth range (default 0.85 1.3, as the table was measured);
`--slopes-only` measures and writes the slopes into the existing file, keeping its table (the
default tracker's, which every figure without a calibrated build was measured with).
Usage: python tools/measure_marker_bias.py [--motions N] [--frames N] [--single --views N]
       [--tpose] [--girth LO HI] [--slopes-only] [-o FILE]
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
from edgemocap.tracker import Tracker, TrackerOptions


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=400)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--motions", type=int, default=40, help="motion sequences (tracking mode)")
    ap.add_argument("--frames", type=int, default=90, help="frames per sequence (30 fps)")
    ap.add_argument("--single", action="store_true",
                    help="single random views (--views) instead of tracked sequences")
    ap.add_argument("--tpose", action="store_true",
                    help="T-poses only (for calibration: data/marker_bias_tpose.json)")
    ap.add_argument("--girth", nargs=2, type=float, default=(0.85, 1.3), metavar=("LO", "HI"),
                    help="range of the random performers' girth")
    ap.add_argument("--slopes-only", action="store_true",
                    help="tracking mode: write the girth slopes into the existing file, keeping "
                         "its offsets")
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
    # the table is of the default build's tracking: no build estimated mid-sequence
    tracker = Tracker.load(options=TrackerOptions().with_build_kept())
    tracker.warmup()
    intr = CameraIntrinsics.kinect_default()
    sensor = SensorModel.kinect(seed=args.seed)
    base = standard_skeleton()
    offsets = [[] for _ in BODY_PARTS]
    boundary_errors: dict[str, list[float]] = {}  # --tpose: label boundary - true joint
    renderer = None
    slopes = None
    if args.slopes_only and (args.tpose or args.single):
        ap.error("--slopes-only measures tracked sequences (without --tpose and --single)")
    if not (args.tpose or args.single):
        offsets, girths = _tracked_offsets(args, rng, db, tracker, intr, sensor, base)
        slopes = girth_slopes(offsets, girths)
    for view in range(args.views if (args.tpose or args.single) else 0):
        skel = random_performer(base, rng, ViewRanges())
        body = BodyModel(skel, BodyShape(girth=float(rng.uniform(*args.girth))))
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
        if args.tpose:  # as calibration labels its T-pose frames
            from edgemocap.calibration.capture import LABEL_STRIDE

            obs = tracker.relabel(frame, obs, tracker.tpose_forest or tracker.forest, LABEL_STRIDE)
        fk = forward_kinematics(skel, q)
        if args.tpose:
            _boundary_errors(obs, frame, skel, fk, cam, boundary_errors)
        _add_offsets(obs.markers_camera, PointKinematics(skel, anchor_points(skel)), q, fk, cam,
                     offsets)
    offsets = [np.asarray(o).reshape(-1, 3) for o in offsets]
    bias = np.array([np.median(o, axis=0) if len(o) else np.zeros(3) for o in offsets])
    spread = np.array([np.median(np.abs(o - b), axis=0) if len(o) else np.zeros(3)
                       for o, b in zip(offsets, bias)])
    for name, b, s, o in zip(BODY_PARTS, bias, spread, offsets):
        print(f"{name:12s} bias {100 * b.round(3)} cm  (median abs deviation "
              f"{100 * s.round(3)} cm, n={len(o)})")
    how = ({"views": args.views} if (args.tpose or args.single)
           else {"tracked_motions": args.motions, "frames_per_motion": args.frames})
    out = {"format": "edgemocap-marker-bias", "version": 1,
           "note": "median marker - anchor in the anchor bone's rest frame, metres",
           **how, "seed": args.seed, "girth_range": list(args.girth),
           "offsets_m": {n: [round(float(v), 4) for v in b] for n, b in zip(BODY_PARTS, bias)}}
    if slopes is not None:
        slope, reference, stderr = slopes
        for name, b, e in zip(BODY_PARTS, slope, stderr):
            print(f"{name:12s} girth slope {100 * b.round(3)} cm per unit girth "
                  f"(standard error {100 * e.round(3)})")
        fitted = {"girth_reference": round(reference, 4),
                  "girth_slope_note": "per part, a line through each motion's median offset "
                                      "against girth: metres per unit girth",
                  "girth_slope_m": {n: [round(float(v), 4) for v in b]
                                    for n, b in zip(BODY_PARTS, slope)}}
        if args.slopes_only:
            kept = json.loads(Path(args.output).read_text())
            out = {**kept, **fitted, "girth_slope_measured": {**how, "seed": args.seed,
                                                              "girth_range": list(args.girth)}}
        else:
            out.update(fitted)
    if args.tpose:
        out["boundary_note"] = ("median label boundary - true joint (bone end), metres: heights "
                                "up, arm-line positions outwards (calibration.capture.BOUNDARIES); "
                                "head_top: measured top - (head end + SCALP_M)")
        out["boundary_bias_m"] = {k: round(float(np.median(v)), 4)
                                  for k, v in sorted(boundary_errors.items())}
        for k, v in sorted(boundary_errors.items()):
            print(f"boundary {k:10s} bias {100 * np.median(v):+.1f} cm (median abs deviation "
                  f"{100 * np.median(np.abs(np.asarray(v) - np.median(v))):.1f} cm, n={len(v)})")
    Path(args.output).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.output}")
    return 0


def _add_offsets(markers, kin, q, fk, cam, offsets) -> None:
    """Append each present marker's offset from its anchor (anchor bone's rest frame); kin:
    the performer's `PointKinematics` of the anchor points."""
    points = kin.points
    anchors = kin.positions(q)
    rot = fk.bone_rotation
    cw = cam.camera_from_world
    for i in np.flatnonzero(markers.present):
        world = cw[:3, :3].T @ (markers.positions[i] - cw[:3, 3])
        offsets[i].append(rot[points.bone[i]].T @ (world - anchors[i]))


def _tracked_offsets(args, rng, db, tracker, intr, sensor, base):
    """Offsets from tracked sequences: random training motions (neither held out nor tuning;
    the second tuning set has been kept out since the girth slopes were measured),
    random performer, heading and camera per sequence, tracked frame after frame by
    `Tracker.process` (standard skeleton), markers as it found them (the database poses are
    canonical: facing one way, on a treadmill)."""
    from edgemocap.heldout import TUNING_MOTIONS, TUNING_MOTIONS_2

    names = np.asarray(db.motions)
    kept_out = HELD_OUT_MOTIONS + TUNING_MOTIONS + TUNING_MOTIONS_2
    usable = [m for m in range(len(names)) if names[m] not in kept_out]
    offsets = [[] for _ in BODY_PARTS]
    girths = [[] for _ in BODY_PARTS]  # per sample: (the sequence, its performer's girth)
    renderer = None
    for n, m in enumerate(rng.choice(usable, min(args.motions, len(usable)), replace=False)):
        rows = np.flatnonzero(db.motion_id == m)[:args.frames]
        skel = random_performer(base, rng, ViewRanges())
        girth = float(rng.uniform(*args.girth))
        body = BodyModel(skel, BodyShape(girth=girth))
        kin = PointKinematics(skel, anchor_points(skel))
        heading = rng.uniform(-1.0, 1.0)
        cam = Camera.looking_at(rng.uniform(2.4, 3.4), rng.uniform(0.8, 1.3), 0.0,
                                rng.uniform(0.0, 8.0), (0, 0, 0), intr)
        if renderer is None:
            renderer = Renderer(cam, Room())
        else:
            renderer.set_camera(cam)
        tracker.reset()
        for i, row in enumerate(rows):
            q = apply_heading(db.poses[row].astype(float), heading, np.zeros(2))[0]
            prims = body.primitives(q)
            lift = np.eye(4)  # feet (or whatever is lowest) on the floor
            lift[1, 3] = -prims.lowest_point()
            q[1] += lift[1, 3]
            depth, _ = renderer.render(prims.transformed(lift))
            tracker.process(DepthFrame(sensor.apply(depth, rng), intr, i, i / 30.0))
            obs = tracker.last_observation  # as tracking labels it (with the limb sides)
            if obs.markers_camera is not None:
                _add_offsets(obs.markers_camera, kin, q, forward_kinematics(skel, q), cam,
                             offsets)
                for k in np.flatnonzero(obs.markers_camera.present):
                    girths[k].append((n, girth))
        sys.stderr.write(f"\rtracked {n + 1}/{args.motions} motions")
    sys.stderr.write("\n")
    return offsets, girths


def girth_slopes(offsets, girths):
    """Per part, the least-squares line through each sequence's median offset against its
    performer's girth (sequences weigh alike: a long one is not many performers): the slopes
    (15, 3) m per unit girth, the sequences' mean girth, and the slopes' standard errors."""
    slope = np.zeros((len(BODY_PARTS), 3))
    stderr = np.zeros((len(BODY_PARTS), 3))
    by_sequence = {n: g for part in girths for n, g in part}  # each sequence's performer
    reference = float(np.mean(list(by_sequence.values()))) if by_sequence else 1.0
    for k, (o, tags) in enumerate(zip(offsets, girths)):
        o, tags = np.asarray(o).reshape(-1, 3), np.asarray(tags).reshape(-1, 2)
        seqs = np.unique(tags[:, 0])
        if seqs.size < 3:
            continue
        g = np.array([tags[tags[:, 0] == n, 1][0] for n in seqs]) - reference
        med = np.array([np.median(o[tags[:, 0] == n], axis=0) for n in seqs])
        design = np.stack([np.ones_like(g), g], axis=1)
        coef, *_ = np.linalg.lstsq(design, med, rcond=None)
        resid = med - design @ coef
        slope[k] = coef[1]
        stderr[k] = np.sqrt((resid ** 2).sum(axis=0) / (seqs.size - 2)
                            / max(float(((g - g.mean()) ** 2).sum()), 1e-12))
    return slope, reference, stderr


def _boundary_errors(obs, frame, skel, fk, cam, errors) -> None:
    """Append each measured label boundary's error against the true joint (calibration's
    `joint_boundaries`, in the segmentation's world frame) to errors[side-free bone]."""
    from edgemocap.calibration.capture import (
        BOUNDARY_KINDS,
        _arm_axis,
        head_top,
        joint_boundaries,
        part_points,
        side_free,
    )
    from edgemocap.calibration.fit import SCALP_M

    world = obs.segmentation.world_from_camera
    pts = part_points(obs, frame, world)
    measured = joint_boundaries(pts)
    axis = _arm_axis(pts)
    cw = cam.camera_from_world
    top = head_top(obs, frame)
    if top is not None:  # against the head's end + SCALP_M, as the fit models the top
        head_end = fk.bone_end[skel.index("head")]
        errors.setdefault("head_top", []).append(
            top - (world[1, :3] @ (cw[:3, :3] @ head_end + cw[:3, 3]) + world[1, 3] + SCALP_M))
    for bone, value in measured.items():
        end = fk.bone_end[skel.index(bone)]
        true = world[:3, :3] @ (cw[:3, :3] @ end + cw[:3, 3]) + world[:3, 3]
        if BOUNDARY_KINDS[bone] == "height":
            truth = true[1]
        elif axis is not None:  # spans count outwards
            truth = (-1.0 if bone[0] == "r" else 1.0) * float(true @ axis)
        else:
            continue
        errors.setdefault(side_free(bone), []).append(value - truth)


if __name__ == "__main__":
    sys.exit(main())
