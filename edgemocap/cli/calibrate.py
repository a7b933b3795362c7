"""`edgemocap calibrate --source SRC -o actor.json`: fit a performer's skeleton from a T-pose."""

from __future__ import annotations

import time
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("--source", required=True,
                        help="replay:DIR, depthai[:DEVICE_ID] or openni[:URI or FILE.oni]")
    parser.add_argument("-o", "--output", required=True, help="actor file to write")
    parser.add_argument("--timeout", type=float, default=60.0,
                        help="give up after this many seconds without a still T-pose")
    parser.add_argument("--profile", default=None, help="device profile (firmware_cfg/*.toml)")


def run(args) -> int:
    from edgemocap.calibration.capture import calibrate
    from edgemocap.sources import open_source
    from edgemocap.tracker import Tracker

    out = Path(args.output)
    if not out.resolve().parent.is_dir():
        from edgemocap.errors import ConfigError

        raise ConfigError(f"{out}: its folder does not exist")
    t0 = time.perf_counter()
    tracker = Tracker.load()
    tracker.warmup()
    print("stand in a T-pose (arms straight out to the sides), facing the camera, 2-3.5 m away")
    options = {} if args.profile is None else {"profile": args.profile}
    with open_source(args.source, **options) as source:
        fit = calibrate(source.frames(), tracker, timeout_s=args.timeout)
    fit.actor.save(out)
    lengths = fit.actor.bone_lengths
    print(f"wrote {out}: height {fit.actor.height_m * 100:.1f} cm, femur "
          f"{lengths['lfemur'] * 100:.1f} cm, tibia {lengths['ltibia'] * 100:.1f} cm, "
          f"humerus {lengths['lhumerus'] * 100:.1f} cm; marker fit rms "
          f"{fit.marker_rms_m * 100:.1f} cm; {time.perf_counter() - t0:.1f} s")
    build = fit.actor.body_shape(fit.skeleton)
    if build is not None:  # what the tracker's depth term, depth check and markers assume
        print(f"build (body model, 1 = its default): girth {build.girth:.2f}, torso depth "
              f"{build.torso_depth:.2f}, limbs {build.limb_girth:.2f}; marker offsets: "
              f"{fit.actor.info.get('marker_offsets', 'motion table')}")
    return 0
