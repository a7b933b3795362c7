"""`edgemocap eval`: the paper's experiments on held-out CMU motions (needs the CMU data).

--experiment crossval: every held-out motion, all three terms (Fig. 8).
--experiment ablation: markers only (IK) / markers + prior / all three terms (Fig. 9).
--feed labels / anchors: the same with a perfect forest / perfect markers (the error split).
--travel keeps the motions' travel across the room; --turn DEG_PER_S turns the performers;
--start-heading 180 starts them with their back to the camera; --camera renders another depth
camera (e.g. oak-d: 640x400, focal length 441 px).
--seeds N runs each motion with N sensor-noise seeds (the means then cover all runs).
--random-builds renders each run's performer with a random build (girth, torso depth, limb
girth, height: `BodyShape.random`, seeded by motion and seed) instead of the body model's own;
--no-depth-term tracks without the depth term (`edgemocap.depth_term`); --build calibrated
gives the tracker's body model the build calibration finds on a T-pose of each performer
(`edgemocap.calibration.build`), --build true the rendered one.
--lookahead 0 scores the poses as tracked, not as written a frame late (`edgemocap.lookahead`).
--markers-weight / --prior-weight / --smoothness-weight / --depth-weight track with other
weights of those terms in the solver's energy than the shipped ones (how they were chosen:
`edgemocap.solver`, `edgemocap.depth_term`).
Prints a Markdown table (the runs, then each condition's mean), writes it and PNG plots to
--output.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from edgemocap.cli.options import add_render_camera_arguments
from edgemocap.errors import BadFileError
from edgemocap.heldout import BUILDS, FEEDS

DEFAULT_MOCAP = Path(__file__).resolve().parents[3] / "shared" / "mocap"
# --TERM-weight flags: the solver energy's weights (`run_motion`'s TERM_weight arguments)
ENERGY_WEIGHTS = (("markers", "each marker's weight in the solver", "solver.LAMBDA_MARKERS"),
                  ("prior", "the pose prior's weight in the solver", "solver.LAMBDA_PRIOR"),
                  ("smoothness", "the smoothness term's weight in the solver",
                   "solver.LAMBDA_SMOOTH"),
                  ("depth", "the depth term's total weight", "DepthTermParams.weight"))


def add_arguments(parser) -> None:
    parser.add_argument("--experiment", choices=("crossval", "ablation", "both"),
                        default="both")
    parser.add_argument("--mocap", default=str(DEFAULT_MOCAP), help="CMU data folder")
    parser.add_argument("--motions", nargs="*", default=None,
                        help="motions relative to the data folder (default: the held-out set)")
    parser.add_argument("--frames", type=int, default=150, help="frames per motion (30 fps)")
    parser.add_argument("-o", "--output", default="eval-results")
    parser.add_argument("--feed", choices=FEEDS, default="forest",
                        help="split the error between the stages: feed the tracker the true part "
                             "labels (a perfect forest) or the true marker points (perfect "
                             "markers) instead of the forest's output")
    parser.add_argument("--travel", action="store_true",
                        help="keep the motions' horizontal travel (default: on a treadmill, so a "
                             "static camera keeps walks and runs in range)")
    parser.add_argument("--turn", type=float, default=0.0, metavar="DEG_PER_S",
                        help="turn each performer in place at this rate (e.g. 90: a full turn "
                             "in 4 s), so the camera sees their side and back")
    parser.add_argument("--seeds", type=int, default=1, metavar="N",
                        help="run each motion with N sensor-noise seeds (0..N-1) and average "
                             "over all runs: single runs of a performer crossing the room or "
                             "turning swing by tens of mm with the noise alone")
    add_render_camera_arguments(parser)
    parser.add_argument("--build", choices=BUILDS,
                        default="default",
                        help="the build the tracker's body model assumes: its own, estimated "
                             "while tracking (default), its own kept (fixed), what calibration "
                             "finds on a T-pose of the performer, or the rendered one (an "
                             "oracle)")
    parser.add_argument("--random-builds", action="store_true",
                        help="render each performer with a random build (thin to heavy; seeded "
                             "by motion and noise seed) instead of the body model the tracker "
                             "assumes")
    parser.add_argument("--no-depth-term", action="store_true",
                        help="track without fitting the depth points to the body surface")
    for term, what, constant in ENERGY_WEIGHTS:
        parser.add_argument(f"--{term}-weight", type=float, default=None, metavar="W",
                            help=f"{what} (default: the shipped one, {constant})")
    parser.add_argument("--per-frame", action="store_true",
                        help="also write OUTPUT/frames.jsonl: each frame's state, whether the "
                             "whole performer is in the image, MPJPE, worst joint, angle error")
    parser.add_argument("--lookahead", type=int, choices=(0, 1), default=1, metavar="FRAMES",
                        help="score the poses as written a frame late, each averaged with its "
                             "neighbours (1, the default, as `track` writes them), or as "
                             "tracked (0; `edgemocap.lookahead`)")
    parser.add_argument("--start-heading", type=float, default=0.0, metavar="DEG",
                        help="turn each performer by this much at the first frame (180: their "
                             "back to the camera), the camera framed as without it")


def run(args) -> int:
    import numpy as np

    from edgemocap.body.model import BodyShape
    from edgemocap.evaluation import ABLATIONS, markdown_table, run_motion, save_plots
    from edgemocap.frames import CameraIntrinsics
    from edgemocap.heldout import HELD_OUT_MOTIONS

    if args.seeds < 1:
        print("edgemocap eval: --seeds must be 1 or more", file=sys.stderr)
        return 2
    mocap = Path(args.mocap)
    motions = args.motions or list(HELD_OUT_MOTIONS)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    jobs = []
    if args.experiment in ("crossval", "both"):
        jobs += [(m, "all three terms") for m in motions]
    if args.experiment in ("ablation", "both"):
        jobs += [(m, c) for m in motions for c in ABLATIONS if c != "all three terms"
                 or args.experiment == "ablation"]
    results, rows = [], []
    for rel, condition in jobs:
        amc = mocap / rel
        asfs = sorted(amc.parent.glob("*.asf"))
        if not amc.is_file() or not asfs:
            raise BadFileError(f"{amc}: motion or its .asf not found (pass --mocap)")
        name = rel.removeprefix("cmu/")
        for seed in range(args.seeds):
            shape = None
            if args.random_builds:  # the same build for a motion and seed in every condition
                shape = BodyShape.random(np.random.default_rng([motions.index(rel), seed, 77]))
            result = run_motion(amc, asfs[0], condition, max_frames=args.frames, shape=shape,
                                depth_term=not args.no_depth_term, build=args.build,
                                noise=args.noise, motion_name=name, seed=seed,
                                treadmill=not args.travel, feed=args.feed,
                                turn_deg_per_s=args.turn, start_heading_deg=args.start_heading,
                                intrinsics=CameraIntrinsics.preset(args.camera),
                                lookahead=args.lookahead,
                                **{f"{term}_weight": getattr(args, f"{term}_weight")
                                   for term, _, _ in ENERGY_WEIGHTS})
            if args.seeds > 1:
                result.motion = f"{name} (noise seed {seed})"
            results.append(result)
            rows.append(result.summary())
            r = rows[-1]
            print(f"{r['motion']:<14} {r['condition']:<18} tracked {r['tracked_pct']:5.1f}%  "
                  f"angle {r['angle_err_deg']:5.2f} deg  MPJPE {r['mpjpe_mm']:5.0f} mm  "
                  f"mAP@10 {r['map10_pct']:5.1f}%  {r['total_ms']:.1f} ms", flush=True)
    table = markdown_table(rows)
    print()
    print(table)
    (out / "results.md").write_text(table + "\n")
    (out / "results.json").write_text(json.dumps(rows, indent=1) + "\n")
    if args.per_frame:
        with open(out / "frames.jsonl", "w") as f:
            for result in results:
                for record in result.frame_records():
                    f.write(json.dumps(record) + "\n")
        print(f"wrote {out / 'frames.jsonl'}")
    for path in save_plots(results, out):
        print(f"wrote {path}")
    return 0
