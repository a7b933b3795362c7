"""Stage-1 timings: segmentation + forest + markers per 640x480 frame, with the real forest.

    /work/venv/bin/python tools/bench_stage1.py [--forest F] [--frames 60] [--rounds 5]
        [--strides 2,3] [--modes serial,parallel2]

Frames: the bundled demo walk (edgemocap/data/demo_walk.amc, demo_subject.asf) rendered with the
Kinect-like sensor model through `frame_camera` (performer 2-4.2 m away), 30 fps, all frames
by default; frames whose mask is under TrackerOptions.min_person_pixels (the performer walking
in) are skipped as the tracker skips them. Every kernel is
warmed up first. Configurations (stride x thread mode) are interleaved: each round runs every
configuration over all frames in turn, so a neighbour's load on this shared 2-core box hits them
alike; compare configurations of one run as ratios. Per configuration: per-stage median / p90 ms
over all rounds, pixels classified, and the load average (os.getloadavg) seen during the run.

Modes: serial (forest kernel on the calling thread), parallel1 / parallel2 (the prange kernel
with numba.set_num_threads 1 or 2). Segmentation and markers are serial in every mode.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numba
import numpy as np

from edgemocap import forest as forest_mod
from edgemocap import markers, segmentation
from edgemocap.body.scene import prepare_motion, render_scene
from edgemocap.evaluation import frame_camera
from edgemocap.forest.kernel import ForestWorkspace, classify_pixels
from edgemocap.forest.model import load_forest
from edgemocap.tracker import TrackerOptions

STAGES = ("segment", "forest", "markers", "total")


def demo_frames(n_frames: int):
    data = Path(str(resources.files("edgemocap") / "data"))
    scene = prepare_motion(data / "demo_walk.amc", data / "demo_subject.asf", fps=30.0,
                           max_frames=n_frames or None)
    scene = replace(scene, camera=frame_camera(scene))
    frames = [(d, lab) for d, lab, _truth, _t in render_scene(scene, seed=3)]
    return frames, scene.camera.intrinsics


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--forest", default=str(resources.files("edgemocap") / "data" / "forest.npz"))
    ap.add_argument("--frames", type=int, default=0, help="frames of the walk (0: all)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--strides", default="2,3")
    ap.add_argument("--modes", default="serial,parallel2")
    args = ap.parse_args(argv)
    forest = load_forest(args.forest)
    t0 = time.perf_counter()
    frames, intr = demo_frames(args.frames)
    print(f"forest {args.forest}: {forest.n_trees} trees, {forest.n_nodes} nodes, depth "
          f"{forest.depth()}, leaves {forest.leaves.dtype}; {len(frames)} frames rendered in "
          f"{time.perf_counter() - t0:.1f} s; numba {numba.__version__}, "
          f"{numba.config.NUMBA_NUM_THREADS} threads, OMP_WAIT_POLICY="
          f"{os.environ.get('OMP_WAIT_POLICY', '-')} GOMP_SPINCOUNT="
          f"{os.environ.get('GOMP_SPINCOUNT', '-')}")
    segmentation.warmup()
    forest_mod.warmup()
    markers.warmup()
    seg = None
    keep = []
    for d, _lab in frames:
        seg = segmentation.segment_person(d, intr, seg)
        keep.append(seg.n_pixels >= TrackerOptions().min_person_pixels)
    frames = [f for f, k in zip(frames, keep) if k]
    print(f"{len(frames)} frames with a person")
    strides = [int(s) for s in args.strides.split(",")]
    modes = args.modes.split(",")
    threads = {"serial": 1, "parallel1": 1, "parallel2": 2}
    configs = [(s, m) for s in strides for m in modes]
    spaces = {(s, m): ForestWorkspace(intr.height, intr.width, s, m != "serial") for s, m in configs}
    times = {c: {k: [] for k in STAGES} for c in configs}
    stats = {c: {"px": [], "mask": [], "correct": 0, "body": 0, "load": []} for c in configs}
    for rnd in range(args.rounds + 1):  # round 0 warms caches and the thread pool
        for c in configs:
            stride, mode = c
            numba.set_num_threads(threads[mode])
            seg = mk = None
            for d, lab in frames:
                t_a = time.perf_counter()
                seg = segmentation.segment_person(d, intr, seg)
                t_b = time.perf_counter()
                out = classify_pixels(forest, d, seg.mask, spaces[c], seg.bbox)
                t_c = time.perf_counter()
                mk = markers.find_markers(out.rows, out.cols, out.probs, d, intr, stride, mk)
                t_d = time.perf_counter()
                if rnd == 0:
                    continue
                for k, v in zip(STAGES, (t_b - t_a, t_c - t_b, t_d - t_c, t_d - t_a)):
                    times[c][k].append(v * 1e3)
                lab_px = lab[out.rows, out.cols]
                on = lab_px > 0
                stats[c]["px"].append(out.n)
                stats[c]["mask"].append(seg.n_pixels)
                stats[c]["correct"] += int(np.sum(out.probs.argmax(1)[on] + 1 == lab_px[on]))
                stats[c]["body"] += int(on.sum())
            if rnd:
                stats[c]["load"].append(os.getloadavg()[0])
    for c in configs:
        stride, mode = c
        line = "  ".join(f"{k} {np.median(v):5.2f}/{np.percentile(v, 90):5.2f}"
                         for k, v in times[c].items())
        st = stats[c]
        print(f"stride {stride} {mode:9s}: {line}  (median/p90 ms; {np.mean(st['px']):.0f} px "
              f"classified of {np.mean(st['mask']):.0f} in the mask, pixel accuracy "
              f"{st['correct'] / max(st['body'], 1):.3f}, load "
              f"{np.mean(st['load']):.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
