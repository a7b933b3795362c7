"""`edgemocap convert IN.amc --asf IN.asf -o OUT.bvh [--bvh-units m|cm] [--dofs full|36]`."""

from __future__ import annotations

from pathlib import Path

from edgemocap.errors import BadFileError


def add_arguments(parser) -> None:
    parser.add_argument("amc", help="CMU AMC motion file")
    parser.add_argument("--asf", required=True, help="the subject's ASF skeleton file")
    parser.add_argument("-o", "--output", required=True, help="BVH file to write")
    parser.add_argument("--bvh-units", choices=("m", "cm"), default="cm")
    parser.add_argument("--dofs", choices=("full", "36"), default="full",
                        help="full: every AMC dof (default); 36: the tracker's pose vector")
    parser.add_argument("--fps", type=float, default=None,
                        help="resample to this rate (default: the AMC's 120 fps)")


def run(args) -> int:

    from edgemocap.bvh import BvhLayout, amc_local_rotations, write_bvh
    from edgemocap.skeleton.asf import read_amc, read_asf
    from edgemocap.skeleton.pose import pose_from_amc
    from edgemocap.skeleton.skeleton import Skeleton

    asf = read_asf(args.asf)
    amc = read_amc(args.amc, asf)
    skeleton = Skeleton.from_asf(asf)
    layout = BvhLayout.from_skeleton(skeleton, args.bvh_units)
    step = 1
    if args.fps:
        if not 0 < args.fps <= amc.fps:
            raise BadFileError(f"--fps must be in (0, {amc.fps:g}]")
        step = max(1, int(round(amc.fps / args.fps)))
    if args.dofs == "full":
        root, local = amc_local_rotations(amc, skeleton)
        values = layout.values_from_local(root[::step], local[::step])
    else:
        values = layout.frame_values(pose_from_amc(amc, skeleton)[::step])
    out = Path(args.output)
    if out.parent and not out.parent.exists():
        raise BadFileError(f"{out.parent}: output folder does not exist")
    write_bvh(out, layout, values, step / amc.fps)
    print(f"wrote {out}: {values.shape[0]} frames at {amc.fps / step:g} fps, "
          f"{skeleton.n_bones} joints, units {args.bvh_units}")
    return 0
