"""`edgemocap build-db [--mocap DIR] [-o posedb.npz]`: rebuild the pose database."""

from __future__ import annotations

import glob
import sys
from pathlib import Path

from edgemocap.errors import BadFileError

DEFAULT_MOCAP = Path(__file__).resolve().parents[3] / "shared" / "mocap"


def add_arguments(parser) -> None:
    parser.add_argument("--mocap", default=str(DEFAULT_MOCAP),
                        help="CMU data folder with MANIFEST.tsv, cmu/ and skeletons/")
    parser.add_argument("-o", "--output", default=None,
                        help="database file (default: the bundled edgemocap/data/posedb.npz)")
    parser.add_argument("--skeleton-output", default=None,
                        help="also write the standard skeleton JSON here (default: bundled)")
    parser.add_argument("--fps", type=float, default=30.0)


def run(args) -> int:
    from edgemocap.posedb import build_pose_database, default_database_path, save_pose_database
    from edgemocap.skeleton.skeleton import Skeleton
    from edgemocap.skeleton.standard import build_standard_skeleton, write_skeleton

    mocap = Path(args.mocap)
    if not (mocap / "MANIFEST.tsv").is_file():
        raise BadFileError(f"{mocap}: no MANIFEST.tsv; pass --mocap with the CMU data folder")
    skeleton_files = sorted(glob.glob(str(mocap / "skeletons" / "*.asf")))
    if not skeleton_files:
        raise BadFileError(f"{mocap / 'skeletons'}: no .asf files")
    subjects = [Skeleton.from_asf(p) for p in skeleton_files]
    standard = build_standard_skeleton(subjects)
    out = Path(args.output) if args.output else default_database_path()
    skeleton_out = (Path(args.skeleton_output) if args.skeleton_output
                    else out.parent / "standard_skeleton.json")
    write_skeleton(standard, skeleton_out)
    import json

    from edgemocap.calibration.skeleton_prior import fit_skeleton_prior

    prior_out = skeleton_out.parent / "skeleton_prior.json"
    prior_out.write_text(json.dumps(fit_skeleton_prior(subjects).to_json(), indent=1) + "\n")

    def progress(done, total, name):
        sys.stderr.write(f"\r[{done}/{total}] {name:<40}")
        sys.stderr.flush()

    db, report = build_pose_database(mocap, standard, fps=args.fps, progress=progress)
    sys.stderr.write("\n")
    save_pose_database(out, db)
    print(f"standard skeleton: {skeleton_out}, bone-length prior: {prior_out} "
          f"({len(skeleton_files)} subjects)")
    print(f"pose database: {out}: {report['poses']} poses from {report['motions']} motions "
          f"({report['poses_before_dedup']} at {args.fps:g} fps before near-duplicate removal), "
          f"{out.stat().st_size / 1e6:.1f} MB, built in {report['seconds']:.1f} s")
    for name, reason in report["skipped"]:
        print(f"skipped {name}: {reason}")
    return 0
