"""Stage-1 timings: segmentation + forest + markers on 640x480 synthetic frames.

    /work/venv/bin/python tools/bench_stage1.py [--frames 200] [--train-images 16]

Renders geometric scenes (tests/reference_scenes.py: floor, wall, boxes, a person of capsules
~2.7 m away, a second person behind), trains a 3-tree depth-20 forest on similar renders, warms
every kernel up, then times each stage per frame (median / p90 ms) for several thread settings.
Also times ExtraTrees vs RandomForest fitting on the same training pixels.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numba
from reference_scenes import living_room

from edgemocap import forest as forest_mod
from edgemocap import markers, segmentation
from edgemocap.forest.kernel import ForestWorkspace, classify_pixels
from edgemocap.forest.train import train_forest
from edgemocap.frames import CameraIntrinsics


def random_pose(rng):
    return {"arm_abduction_deg": tuple(rng.uniform(0, 90, 2)),
                "arm_flexion_deg": tuple(rng.uniform(-20, 70, 2)),
                "elbow_deg": tuple(rng.uniform(0, 100, 2)),
                "hip_flexion_deg": tuple(rng.uniform(-15, 35, 2)),
                "knee_deg": tuple(rng.uniform(0, 50, 2)), "yaw_deg": rng.uniform(-40, 40)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--train-images", type=int, default=16)
    ap.add_argument("--features", type=int, default=400)
    args = ap.parse_args()
    intr = CameraIntrinsics.kinect_default()
    rng = np.random.default_rng(1)
    t0 = time.perf_counter()
    train = []
    for i in range(args.train_images):
        sc = living_room(intr, person_z=-rng.uniform(2.2, 3.4), person_x=rng.uniform(-0.4, 0.4),
                         second_person=False, boxes=False, **random_pose(rng))
        d, lab = sc.render(noise_m=0.004, seed=i)
        train.append((d, lab, intr))
    print(f"rendered {len(train)} training frames in {time.perf_counter() - t0:.1f} s")
    table = forest_mod.make_feature_table(args.features, 250.0, 0)
    fits = {}
    for alg in ("random", "extra"):
        f = train_forest(train, table, n_trees=3, max_depth=20, pixels_per_image=4000,
                         algorithm=alg, seed=0)
        fits[alg] = f
        print(f"train {alg:6s}: {f.meta['n_pixels']} px x {f.meta['n_features']} features, "
              f"features {f.meta['features_s']:.2f} s, fit {f.meta['fit_s']:.2f} s, "
              f"{f.n_nodes} nodes, depth {f.depth()}")
    forest = fits["extra"]

    frames = []
    for i in range(4):
        sc = living_room(intr, person_z=-2.5 - 0.15 * i, **random_pose(rng))
        d, lab = sc.render(noise_m=0.004, seed=100 + i)
        frames.append((d, lab))

    segmentation.warmup()
    forest_mod.warmup()
    markers.warmup()

    def run(n_threads, parallel, stride):
        numba.set_num_threads(n_threads)
        ws = ForestWorkspace(intr.height, intr.width, stride, parallel)
        times = {"segment": [], "forest": [], "markers": [], "total": []}
        seg = None
        mk = None
        npx = []
        acc = []
        for k in range(args.frames):
            d, lab = frames[k % len(frames)]
            if k % len(frames) == 0:
                seg = None  # a new "sequence": no previous mask/floor every 4th frame
            t_a = time.perf_counter()
            seg = segmentation.segment_person(d, intr, previous=seg)
            t_b = time.perf_counter()
            out = classify_pixels(forest, d, seg.mask, ws, seg.bbox)
            t_c = time.perf_counter()
            mk = markers.find_markers(out.rows, out.cols, out.probs, d, intr, stride, previous=mk)
            t_d = time.perf_counter()
            times["segment"].append(t_b - t_a)
            times["forest"].append(t_c - t_b)
            times["markers"].append(t_d - t_c)
            times["total"].append(t_d - t_a)
            npx.append(out.n)
            acc.append(np.mean(out.probs.argmax(1) + 1 == lab[out.rows, out.cols]))
        line = "  ".join(f"{k} {np.median(v) * 1e3:5.2f}/{np.percentile(v, 90) * 1e3:5.2f}"
                         for k, v in times.items())
        print(f"threads={n_threads} parallel={parallel!s:5s} stride={stride}: {line}  "
              f"(median/p90 ms; {int(np.mean(npx))} px classified, accuracy {np.mean(acc):.3f}, "
              f"{int(np.mean([s for s in [seg.n_pixels]]))} px in mask)")

    for stride in (2, 1):
        run(2, True, stride)
        run(1, True, stride)
        run(2, False, stride)
    return 0


if __name__ == "__main__":
    sys.exit(main())
