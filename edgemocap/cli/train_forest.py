"""`edgemocap train-forest`: retrain the bundled body-part forest from synthetic renders.

Seeded and reproducible: the same options on the same machine give the same forest. The
defaults are those of the shipped forest (about 15 minutes and 15 GB of memory on 2 cores:
5.8 M pixels x 600 features in float32); `--views 800` gives a quick one for experiments.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("-o", "--output", default=None,
                        help="forest file (default: the bundled edgemocap/data/forest.npz)")
    parser.add_argument("--views", type=int, default=6000, help="synthetic views to render")
    parser.add_argument("--pixels-per-view", type=int, default=1000)
    parser.add_argument("--features", type=int, default=600, help="candidate features")
    parser.add_argument("--max-offset", type=float, default=250.0,
                        help="largest probe offset, pixel*metres")
    parser.add_argument("--trees", type=int, default=3)
    parser.add_argument("--depth", type=int, default=22)
    parser.add_argument("--min-samples-leaf", type=int, default=5)
    parser.add_argument("--algorithm", choices=("extra", "random"), default="extra")
    parser.add_argument("--max-features", default="100",
                        help="candidate features tried per split: sqrt, or a count")
    parser.add_argument("--balance", type=float, default=0.3,
                        help="share of pixels sampled balanced across parts (rest uniform)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--database", default=None, help="pose database (default: bundled)")


def run(args) -> int:
    from edgemocap.forest.features import make_feature_table
    from edgemocap.forest.model import save_forest
    from edgemocap.forest.train import train_forest
    from edgemocap.forest.views import training_views
    from edgemocap.heldout import HELD_OUT_MOTIONS
    from edgemocap.posedb import load_pose_database
    from edgemocap.skeleton.standard import standard_skeleton

    out = Path(args.output) if args.output else default_forest_path()
    db = load_pose_database(args.database)
    table = make_feature_table(args.features, args.max_offset, seed=args.seed)
    views = training_views(db, standard_skeleton(), args.views, seed=args.seed,
                           exclude_motions=HELD_OUT_MOTIONS)
    t0 = time.perf_counter()

    def progress(stage, done, total):
        if stage == "features":
            width = 30
            filled = int(width * done / args.views)
            sys.stderr.write(f"\rrendering + features [{'#' * filled}{'.' * (width - filled)}] "
                             f"{done}/{args.views} views, {time.perf_counter() - t0:.0f} s")
        elif stage == "fit" and done == 0:
            sys.stderr.write(f"\nfitting {args.trees} trees (depth {args.depth}) ...")
        else:
            sys.stderr.write(f" done, {time.perf_counter() - t0:.0f} s total\n")
        sys.stderr.flush()

    forest = train_forest(views, table, n_trees=args.trees, max_depth=args.depth,
                          pixels_per_image=args.pixels_per_view, algorithm=args.algorithm,
                          min_samples_leaf=args.min_samples_leaf, seed=args.seed,
                          max_features=(args.max_features if args.max_features == "sqrt"
                                        else int(args.max_features)),
                          max_pixels=args.views * args.pixels_per_view, progress=progress,
                          balance=args.balance)
    forest.meta.update({"views": args.views, "held_out_motions": list(HELD_OUT_MOTIONS),
                        "total_s": round(time.perf_counter() - t0, 1)})
    save_forest(forest, out)
    m = forest.meta
    print(f"wrote {out}: {forest.n_trees} trees, {forest.n_nodes} nodes, "
          f"{m['n_pixels']} pixels from {m['n_images']} views, "
          f"features {m['features_s']:.0f} s + fit {m['fit_s']:.0f} s, "
          f"{out.stat().st_size / 1e6:.1f} MB")
    return 0


def default_forest_path() -> Path:
    from importlib import resources

    return Path(str(resources.files("edgemocap") / "data" / "forest.npz"))
