"""Benchmark of the pose stage (KNN + local prior + LM) on a large pose database.

    /work/venv/bin/python tools/bench_pose_stage.py [--poses 100000] [--frames 120] [--threads 2]

Database: `edgemocap.posedb.load_pose_database()` when it exists, else built here from the CMU
motions under ../shared/mocap (every frame at 120 fps, canonicalised, capped at --poses; tiled
with small perturbations if fewer). Driven by a held-out motion (not in the database) on the
standard skeleton: true anchors + 1.5 cm Gaussian noise, 2 random missing markers per frame.
Prints the median milliseconds per stage after warm-up, mean LM iterations and accuracy.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

CMU = Path(__file__).resolve().parents[2] / "shared" / "mocap" / "cmu"
if not CMU.exists():
    CMU = Path("/work/shared/mocap/cmu")
HELD_OUT = ("16", "16_20")


def _canonical(poses):
    from edgemocap.prior import heading, transform_root

    out = transform_root(poses, -heading(poses), np.zeros(3))
    out[:, 0] = 0.0
    out[:, 2] = 0.0
    return out


def build_database(max_poses: int) -> np.ndarray:
    try:
        from edgemocap.posedb import load_pose_database  # the lead's database, when present

        poses = np.asarray(load_pose_database().poses, dtype=np.float64)[:max_poses]
        return _tile(poses, max_poses)
    except Exception as exc:  # noqa: BLE001  (any failure: build one here)
        print(f"(no packaged pose database: {exc!r}; building from CMU files)", file=sys.stderr)
    from edgemocap.skeleton.asf import read_amc, read_asf
    from edgemocap.skeleton.pose import pose_from_amc
    from edgemocap.skeleton.skeleton import Skeleton

    chunks, total = [], 0
    for subject_dir in sorted(CMU.iterdir()):
        asfs = list(subject_dir.glob("*.asf"))
        if not asfs:
            continue
        asf = read_asf(asfs[0])
        sk = Skeleton.from_asf(asf)
        for amc_path in sorted(subject_dir.glob("*.amc")):
            if amc_path.stem == HELD_OUT[1]:
                continue
            try:
                q = pose_from_amc(read_amc(amc_path, asf), sk)
            except Exception as exc:  # noqa: BLE001
                print(f"skipping {amc_path}: {exc}", file=sys.stderr)
                continue
            chunks.append(_canonical(q))
            total += q.shape[0]
            if total >= max_poses:
                break
        if total >= max_poses:
            break
    return _tile(np.concatenate(chunks), max_poses)


def _tile(poses, max_poses):
    """Repeat the database with 0.01 rad perturbations up to max_poses (speed measurements)."""
    rng = np.random.default_rng(0)
    while poses.shape[0] < max_poses:
        extra = poses[: max_poses - poses.shape[0]].copy()
        extra[:, 6:] += rng.normal(scale=0.01, size=extra[:, 6:].shape)
        poses = np.concatenate([poses, extra])
    return poses[:max_poses]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=100_000)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--threads", type=int, default=0, help="numba threads (0 = default)")
    args = ap.parse_args()
    import numba

    if args.threads:
        numba.set_num_threads(args.threads)
    from edgemocap.frames import Markers
    from edgemocap.markerset import anchor_points
    from edgemocap.pose_estimator import PoseEstimator
    from edgemocap.skeleton.asf import read_amc, read_asf
    from edgemocap.skeleton.kinematics import PointKinematics
    from edgemocap.skeleton.pose import pose_from_amc
    from edgemocap.skeleton.skeleton import Skeleton
    from edgemocap.skeleton.standard import standard_skeleton

    t = time.perf_counter()
    db = build_database(args.poses)
    print(f"database: {db.shape[0]} poses ({time.perf_counter() - t:.1f} s)")
    sk = standard_skeleton()
    t = time.perf_counter()
    est = PoseEstimator(sk, db)
    est.warmup()
    print(f"estimator built and warmed up in {time.perf_counter() - t:.1f} s, "
          f"numba threads {numba.get_num_threads()}")
    asf = read_asf(CMU / HELD_OUT[0] / f"{HELD_OUT[0]}.asf")
    truth = pose_from_amc(read_amc(CMU / HELD_OUT[0] / f"{HELD_OUT[1]}.amc", asf),
                          Skeleton.from_asf(asf))[::4][: args.frames]
    kin = PointKinematics(sk, anchor_points(sk))
    anchors = kin.positions(truth)
    rng = np.random.default_rng(1)
    times, iters, ang, mark, states = [], [], [], [], []
    for f in range(truth.shape[0]):
        pos = anchors[f] + rng.normal(scale=0.015, size=(15, 3))
        present = np.ones(15, dtype=bool)
        present[rng.choice(15, 2, replace=False)] = False
        pos[~present] = np.nan
        r = est.estimate(Markers(pos, present, present.astype(float)))
        states.append(r.state)
        if f > 0:
            times.append([r.timings_ms["knn"], r.timings_ms["prior"], r.timings_ms["solve"]])
            iters.append(r.n_iterations)
        if r.ok:
            ang.append(np.degrees(np.abs(r.pose[6:] - truth[f, 6:])).mean())
            mark.append(np.linalg.norm(kin.positions(r.pose) - anchors[f], axis=1).mean())
    times = np.array(times)
    med = np.median(times, axis=0)
    print(f"median ms: knn {med[0]:.2f}  prior {med[1]:.2f}  solve {med[2]:.2f}  "
          f"total {np.median(times.sum(axis=1)):.2f}  (p90 total "
          f"{np.percentile(times.sum(axis=1), 90):.2f})")
    print(f"mean LM iterations {np.mean(iters):.2f}; states {dict(zip(*np.unique(states, return_counts=True)))}")
    print(f"mean body-angle error {np.mean(ang):.2f} deg, mean anchor error {np.mean(mark) * 100:.2f} cm")


if __name__ == "__main__":
    main()
