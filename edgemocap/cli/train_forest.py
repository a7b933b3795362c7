"""`edgemocap train-forest`: retrain the bundled body-part forest from synthetic renders.

Seeded and reproducible: the same options on the same machine give the same forest. The
defaults are those of the shipped forest: each tree is fitted on its own `--views` renders
(`--shared-views` fits all trees on one set, as scikit-learn would), so 4 trees see 24,000
views while memory stays that of one set: ~15 GB (5.8 M pixels x 600 features in float32),
about 9 minutes a tree on 2 cores. `--views 800 --trees 1` gives a quick one for experiments.
`--tpose` trains the calibration forest (data/forest_tpose.npz) on held T-poses only: defaults
2 trees of 2,000 views, 600 pixels each, bone proportions +-10% (the knee and elbow label
boundaries must follow a performer's own proportions), about 6 minutes.
After fitting, the leaves' offsets to their part's centre are learned on `--offset-views`
further renders (`edgemocap.forest.votes`); `--offsets-only` does only that, for an existing
forest file.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("-o", "--output", default=None,
                        help="forest file (default: the bundled edgemocap/data/forest.npz)")
    parser.add_argument("--tpose", action="store_true",
                        help="the T-pose forest for calibration (T-poses only; default output "
                             "edgemocap/data/forest_tpose.npz, 2 trees of 2000 views)")
    parser.add_argument("--views", type=int, default=None,
                        help="synthetic views to render per tree (default 6000; 2000 with --tpose)")
    parser.add_argument("--pixels-per-view", type=int, default=None,
                        help="labelled pixels sampled per view (default 1000; 600 with --tpose)")
    parser.add_argument("--features", type=int, default=600, help="candidate features")
    parser.add_argument("--height-feature", choices=("on", "off"), default="off",
                        help="add the height-above-floor feature (default off, as the shipped "
                             "forests: see edgemocap.forest.features for what it measured)")
    parser.add_argument("--max-offset", type=float, default=250.0,
                        help="largest probe offset, pixel*metres")
    parser.add_argument("--trees", type=int, default=None, help="default 4; 2 with --tpose")
    parser.add_argument("--shared-views", action="store_true",
                        help="fit every tree on the same renders (default: each tree its own)")
    parser.add_argument("--depth", type=int, default=22)
    parser.add_argument("--min-samples-leaf", type=int, default=5)
    parser.add_argument("--algorithm", choices=("extra", "random"), default="extra")
    parser.add_argument("--max-features", default="100",
                        help="candidate features tried per split: sqrt, or a count")
    parser.add_argument("--balance", type=float, default=0.3,
                        help="share of pixels sampled balanced across parts (rest uniform)")
    parser.add_argument("--proportion-jitter", type=float, default=None,
                        help="+- fraction each bone length varies around the standard skeleton "
                             "(default 0.05; 0.10 with --tpose)")
    parser.add_argument("--edge-fraction", type=float, default=0.0,
                        help="share of views with the performer at the image's side edge, "
                             "partly outside it (default 0, as the shipped forest: see "
                             "edgemocap.forest.views for what 0.1 measured)")
    parser.add_argument("--offset-views", type=int, default=None,
                        help="renders to learn the leaves' offsets to their part's centre on, "
                             "after fitting (edgemocap.forest.votes; default 8000, about 6 "
                             "minutes; 0 with --tpose: calibration uses surface markers)")
    parser.add_argument("--offsets-only", action="store_true",
                        help="only learn the leaf offsets of the existing forest at --output "
                             "(or the bundled one) and write it back")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--database", default=None, help="pose database (default: bundled)")


def run(args) -> int:
    from edgemocap.forest.features import make_feature_table
    from edgemocap.forest.model import merge_forests, save_forest
    from edgemocap.forest.train import train_forest
    from edgemocap.forest.views import ViewRanges, training_views
    from edgemocap.heldout import HELD_OUT_MOTIONS
    from edgemocap.posedb import load_pose_database
    from edgemocap.skeleton.standard import standard_skeleton

    if args.offset_views is None:
        args.offset_views = 0 if args.tpose else 8000
    if args.offset_views < 0 or (args.offsets_only and args.offset_views < 1):
        print("edgemocap train-forest: --offset-views must be >= 0 (>= 1 with --offsets-only)",
              file=sys.stderr)
        return 2
    if args.views is None:
        args.views = 2000 if args.tpose else 6000
    if args.trees is None:
        args.trees = 2 if args.tpose else 4
    if args.views < 1 or args.trees < 1:
        print("edgemocap train-forest: --views and --trees must be >= 1", file=sys.stderr)
        return 2
    if args.proportion_jitter is None:
        args.proportion_jitter = 0.10 if args.tpose else 0.05
    if args.pixels_per_view is None:
        args.pixels_per_view = 600 if args.tpose else 1000
    if not 0.0 <= args.edge_fraction <= 1.0:
        print("edgemocap train-forest: --edge-fraction must be in 0..1", file=sys.stderr)
        return 2
    ranges = ViewRanges(tpose_fraction=1.0 if args.tpose else ViewRanges.tpose_fraction,
                        proportion_jitter=args.proportion_jitter, edge_fraction=args.edge_fraction)
    out = Path(args.output) if args.output else (default_forest_path().with_name("forest_tpose.npz")
                                                 if args.tpose else default_forest_path())
    db = load_pose_database(args.database)
    if args.offsets_only:
        from edgemocap.forest.model import load_forest

        forest = load_forest(out)
        forest = _with_offsets(forest, db, args, ranges, time.perf_counter())
        save_forest(forest, out)
        print(f"wrote {out}: leaf offsets from {forest.meta['offset_views']} views "
              f"({100 * forest.meta['leaves_with_offset']:.0f}% of leaves), "
              f"{forest.meta['offset_s']:.0f} s, {out.stat().st_size / 1e6:.1f} MB")
        return 0
    table = make_feature_table(args.features, args.max_offset, seed=args.seed,
                               height=args.height_feature == "on")
    t0 = time.perf_counter()
    # each tree its own renders (seed + 1000 k), or one set for all trees
    rounds = [(args.seed + 1000 * k, 1) for k in range(args.trees)] if not args.shared_views \
        else [(args.seed, args.trees)]

    def progress_for(label):
        def progress(stage, done, total):
            if stage == "features":
                sys.stderr.write(f"\r{label}rendering + features {_bar(done, args.views)} "
                                 f"{done}/{args.views} views, {time.perf_counter() - t0:.0f} s")
            elif stage == "fit" and done == 0:
                sys.stderr.write(f"\n{label}fitting (depth {args.depth}) ...")
            else:
                sys.stderr.write(f" done, {time.perf_counter() - t0:.0f} s total\n")
            sys.stderr.flush()
        return progress

    parts = []
    for r, (view_seed, n_trees) in enumerate(rounds):
        label = f"tree {r + 1}/{len(rounds)}: " if len(rounds) > 1 else ""
        views = training_views(db, standard_skeleton(), args.views, seed=view_seed, ranges=ranges,
                               exclude_motions=HELD_OUT_MOTIONS)
        parts.append(train_forest(
            views, table, n_trees=n_trees, max_depth=args.depth,
            pixels_per_image=args.pixels_per_view, algorithm=args.algorithm,
            min_samples_leaf=args.min_samples_leaf, seed=view_seed,
            max_features=(args.max_features if args.max_features == "sqrt" else int(args.max_features)),
            max_pixels=args.views * args.pixels_per_view, progress=progress_for(label),
            balance=args.balance))
        del views
    meta = dict(parts[0].meta)
    meta.update({"tpose_only": bool(args.tpose), "n_trees": args.trees, "views": args.views,
                 "proportion_jitter": args.proportion_jitter,
                 "edge_fraction": args.edge_fraction,
                 "views_per_tree": not args.shared_views,
                 "view_seeds": [s for s, _ in rounds],
                 "n_images": sum(p.meta["n_images"] for p in parts),
                 "n_pixels": sum(p.meta["n_pixels"] for p in parts),
                 "features_s": round(sum(p.meta["features_s"] for p in parts), 3),
                 "fit_s": round(sum(p.meta["fit_s"] for p in parts), 3),
                 "held_out_motions": list(HELD_OUT_MOTIONS),
                 "total_s": round(time.perf_counter() - t0, 1)})
    forest = merge_forests(parts, meta)
    if args.offset_views:
        forest = _with_offsets(forest, db, args, ranges, t0)
    save_forest(forest, out)
    m = forest.meta
    print(f"wrote {out}: {forest.n_trees} trees, {forest.n_nodes} nodes, "
          f"{m['n_pixels']} pixels from {m['n_images']} views, "
          f"features {m['features_s']:.0f} s + fit {m['fit_s']:.0f} s, "
          f"{out.stat().st_size / 1e6:.1f} MB")
    return 0


def _with_offsets(forest, db, args, ranges, t0):
    """The forest with leaf offsets learned on `args.offset_views` renders of their own seed."""
    from dataclasses import replace

    from edgemocap.forest.views import training_views
    from edgemocap.forest.votes import learn_leaf_offsets
    from edgemocap.heldout import HELD_OUT_MOTIONS
    from edgemocap.skeleton.standard import standard_skeleton

    def progress(done):
        if done % 100 == 0 or done == args.offset_views:
            sys.stderr.write(f"\rleaf offsets {_bar(done, args.offset_views)} "
                             f"{done}/{args.offset_views} views, {time.perf_counter() - t0:.0f} s")
            if done == args.offset_views:
                sys.stderr.write("\n")
            sys.stderr.flush()

    views = training_views(db, standard_skeleton(), args.offset_views,
                           seed=args.seed + OFFSET_SEED, ranges=ranges,
                           exclude_motions=HELD_OUT_MOTIONS, part_centres=True)
    offsets, meta = learn_leaf_offsets(forest, views, progress)
    return replace(forest, leaf_offsets=offsets,
                   meta={**forest.meta, **meta, "offset_seed": args.seed + OFFSET_SEED})


def _bar(done: int, total: int, width: int = 30) -> str:
    filled = int(width * done / total)
    return f"[{'#' * filled}{'.' * (width - filled)}]"


OFFSET_SEED = 100_000  # the offsets' renders: a seed no tree was fitted on (trees: seed + 1000 k)


def default_forest_path() -> Path:
    from importlib import resources

    return Path(str(resources.files("edgemocap") / "data" / "forest.npz"))
