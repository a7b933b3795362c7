"""`edgemocap demo`: the embedded default. Renders the bundled CMU walk as a Kinect-like depth
sequence, tracks it (the walk is left out of the pose database, so this is an honest test),
prints accuracy and speed, and writes the tracked motion as BVH and JSONL."""

from __future__ import annotations

import time
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("-o", "--output", default="edgemocap-demo",
                        help="folder for demo.bvh and demo.jsonl (default ./edgemocap-demo)")
    parser.add_argument("--frames", type=int, default=150, help="frames to track (30 fps)")
    parser.add_argument("--noise", choices=("kinect", "none"), default="kinect")
    parser.add_argument("--standard-skeleton", action="store_true",
                        help="track with the standard skeleton instead of the performer's own")
    parser.add_argument("--recording", metavar="DIR", default=None,
                        help="also save the rendered depth as a recording folder, to replay "
                             "without a camera (`track --source replay:DIR`, the daemon)")


def run(args) -> int:
    from dataclasses import replace
    from importlib import resources

    import numpy as np

    from edgemocap.body.scene import prepare_motion, render_scene
    from edgemocap.bvh import BvhLayout
    from edgemocap.evaluation import frame_camera, on_treadmill, wrap_deg
    from edgemocap.frames import DepthFrame
    from edgemocap.heldout import HELD_OUT_MOTIONS
    from edgemocap.lookahead import lookahead_results
    from edgemocap.pipeline import track_frames
    from edgemocap.recording import RecordingWriter, check_output_folder
    from edgemocap.sinks.bvh_file import BvhFileSink
    from edgemocap.sinks.jsonl import JsonlSink
    from edgemocap.skeleton.joints import JOINT_NAMES
    from edgemocap.skeleton.pose import BODY_ANGLES
    from edgemocap.tracker import Tracker, TrackerOptions

    data = resources.files("edgemocap") / "data"
    amc, asf = Path(str(data / "demo_walk.amc")), Path(str(data / "demo_subject.asf"))
    out = Path(args.output)
    recording = check_output_folder(args.recording, None) if args.recording else None
    out.mkdir(parents=True, exist_ok=True)
    print("edgemocap demo: CMU subject 02, motion 01 (walk, on a treadmill), rendered as a "
          f"Kinect-like depth camera with {args.noise} noise")
    t0 = time.perf_counter()
    # walking in place (on a treadmill) keeps the performer in the camera's range
    scene = on_treadmill(prepare_motion(amc, asf, fps=30.0, max_frames=args.frames))
    scene = replace(scene, camera=frame_camera(scene, min_depth=2.6))
    options = TrackerOptions(exclude_motions=(HELD_OUT_MOTIONS[0],))
    tracker = Tracker.load(options=options,
                           skeleton=None if args.standard_skeleton else scene.skeleton, log=print)
    print(f"loaded models ({tracker.n_database_poses} database poses, walk left out) in "
          f"{time.perf_counter() - t0:.1f} s")
    t1 = time.perf_counter()
    tracker.warmup()
    print(f"kernels ready in {time.perf_counter() - t1:.1f} s (compiled on the first run, then "
          f"cached by numba); tracking {len(scene)} frames")
    frames = list(render_scene(scene, args.noise, seed=1))
    if recording is not None:
        with RecordingWriter(recording, scene.camera.intrinsics, fps=30.0,
                             device="synthetic:edgemocap-demo:demo_walk.amc") as writer:
            for depth, labels, truth, t in frames:
                writer.write(depth, labels, truth, t)
        print(f"saved the {writer.count} rendered frames as a recording in {recording}")
    layout = BvhLayout.from_skeleton(tracker.skeleton, "cm")
    angle_err, joint_err, totals, ok = [], [], [], 0
    with BvhFileSink(out / "demo.bvh", layout, fps=30.0) as bvh, \
            JsonlSink(out / "demo.jsonl") as jsonl:
        depth_frames = [DepthFrame(depth, scene.camera.intrinsics, index, t)
                        for index, (depth, _labels, _truth, t) in enumerate(frames)]
        t_track = time.perf_counter()
        # the next frame labelled on a second thread while this one is posed, as the daemon
        # does (`edgemocap.pipeline`): the same poses, more frames per second
        # and each pose written a frame late, averaged with its neighbours (`edgemocap.lookahead`)
        for result in lookahead_results(tracker, track_frames(tracker, depth_frames)):
            truth = frames[result.frame][2]
            bvh.write(result)
            jsonl.write(result)
            totals.append(result.timings_ms["total"])
            if result.ok:
                ok += 1
                true_pose = np.asarray(truth["pose"])
                angle_err.append(np.abs(wrap_deg(np.degrees(
                    result.pose[BODY_ANGLES] - true_pose[BODY_ANGLES]))).mean())
                joint_err.append([np.linalg.norm(np.subtract(result.joints[n],
                                                             truth["joints"][n]))
                                  for n in JOINT_NAMES])
    wall_fps = len(frames) / (time.perf_counter() - t_track)
    joint_err = np.array(joint_err)
    ms = np.array(totals[3:] or totals)
    print(f"tracked {ok}/{len(frames)} frames")
    if ok:
        print(f"  MPJPE {1000 * joint_err.mean():.0f} mm, joints within 10 cm "
              f"{100 * (joint_err < 0.1).mean():.1f}%, joint-angle error "
              f"{np.mean(angle_err):.1f} deg per DoF")
    print(f"  speed: {wall_fps:.0f} frames per second (two threads: a frame's pixels labelled "
          f"while the previous one is posed); each frame {np.median(ms):.1f} ms from depth to "
          f"pose (median; 95th percentile {np.percentile(ms, 95):.1f} ms) with the two sharing "
          "the cores")
    print(f"wrote {out / 'demo.bvh'} (open it in Blender: File > Import > BVH) and "
          f"{out / 'demo.jsonl'}")
    return 0
